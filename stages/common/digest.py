"""Content hashes of input files and arrays, for cache keys (docs/stages.md, "The cache").

``blake2b`` is hashlib's own constructor, taken from the interpreter's built-in module that
hashlib falls back to: importing hashlib initialises OpenSSL (a few ms) for a digest that
module computes as fast. ``sha256`` is OpenSSL's (hashlib's), imported on first use: it
uses the CPU's SHA instructions where there are some, and the keys hash tens of megabytes
of geometry (the built-in module is several times slower at that; the import costs a
few ms once, in a process that hashes, never in ``--help``).
"""

from __future__ import annotations

try:
    from _blake2 import blake2b
except ImportError:  # an interpreter built without it
    from hashlib import blake2b

_SHA256 = []  # [hashlib.sha256] once imported


def sha256(data=b""):
    """A new sha256 hash object (hashlib's, OpenSSL's), fed ``data``."""
    if not _SHA256:
        import hashlib

        _SHA256.append(hashlib.sha256)
    return _SHA256[0](data)


__all__ = ["blake2b", "file_digest", "sha256"]


def file_digest(path) -> str:
    """blake2b (160 bits) of a file's bytes, read in 4 MiB chunks: the identity of an input
    in a cache key (a key needs collision resistance; an entry's own checksum does not).

    >>> import hashlib, tempfile
    >>> with tempfile.NamedTemporaryFile() as f:
    ...     _ = f.write(b"texels"); f.flush()
    ...     file_digest(f.name) == hashlib.blake2b(b"texels", digest_size=20).hexdigest()
    True
    """
    h = blake2b(digest_size=20)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()
