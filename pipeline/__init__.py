"""ibl-pipeline: image-based lighting for USD asset pipelines (Unger et al. 2003)."""

from stages.common import __version__

__all__ = ["__version__"]
