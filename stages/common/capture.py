"""What C and C++ libraries print on stderr (USD's diagnostics, OpenEXR's read errors),
captured at the file-descriptor level instead of streamed to the user, so that a failure
is one line and warnings are summarised."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile


@contextlib.contextmanager
def captured_stderr():
    """Redirect file descriptor 2 while the block runs; yields a list that holds the
    captured text (one string) once the block ends. Python's own ``sys.stderr`` is
    flushed on the way in and out, so nothing of ours is lost or reordered."""
    out: list[str] = []
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode("utf-8", "replace"))
