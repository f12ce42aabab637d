"""One content-addressed on-disk cache for every cacheable stage.

A stage asks for a result by a *key*: a JSON-able dict of the content hashes of the
inputs the result depends on and the parameters that change it. The runner adds the
stage's name and version, so an edited input, a new parameter or a code change all miss.
The entry file is ``<root>/<hex[:2]>/<hex>.npz`` (hex = sha256 of the canonical key):
the result's named arrays, its JSON metadata, the key itself, and a *checksum* over the
arrays (name, dtype, shape and bytes): CRC-32, the integrity check zip and PNG use — an
entry's check against its own bytes needs no collision resistance, unlike the keys, which
are content hashes (blake2b, sha256).

Every read is verified: the file must load, hold the same key, match its checksum, and
have only finite floating-point values, and the stage's decoder must accept its shapes.
A bad entry is a miss with a warning naming the file, and the rebuilt result replaces it
atomically (temporary file, then ``os.replace``), so a reader sees a whole entry or none
and two runs writing the same key at once both succeed with identical content.
:meth:`Cache.lock` serialises the computation of one key across processes (``flock`` on a
lock file beside the entry), so a batch or a farm sharing the cache computes each once.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

from stages.common.atomic import atomic_path


def default_cache_dir() -> Path:
    """``$IBL_PIPELINE_CACHE``, else ``$XDG_CACHE_HOME/ibl-pipeline``, else ``~/.cache/ibl-pipeline``."""
    env = os.environ.get("IBL_PIPELINE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "ibl-pipeline"


def cache_key(stage: str, version: int, key: dict) -> tuple[str, str]:
    """(hex digest, canonical text) of one entry's key."""
    text = json.dumps({"stage": stage, "version": version, **key}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest(), text


def checksum(arrays: dict, algorithm: str = "crc32") -> str:
    """A digest over every array's name, dtype, shape and bytes, in name order:
    ``crc32:<hex>`` (2.3 GB/s here: a 13.5 MB entry verifies in 6 ms; blake2b took 25 ms,
    sha256 10-60 ms by machine); ``"blake2b"`` and ``"sha256"`` (bare hex) give the forms
    entries written before used, which still verify."""
    import numpy as np

    if algorithm == "crc32":
        import zlib

        crc = 0
        for name in sorted(arrays):
            a = np.ascontiguousarray(arrays[name])
            crc = zlib.crc32(f"{name}|{a.dtype.str}|{a.shape}|".encode(), crc)
            crc = zlib.crc32(a.reshape(-1).view(np.uint8), crc)
        return f"crc32:{crc:08x}"
    h = hashlib.blake2b(digest_size=32) if algorithm == "blake2b" else hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.reshape(-1).view(np.uint8))
    return ("blake2b:" if algorithm == "blake2b" else "") + h.hexdigest()


def verify(arrays: dict, stored: str) -> bool:
    """Whether ``stored`` (any form of :func:`checksum`) matches ``arrays``."""
    algorithm = stored.split(":", 1)[0] if ":" in stored else "sha256"
    return algorithm in ("crc32", "blake2b", "sha256") and checksum(arrays, algorithm) == stored


class BadEntry(Exception):
    """A cache entry that exists but cannot be trusted (the message says why)."""


class Cache:
    """Entries stored under ``root`` by key; ``root=None`` disables the cache."""

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None

    def path(self, digest: str) -> Path:
        return self.root / digest[:2] / f"{digest}.npz"

    def get(self, digest: str, text: str, decode) -> object | None:
        """The decoded entry, or None when there is none. Raises :class:`BadEntry` for an
        entry that fails verification."""
        import numpy as np

        if self.root is None:
            return None
        path = self.path(digest)
        try:
            with np.load(path, allow_pickle=False) as z:
                files = set(z.files)
                if not {"__key__", "__meta__", "__checksum__"} <= files:
                    raise BadEntry("it lacks its key, metadata or checksum (an older or foreign file)")
                if str(z["__key__"]) != text:
                    raise BadEntry("its key differs from the file name's")
                arrays = {k: z[k] for k in files if not k.startswith("__")}
                meta = json.loads(str(z["__meta__"]))
                stored = str(z["__checksum__"])
        except FileNotFoundError:
            return None
        except BadEntry:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise BadEntry(f"it cannot be read ({type(exc).__name__}: {exc})") from None
        if not verify(arrays, stored):
            raise BadEntry("its values do not match its checksum")
        for name, a in arrays.items():
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise BadEntry(f"array {name!r} holds NaN or Inf")
        try:
            return decode(arrays, meta)
        except (ValueError, KeyError, TypeError) as exc:
            raise BadEntry(f"it does not have the expected shape: {exc}") from None

    def put(self, digest: str, text: str, arrays: dict, meta: dict) -> None:
        """Store an entry atomically."""
        import numpy as np

        if self.root is None:
            return
        path = self.path(digest)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, __key__=np.array(text), __meta__=np.array(json.dumps(meta)),
                 __checksum__=np.array(checksum(arrays)), **arrays)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())

    @contextlib.contextmanager
    def lock(self, digest: str):
        """Hold an exclusive lock on ``digest`` (across processes and, on a shared file system
        with POSIX locks, across machines) while computing it; a no-op without a cache or
        where the lock file cannot be made."""
        if self.root is None:
            yield
            return
        import fcntl

        path = self.path(digest).with_suffix(".lock")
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

    def fetch(self, stage: str, version: int, key: dict, compute, codec, warn) -> tuple[object, bool]:
        """(the result for ``key``, whether it came from the cache): read and verify the
        entry, else compute it under the key's lock (another process computing the same key
        is waited for and then read) and store it. ``warn(text)`` hears of bad entries and
        of a cache that cannot be written."""
        digest, text = cache_key(stage, version, key)

        def read():
            try:
                return self.get(digest, text, codec.decode)
            except BadEntry as exc:
                warn(f"cache entry {self.path(digest)} is bad ({exc}); rebuilt")
                return None

        value = read()
        if value is not None:
            return value, True
        with self.lock(digest):
            value = read()
            if value is not None:
                return value, True
            value = compute()
            if self.root is not None:
                try:
                    self.put(digest, text, *codec.encode(value))
                except OSError as exc:
                    warn(f"cache {self.root} not written: {exc.strerror or exc}")
            return value, False
