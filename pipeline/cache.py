"""Content-addressed on-disk cache of diffuse maps.

The key is a sha256 over the radiance texel hash, the texture layout, the bake method,
the map size and the method's code version, so an edited HDR, a new method or a code
change all miss. Entries are ``.npz`` files written to a temporary name and moved into
place with ``os.replace``: a reader sees a whole entry or none, and two runs writing the
same key at once both succeed with identical content. :meth:`DiffuseMapCache.lock`
serialises the bake of one key across processes (``flock`` on a lock file beside the
entry), so a batch or a farm sharing the cache bakes each HDR once.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_path
from stages.bake import DiffuseMap


def default_cache_dir() -> Path:
    """``$IBL_PIPELINE_CACHE``, else ``$XDG_CACHE_HOME/ibl-pipeline``, else ``~/.cache/ibl-pipeline``."""
    env = os.environ.get("IBL_PIPELINE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "ibl-pipeline"


def cache_key(texel_hash: str, layout: str, method: str, size: tuple[int, int], version: int) -> str:
    """Hex key for one diffuse map."""
    text = f"texels={texel_hash};layout={layout};method={method};size={size[0]}x{size[1]};version={version}"
    return hashlib.sha256(text.encode()).hexdigest()


class DiffuseMapCache:
    """Diffuse maps stored under ``root`` by key; ``root=None`` disables the cache."""

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npz"

    def get(self, key: str) -> DiffuseMap | None:
        """The cached map for ``key``, or None (missing, disabled or unreadable)."""
        if self.root is None:
            return None
        path = self._path(key)
        try:
            with np.load(path, allow_pickle=False) as z:
                info = json.loads(str(z["info"])) if "info" in z.files else {}
                return DiffuseMap(E=z["E"], north=z["north"], south=z["south"], method=str(z["method"]), info=info)
        except (OSError, KeyError, ValueError):
            return None

    def put(self, key: str, dmap: DiffuseMap) -> None:
        """Store ``dmap`` atomically; a cache that cannot be written is skipped silently
        by design (the run still has the map in memory) but reported by the caller."""
        if self.root is None:
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, E=dmap.E, north=dmap.north, south=dmap.south, method=np.array(dmap.method),
                 info=np.array(json.dumps(dmap.info)))
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())

    @contextlib.contextmanager
    def lock(self, key: str):
        """Hold an exclusive lock on ``key`` (across processes and, on a shared file system
        with POSIX locks, across machines) while baking it; a no-op without a cache or
        where the lock file cannot be made."""
        if self.root is None:
            yield
            return
        import fcntl

        path = self._path(key).with_suffix(".lock")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            yield
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
