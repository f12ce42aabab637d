"""Content hashes of input files, for cache keys (docs/stages.md, "The cache")."""

from __future__ import annotations

import hashlib


def file_digest(path) -> str:
    """blake2b (160 bits) of a file's bytes, read in 4 MiB chunks: the identity of an input
    in a cache key (a key needs collision resistance; an entry's own checksum does not)."""
    h = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()
