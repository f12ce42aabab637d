"""Progress bars for long work: tqdm on a terminal (stderr), nothing when piped or captured."""

from __future__ import annotations

from typing import TextIO


def progress(items, desc: str, stream: TextIO | None = None, enabled: bool | None = None, unit: str = "it"):
    """Wrap ``items`` (a sized iterable) in a tqdm bar on ``stream`` when it is a terminal and
    there is more than one item, or when ``enabled`` forces it; else return ``items``."""
    import sys

    stream = sys.stderr if stream is None else stream
    if enabled is None:
        enabled = hasattr(stream, "isatty") and stream.isatty() and len(items) > 1
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, file=stream, leave=False, unit=unit)
