"""ibl-pipeline: image-based lighting for USD asset pipelines (Unger et al. 2003)."""

__version__ = "0.1.0"
