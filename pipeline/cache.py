"""One content-addressed on-disk cache for every cacheable stage.

A stage asks for a result by a *key*: a JSON-able dict of the content hashes of the
inputs the result depends on and the parameters that change it. The runner adds the
stage's name and version, so an edited input, a new parameter or a code change all miss.
The entry file is ``<root>/<hex[:2]>/<hex>.ibc`` (hex = sha256 of the canonical key):

    b"IBLCACHE1\n" | header length (8 bytes, little-endian) | CRC-32 of the header (4 bytes)
    | header: JSON {"key", "meta", "arrays": {name: {"dtype", "shape", "offset", "crc32"}}}
    | each array's bytes (C order) at its offset from the end of the header, 64-aligned

Each array carries its own CRC-32 (over its name, dtype, shape and bytes: the integrity
check zip and PNG use; an entry's check against its own bytes needs no collision
resistance, unlike the keys, which are content hashes). One ``read`` of the header and
one ``readinto`` per array, with no archive layer: the former ``.npz`` entries paid
zipfile's import and a second CRC on every read.

Every read is verified: the header must parse and match its CRC and hold the same key;
each array must match its CRC and have only finite floating-point values, and the
stage's decoder must accept the shapes. An array is read when the decoder (or later, the
product) first asks for it, so a map a run never needs is never read (:class:`Arrays`);
a codec whose decoder reads them all (``Codec.read_all``: the visibility stage's hundreds)
has them read and verified on every core first.
A bad entry is a miss with a warning naming the file, and the rebuilt result replaces it
atomically (temporary file, then ``os.replace``), so a reader sees a whole entry or none
and two runs writing the same key at once both succeed with identical content.
:meth:`Cache.lock` serialises the computation of one key across processes (``flock`` on a
lock file beside the entry), so a batch or a farm sharing the cache computes each once.
The cache also remembers the content digests of input files for the keys
(:meth:`Cache.file_digest`, under ``<root>/digests/``), so an unchanged file is not read
again to make one.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import zlib
from collections.abc import Mapping
from pathlib import Path

from stages.common.atomic import atomic_path

MAGIC = b"IBLCACHE1\n"
#: Seconds a file must have been unchanged before its digest is remembered (Linux stamps
#: files from a coarse clock: two writes a few ms apart can share an mtime).
RACY_S = 2.0
_PREFIX = len(MAGIC) + 12  # magic, header length, header CRC
_ALIGN = 64


def default_cache_dir() -> Path:
    """``$IBL_PIPELINE_CACHE``, else ``$XDG_CACHE_HOME/ibl-pipeline``, else ``~/.cache/ibl-pipeline``."""
    env = os.environ.get("IBL_PIPELINE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "ibl-pipeline"


def cache_key(stage: str, version: int, key: dict) -> tuple[str, str]:
    """(hex digest, canonical text) of one entry's key."""
    from stages.common.digest import sha256

    text = json.dumps({"stage": stage, "version": version, **key}, sort_keys=True, separators=(",", ":"))
    return sha256(text.encode()).hexdigest(), text


