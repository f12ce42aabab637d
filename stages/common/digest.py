"""Content hashes of input files, for cache keys (docs/stages.md, "The cache").

``blake2b`` and ``sha256`` are hashlib's own constructors, taken from the interpreter's
built-in modules that hashlib falls back to: importing hashlib initialises OpenSSL (a few ms
of every process) for digests these modules compute just as fast.
"""

from __future__ import annotations

try:
    from _blake2 import blake2b
except ImportError:  # an interpreter built without it
    from hashlib import blake2b
try:
    from _sha2 import sha256  # Python >= 3.12
except ImportError:
    try:
        from _sha256 import sha256
    except ImportError:
        from hashlib import sha256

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