def array_crc(name: str, a) -> str:
    """CRC-32 (8 hex digits) of one array's name, dtype, shape and bytes (zlib's, at memory
    speed)."""
    import numpy as np

    a = _c_order(a)
    crc = zlib.crc32(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    return f"{zlib.crc32(a.reshape(-1).view(np.uint8), crc):08x}"


def _c_order(a):
    """``a`` as a C-ordered array of its own shape (``np.ascontiguousarray`` makes 0-d 1-d)."""
    import numpy as np

    a = np.asarray(a)
    return a if a.flags.c_contiguous else a.copy(order="C")


def _entry_parts(text: str, meta: dict, arrays: dict):
    """The pieces of an entry (module docstring), in file order: the prefix and header, then
    each array's bytes as a view (no copy) and its padding."""
    import numpy as np

    specs, views, offset = {}, [], 0
    for name in sorted(arrays):
        a = _c_order(arrays[name])
        specs[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": offset, "crc32": array_crc(name, a)}
        raw = memoryview(a.reshape(-1).view(np.uint8))
        views.append((raw, bytes(-len(raw) % _ALIGN)))
        offset += len(raw) + len(views[-1][1])
    header = json.dumps({"key": text, "meta": meta, "arrays": specs}, separators=(",", ":")).encode()
    header += b" " * (-(_PREFIX + len(header)) % _ALIGN)
    yield MAGIC + len(header).to_bytes(8, "little") + zlib.crc32(header).to_bytes(4, "little") + header
    for raw, pad in views:
        yield raw
        if pad:
            yield pad


def encode_entry(text: str, meta: dict, arrays: dict) -> bytes:
    """The bytes of an entry (module docstring) holding ``arrays`` under key ``text``."""
    return b"".join(bytes(part) for part in _entry_parts(text, meta, arrays))


def write_entry(path: Path, text: str, meta: dict, arrays: dict) -> None:
    """:func:`encode_entry`'s bytes written to ``path`` piece by piece: the arrays go from
    memory to the file without a copy (a scene's bounce operator is a large part of it)."""
    with open(path, "wb") as f:
        for part in _entry_parts(text, meta, arrays):
            f.write(part)


def _read_header(f) -> tuple[bytes, dict]:
    prefix = f.read(_PREFIX)
    if len(prefix) < _PREFIX or not prefix.startswith(MAGIC):
        raise BadEntry("it is not a cache entry (an older or foreign file)")
    n = int.from_bytes(prefix[len(MAGIC):len(MAGIC) + 8], "little")
    header = f.read(n) if n < 1 << 28 else b""
    if len(header) != n or zlib.crc32(header) != int.from_bytes(prefix[-4:], "little"):
        raise BadEntry("its header is cut short or does not match its CRC")
    try:
        parsed = json.loads(header)
        if not (isinstance(parsed, dict) and isinstance(parsed.get("arrays"), dict)
                and isinstance(parsed.get("meta"), dict) and isinstance(parsed.get("key"), str)):
            raise ValueError("not an entry header")
    except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested past the parser's depth
        raise BadEntry(f"its header cannot be read ({type(exc).__name__}: {exc})") from None
    return header, parsed


def read_entry(path: str | Path) -> tuple[str, dict, Arrays]:
    """(key text, metadata, :class:`Arrays`) of the entry file ``path``; raises
    :class:`BadEntry` when its header is not a verified entry header."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header, parsed = _read_header(f)
            size = os.fstat(f.fileno()).st_size - f.tell()
    except OSError as exc:
        raise BadEntry(f"it cannot be read ({exc.strerror or exc})") from None
    return parsed["key"], parsed["meta"], Arrays(path, header, parsed["arrays"], size)


def _identity(st: os.stat_result) -> list[int]:
    """What :meth:`Cache.file_digest` remembers a file by: device, inode, size, mtime, ctime."""
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


class BadEntry(Exception):
    """A cache entry that exists but cannot be trusted (the message says why)."""


class Arrays(Mapping):
    """An entry's arrays by name, each read from the file and verified (its CRC-32, finite
    floats) when first asked for; :meth:`spec` gives a dtype and shape without reading.

    Raises :class:`BadEntry` for an array that fails. Once the entry has been handed to
    its stage (``rebuild`` set by :meth:`Cache.fetch`), a failing array is instead
    rebuilt: ``rebuild(name, reason)`` recomputes the result, stores it and returns that
    array.
    """

    def __init__(self, path: Path, header: bytes, specs: dict, size: int):
        self.path, self._header, self._specs = path, header, specs
        self.size = size  # bytes after the header: where the arrays are
        self._loaded: dict = {}
        self.rebuild = None

    def __iter__(self):
        return iter(self._specs)

    def __len__(self) -> int:
        return len(self._specs)

    def spec(self, name: str) -> tuple:
        """(numpy dtype, shape) of array ``name``, from the header; :class:`BadEntry` for a
        description that is not one (an unknown or object dtype, a negative or non-integer
        size, an offset or size past the file's end)."""
        return self._layout(name)[:2]

    def _layout(self, name: str) -> tuple:
        """(dtype, shape, offset, nbytes) of array ``name``, checked (see :meth:`spec`)."""
        import numpy as np

        s = self._specs[name]
        try:
            dtype = np.dtype(s["dtype"])
            shape = tuple(s["shape"])
            offset = s["offset"]
            if not all(type(d) is int and d >= 0 for d in shape) or type(offset) is not int or offset < 0:
                raise ValueError("sizes and offset must be non-negative integers")
            if dtype.hasobject or dtype.itemsize == 0 or dtype.shape:
                raise ValueError(f"dtype {dtype} is not a plain array element")
            nbytes = dtype.itemsize * int(np.prod(shape, dtype=object))
            if offset + nbytes > self.size:
                raise ValueError("it reaches past the end of the file")
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise BadEntry(f"array {name!r} has a bad description ({exc})") from None
        return dtype, shape, offset, nbytes

    def __getitem__(self, name: str):
        if name not in self._loaded:
            self._loaded[name] = self._load(name)
        return self._loaded[name]

    def take(self, name: str, check=None):
        """``self[name]``, not kept here: for a decoder that converts the array and keeps
        only the result (a cached radiance map's float32 texels become float64).
        ``check(array)``: why the array does not hold what the stage wrote (a str), or
        None; an array it refuses is a bad entry like one that fails its CRC."""
        return self._loaded.pop(name) if name in self._loaded and check is None else self._load(name, check)

    def read_all(self) -> None:
        """Read (and verify) every array not read yet, on every core, largest first (reads and
        CRCs release the GIL): for a decoder that reads them all. :class:`BadEntry` as
        ``self[name]`` would raise it."""
        names = sorted((n for n in self._specs if n not in self._loaded), key=lambda n: -self._layout(n)[3])
        threads = min(os.cpu_count() or 1, len(names))
        if threads < 2:
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as pool:
            for name, a in zip(names, pool.map(self._load, names)):
                self._loaded[name] = a

    def _load(self, name: str, check=None):
        if name not in self._specs:
            raise KeyError(name)
        try:
            a = self._read(name)
            why = check(a) if check is not None else None
            if why:
                raise BadEntry(f"array {name!r} {why}")
            return a
        except BadEntry as exc:
            if self.rebuild is None:
                raise
            return self.rebuild(name, str(exc))

    def _read(self, name: str):
        import numpy as np

        dtype, shape, offset, nbytes = self._layout(name)
        a = np.empty(shape, dtype)
        try:
            with open(self.path, "rb") as f:
                # the same header bytes as the verified one (no second parse): the same entry
                head = f.read(_PREFIX + len(self._header))
                if head[_PREFIX:] != self._header or head[:len(MAGIC)] != MAGIC or \
                        int.from_bytes(head[len(MAGIC):len(MAGIC) + 8], "little") != len(self._header):
                    raise BadEntry("it changed while it was read")
                f.seek(offset, os.SEEK_CUR)
                got = f.readinto(memoryview(a.reshape(-1).view(np.uint8))) if nbytes else 0
        except OSError as exc:
            raise BadEntry(f"it cannot be read ({exc.strerror or exc})") from None
        if got != nbytes:
            raise BadEntry(f"array {name!r} is cut short")
        if array_crc(name, a) != self._specs[name].get("crc32"):
            raise BadEntry(f"array {name!r} does not match its CRC")
        if a.dtype.kind in "fc" and not np.isfinite(a).all():
            raise BadEntry(f"array {name!r} holds NaN or Inf")
        return a


class Cache:
    """Entries stored under ``root`` by key; ``root=None`` disables the cache."""

    def __init__(self, root: str | Path | None):
        self.root = Path(root) if root is not None else None

    def path(self, digest: str) -> Path:
        return self.root / digest[:2] / f"{digest}.ibc"

    def get(self, digest: str, text: str, decode, read_all: bool = False) -> object | None:
        """(the decoded entry, its :class:`Arrays`), or None when there is none. Raises
        :class:`BadEntry` for an entry that fails verification (the arrays the decoder reads
        are verified now; the rest when first used). ``read_all``: every array is read first,
        on every core (:meth:`Arrays.read_all`)."""
        if self.root is None:
            return None
        path = self.path(digest)
        if not path.is_file():
            return None
        stored, meta, arrays = read_entry(path)
        if stored != text:
            raise BadEntry("its key differs from the file name's")
        if read_all:
            arrays.read_all()
        try:
            return decode(arrays, meta), arrays
        except (ValueError, KeyError, TypeError) as exc:
            raise BadEntry(f"it does not have the expected shape: {exc}") from None

    def put(self, digest: str, text: str, arrays: dict, meta: dict) -> None:
        """Store an entry atomically."""
        if self.root is None:
            return
        path = self.path(digest)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            write_entry(tmp, text, meta, arrays)
        with contextlib.suppress(OSError):  # the same key's entry in the format before (.npz): superseded
            path.with_suffix(".npz").unlink()

    def file_digest(self, path: str | Path) -> str:
        """:func:`stages.common.digest.file_digest` of ``path``, remembered in
        ``<root>/digests/`` (one small entry per file, named by the sha256 of its real path)
        by the file's device, inode, size, mtime and ctime, as git's index and ccache's
        direct mode remember theirs: a file with the same five has the same digest (writing
        a file moves its ctime, which no program can set back). A file changed within
        :data:`RACY_S` of being hashed is not remembered (its next change could share the
        clock tick), nor one that changed while it was read. Without a cache: hashed every
        time."""
        from stages.common.digest import file_digest, sha256

        if self.root is None:
            return file_digest(path)
        real = os.path.realpath(path)
        ident = _identity(os.stat(real))
        name = sha256(real.encode()).hexdigest()
        memo = self.root / "digests" / name[:2] / f"{name}.ibc"
        with contextlib.suppress(BadEntry, OSError, KeyError, TypeError):
            text, meta, _ = read_entry(memo)
            if text == real and meta["stat"] == ident and isinstance(meta["digest"], str):
                return meta["digest"]
        digest = file_digest(real)
        after = os.stat(real)
        settled = time.time_ns() - max(after.st_mtime_ns, after.st_ctime_ns) > RACY_S * 1e9
        if settled and _identity(after) == ident:
            with contextlib.suppress(OSError):
                memo.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(memo) as tmp:
                    tmp.write_bytes(encode_entry(real, {"stat": ident, "digest": digest}, {}))
        return digest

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
            # O_NOFOLLOW: a .lock symlink planted in a shared cache must not make us create or
            # truncate a file elsewhere (ELOOP: computed unlocked, as where no lock can be made)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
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
        of a cache that cannot be written. An array of a read entry that fails when first
        used later is rebuilt the same way (:class:`Arrays`)."""
        digest, text = cache_key(stage, version, key)

        def store(value):  # (with a cache only: encoding a map costs a copy of it)
            encoded = codec.encode(value)
            try:
                self.put(digest, text, *encoded)
            except OSError as exc:
                warn(f"cache {self.root} not written: {exc.strerror or exc}")
            return encoded

        def rebuild(name, reason):
            warn(f"cache entry {self.path(digest)} is bad ({reason}); rebuilt")
            with self.lock(digest):
                return store(compute())[0][name]

        def read():
            try:
                got = self.get(digest, text, codec.decode, codec.read_all)
            except BadEntry as exc:
                warn(f"cache entry {self.path(digest)} is bad ({exc}); rebuilt")
                return None
            if got is None:
                return None
            value, arrays = got
            arrays.rebuild = rebuild
            return value

        value = read()
        if value is not None:
            return value, True
        with self.lock(digest):
            value = read()
            if value is not None:
                return value, True
            value = compute()
            if self.root is not None:
                store(value)
            return value, False
