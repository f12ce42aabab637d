"""The generic cache (pipeline/cache.py): entries are verified on read; a bad one is a miss
with a warning naming the file, and is rebuilt atomically."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import read_primvar
from pipeline.cache import Cache, array_crc, cache_key, encode_entry, read_entry
from scenes import sphere_scene
from stages.common.contract import Codec


def _read(path):
    """(key text, meta, {name: array}) of an entry, every array read and verified."""
    text, meta, arrays = read_entry(path)
    return text, meta, {k: arrays[k] for k in arrays}


def _entry(cache_dir, stage="bake"):
    """The one entry of ``stage`` (the radiance stage keeps the read map beside it)."""
    (path,) = [p for p in cache_dir.rglob("*.ibc") if f'"stage":"{stage}"' in _read(p)[0]]
    return path


def _rewrite(path, change):
    """Re-encode an entry after ``change(arrays)``: a well-formed entry with valid CRCs."""
    text, meta, data = _read(path)
    change(data)
    path.write_bytes(encode_entry(text, meta, data))


def _nan(d):
    d["E"] = d["E"].copy()
    d["E"][0, 0, 0] = np.nan


def _flip(path, at):
    b = bytearray(path.read_bytes())
    b[at] ^= 0x10
    path.write_bytes(bytes(b))


def _data_start(path):
    """Where an entry's first array (the map, E: names sort upper case first) begins."""
    from pipeline.cache import MAGIC

    return len(MAGIC) + 12 + int.from_bytes(path.read_bytes()[len(MAGIC):len(MAGIC) + 8], "little")


def _forged(path, edit):
    """The entry at ``path`` with its header JSON edited by ``edit`` and its header CRC made
    to match: a well-formed file that lies about its arrays."""
    import json
    import zlib

    from pipeline.cache import MAGIC, _read_header

    data = path.read_bytes()
    with open(path, "rb") as f:
        header, parsed = _read_header(f)
    edit(parsed)
    new = json.dumps(parsed, separators=(",", ":")).encode()
    new += b" " * (-(len(MAGIC) + 12 + len(new)) % 64)
    return (MAGIC + len(new).to_bytes(8, "little") + zlib.crc32(new).to_bytes(4, "little") + new
            + data[len(MAGIC) + 12 + len(header):])


def _no_crc(path):
    """The header rewritten without the map's CRC (and its own CRC made to match)."""
    path.write_bytes(_forged(path, lambda parsed: parsed["arrays"]["E"].pop("crc32")))


CORRUPTIONS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:100]),
    "not an entry": lambda p: p.write_bytes(b"hello"),
    "header byte": lambda p: _flip(p, 40),
    "NaN": lambda p: _rewrite(p, _nan),
    "altered values": lambda p: _flip(p, _data_start(p) + 101),  # a byte of the map, its CRC unchanged
    "wrong shape": lambda p: _rewrite(p, lambda d: d.update(E=d["E"][:, :-1])),
    "no checksum": _no_crc,
    "cut in the arrays": lambda p: p.write_bytes(p.read_bytes()[:-200]),
}


@pytest.mark.parametrize("kind", CORRUPTIONS)
def test_a_bad_entry_is_a_warned_miss_and_is_rebuilt(tmp_path, run_cli, kind):
    scene = sphere_scene(tmp_path, np.random.default_rng(1).random((16, 32, 3)), n_lon=16, n_lat=8)
    cache = tmp_path / "cache"
    assert run_cli("run", scene, "--method", "fft", "--resolution", "32x16")[0] == 0
    good = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")[0]
    entry = _entry(cache)
    CORRUPTIONS[kind](entry)
    code, out, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16")
    assert code == 0
    assert f"warning: cache entry {entry} is bad" in out and "rebuilt" in out
    assert "ran" in [ln for ln in err.splitlines() if ln.startswith("[bake")][0]
    assert np.array_equal(read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")[0], good)
    code, out, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16")
    assert "cached" in [ln for ln in err.splitlines() if ln.startswith("[bake")][0] and "warning" not in out


def test_key_and_checksum_are_canonical():
    a, text = cache_key("bake", 1, {"b": 2, "a": [1, 2]})
    assert a == cache_key("bake", 1, {"a": [1, 2], "b": 2})[0] and a != cache_key("bake", 2, {"a": [1, 2], "b": 2})[0]
    assert '"stage":"bake"' in text
    x = np.zeros((2, 2))
    assert array_crc("E", x) != array_crc("E", np.zeros((4,)))  # same bytes, another shape
    assert array_crc("E", x) != array_crc("F", x) and array_crc("E", x) == array_crc("E", x.copy())


def test_an_entry_round_trips_and_one_changed_byte_of_an_array_fails(tmp_path):
    """encode -> read gives the same arrays, dtypes and shapes (empty and 0-d ones too), and
    the metadata; flipping any one byte of an array's data is caught by its CRC."""
    from pipeline.cache import BadEntry, _read_header

    rng = np.random.default_rng(0)
    arrays = {"E": rng.random((64, 32, 3)).astype(np.float32), "n": np.arange(3, dtype=np.int64),
              "empty": np.zeros((0, 3)), "s": np.array(2.5)}
    path = tmp_path / "e.ibc"
    path.write_bytes(encode_entry("k", {"a": [1, "b"]}, arrays))
    text, meta, got = _read(path)
    assert text == "k" and meta == {"a": [1, "b"]} and set(got) == set(arrays)
    for k, a in arrays.items():
        assert got[k].dtype == a.dtype and got[k].shape == a.shape and np.array_equal(got[k], a)
        assert got[k].flags.writeable
    lazy = read_entry(path)[2]
    assert np.array_equal(lazy.take("E"), arrays["E"]) and "E" not in lazy._loaded  # take keeps no copy
    with open(path, "rb") as f:
        header, parsed = _read_header(f)
    start = len(path.read_bytes()) - sum(a.nbytes + (-a.nbytes % 64) for a in arrays.values())
    for at in rng.integers(start, path.stat().st_size, 20):
        b = bytearray(path.read_bytes())
        b[at] ^= 1
        bad = tmp_path / "bad.ibc"
        bad.write_bytes(bytes(b))
        lazy = read_entry(bad)[2]
        spec = next(k for k, s in parsed["arrays"].items()
                    if s["offset"] <= at - start < s["offset"] + max(arrays[k].nbytes, 1))
        if at - start >= parsed["arrays"][spec]["offset"] + arrays[spec].nbytes:
            continue  # padding between arrays
        with pytest.raises(BadEntry, match="CRC"):
            lazy[spec]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(["dtype", "shape", "offset", "crc32", "whole"]),
       value=st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                       st.text(max_size=8), st.lists(st.integers(-5, 2**40), max_size=4),
                       st.sampled_from(["|O", "V0", "<f8", "<c16", "(2,)f4", "<U3", "M8[s]"]),
                       st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
def test_a_forged_header_is_a_bad_entry_never_a_crash(tmp_path, field, value):
    """Whatever an entry's header says of an array (a header with a valid CRC but an
    object, empty or subarray dtype, negative, fractional, huge or non-integer sizes and
    offsets, or no description at all), reading it gives the array it holds or
    BadEntry: nothing else escapes to the run."""
    from pipeline.cache import BadEntry

    path = tmp_path / "e.ibc"
    path.write_bytes(encode_entry("k", {}, {"E": np.arange(12.0).reshape(4, 3), "n": np.arange(5)}))

    def edit(parsed):
        if field == "whole":
            parsed["arrays"]["E"] = value
        else:
            parsed["arrays"]["E"][field] = value

    path.write_bytes(_forged(path, edit))
    try:
        _, _, arrays = read_entry(path)
        for name in arrays:
            a = arrays[name]
            assert a.shape in ((4, 3), (5,))
    except BadEntry:
        pass


def test_a_header_nested_past_the_json_parser_is_a_bad_entry(tmp_path):
    import zlib

    from pipeline.cache import MAGIC, BadEntry

    text = b"[" * 100_000 + b"]" * 100_000  # a valid CRC, and deeper than json.loads recurses
    path = tmp_path / "deep.ibc"
    path.write_bytes(MAGIC + len(text).to_bytes(8, "little") + zlib.crc32(text).to_bytes(4, "little") + text)
    with pytest.raises(BadEntry, match="RecursionError"):
        read_entry(path)


def test_a_cached_map_is_read_only_when_used(tmp_path):
    """A warm run whose bake is cached never reads the radiance entry's texels: a damaged
    map goes unread (and unreported) there; a run that needs the texels (another map size)
    finds the damage, warns, rebuilds the entry and bakes the same values as a fresh run."""
    import io

    from pipeline.run import RunOptions, run

    scene = sphere_scene(tmp_path, np.random.default_rng(7).random((32, 64, 3)), n_lon=16, n_lat=8)
    cache = tmp_path / "cache"

    def go(size, out):
        opts = RunOptions(scene=scene, out=tmp_path / out, cache_dir=cache, method="fft", resolution=size)
        return run(opts, stream=io.StringIO())

    first = go((32, 16), "a.usda")
    go((16, 8), "fresh.usda")
    for p in cache.rglob("*.ibc"):
        p.unlink()
    first = go((32, 16), "a.usda")
    entry = _entry(cache, "radiance")
    _flip(entry, _data_start(entry) + 1001)
    warm = go((32, 16), "b.usda")
    assert "L" not in vars(warm["radiance"][0].map) and not warm.warnings
    assert np.array_equal(read_primvar(tmp_path / "b.usda", "/World/Sphere")[0],
                          read_primvar(tmp_path / "a.usda", "/World/Sphere")[0])
    other = go((16, 8), "c.usda")
    assert [w for w in other.warnings if f"cache entry {entry} is bad" in w and "CRC" in w and "rebuilt" in w]
    assert np.array_equal(read_primvar(tmp_path / "c.usda", "/World/Sphere")[0],
                          read_primvar(tmp_path / "fresh.usda", "/World/Sphere")[0])
    _read(entry)  # the rebuilt entry verifies
    assert first.output.is_file()


def test_a_cached_map_with_negative_texels_is_a_bad_entry_when_used(tmp_path):
    """A radiance entry rewritten with a negative texel and valid CRCs (the reader never
    stores one): the run that reads the texels warns, rebuilds and bakes the fresh values."""
    import io

    from pipeline.run import RunOptions, run

    scene = sphere_scene(tmp_path, np.random.default_rng(8).random((32, 64, 3)), n_lon=16, n_lat=8)
    cache = tmp_path / "cache"

    def go(size, out):
        opts = RunOptions(scene=scene, out=tmp_path / out, cache_dir=cache, method="fft", resolution=size)
        return run(opts, stream=io.StringIO())

    go((16, 8), "fresh.usda")
    for p in cache.rglob("*.ibc"):
        p.unlink()
    go((32, 16), "a.usda")
    entry = _entry(cache, "radiance")

    def negative(d):
        d["L"] = d["L"].copy()
        d["L"][3, 5, 1] = -1.0

    _rewrite(entry, negative)
    other = go((16, 8), "c.usda")
    assert [w for w in other.warnings if f"cache entry {entry} is bad" in w and "negative" in w and "rebuilt" in w]
    assert np.array_equal(read_primvar(tmp_path / "c.usda", "/World/Sphere")[0],
                          read_primvar(tmp_path / "fresh.usda", "/World/Sphere")[0])
    assert (_read(entry)[2]["L"] >= 0).all()  # the rebuilt entry


def test_an_entry_supersedes_the_same_keys_npz_of_the_format_before(tmp_path):
    codec = Codec(lambda v: ({"v": v}, {}), lambda a, m: a["v"])
    cache = Cache(tmp_path)
    digest, _ = cache_key("s", 1, {"k": 1})
    old = cache.path(digest).with_suffix(".npz")
    old.parent.mkdir(parents=True)
    old.write_bytes(b"an entry of the format before")
    other = old.with_name("0" * 64 + ".npz")
    other.write_bytes(b"another key's")
    value, hit = cache.fetch("s", 1, {"k": 1}, lambda: np.ones(2), codec, print)
    assert not hit and cache.path(digest).is_file() and not old.exists() and other.exists()


def test_fetch_without_a_cache_computes_every_time():
    calls = []
    codec = Codec(lambda v: ({"v": v}, {}), lambda a, m: a["v"])
    c = Cache(None)
    for _ in range(2):
        value, hit = c.fetch("s", 1, {"k": 1}, lambda: calls.append(1) or np.ones(2), codec, print)
        assert not hit
    assert len(calls) == 2


def test_an_unwritable_cache_warns_and_the_run_goes_on(tmp_path):
    codec = Codec(lambda v: ({"v": v}, {}), lambda a, m: a["v"])
    blocker = tmp_path / "file"
    blocker.write_text("x")
    warnings = io.StringIO()
    value, hit = Cache(blocker / "cache").fetch("s", 1, {"k": 1}, lambda: np.ones(2), codec,
                                                lambda w: print(w, file=warnings))
    assert not hit and value.sum() == 2 and "not written" in warnings.getvalue()


def test_the_read_map_is_cached_on_the_file_content_and_the_reader_options(tmp_path, run_cli):
    """A warm run takes the dome's map from the cache: the same values bit for bit, the
    reader's warnings said again, and neither image library imported (a fresh process);
    the file rewritten in place, or a reader option changed, is a miss that reads again."""
    import re
    import subprocess
    import sys

    from conftest import ROOT
    from scenes import write_exr

    def radiance_line(err):
        return re.search(r"^\[radiance\s*\]\s+(.*)$", err, re.M).group(1)

    L = np.random.default_rng(3).random((16, 48, 3))  # 3:1, so the reader warns
    scene = sphere_scene(tmp_path, L, n_lon=16, n_lat=8)
    code, out, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16")
    assert code == 0 and radiance_line(err).startswith("ran") and "not 2:1" in out
    first = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")[0]
    code, out, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16", "-o", tmp_path / "b.usd")
    assert code == 0 and radiance_line(err).startswith("cached") and "not 2:1" in out
    assert np.array_equal(read_primvar(tmp_path / "b.usd", "/World/Sphere")[0], first)

    probe = ("import sys; from pipeline.cli import main; code = main(sys.argv[1:]); "
             "print(code, 'OpenImageIO' in sys.modules, 'OpenEXR' in sys.modules)")
    args = ["run", str(scene), "--method", "fft", "--resolution", "32x16", "-o", str(tmp_path / "c.usd"),
            "--cache-dir", str(tmp_path / "cache")]
    done = subprocess.run([sys.executable, "-c", probe, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.stdout.split()[-3:] == ["0", "False", "False"], done.stdout + done.stderr

    code, _, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16", "--sanitize", "zero",
                           "-o", tmp_path / "d.usd")
    assert code == 0 and radiance_line(err).startswith("ran")
    write_exr(tmp_path / "scene.exr", 2.0 * L)  # same path and size, other texels
    code, _, err = run_cli("run", scene, "--method", "fft", "--resolution", "32x16", "-o", tmp_path / "e.usd")
    assert code == 0 and radiance_line(err).startswith("ran")
    assert np.allclose(read_primvar(tmp_path / "e.usd", "/World/Sphere")[0], 2.0 * first, rtol=1e-6)


def test_file_digests_are_remembered_by_identity_and_times(tmp_path, monkeypatch):
    """A settled, unchanged file's digest comes from the memo (the file is not read); any
    write (same size, mtime set back: the ctime moves), a file just written (racy) or a
    damaged memo entry gives the digest of the bytes as they are now."""
    import os

    import pipeline.cache as pc
    from stages.common import digest

    f = tmp_path / "tex.png"
    f.write_bytes(b"a" * 1000)
    old = os.stat(f).st_mtime_ns - 10 * 10**9
    os.utime(f, ns=(old, old))
    cache = Cache(tmp_path / "cache")
    reads = []
    real = digest.file_digest
    monkeypatch.setattr(digest, "file_digest", lambda p: reads.append(p) or real(p))
    monkeypatch.setattr(pc, "RACY_S", 0.0)  # the ctime is "now": settle at once for this test
    first = cache.file_digest(f)
    assert first == real(f) and len(reads) == 1
    assert cache.file_digest(f) == first and len(reads) == 1  # remembered
    assert Cache(tmp_path / "cache").file_digest(str(f)) == first and len(reads) == 1  # across runs

    f.write_bytes(b"b" * 1000)  # same size
    os.utime(f, ns=(old, old))  # same mtime: only the ctime tells
    assert cache.file_digest(f) == real(f) != first and len(reads) == 2

    (memo,) = (tmp_path / "cache" / "digests").rglob("*.ibc")
    memo.write_bytes(memo.read_bytes()[:-3] + b"xyz")
    assert cache.file_digest(f) == real(f) and len(reads) == 3

    monkeypatch.setattr(pc, "RACY_S", 3600.0)  # everything is "just written": never remembered
    g = tmp_path / "new.png"
    g.write_bytes(b"c")
    cache.file_digest(g)
    cache.file_digest(g)
    assert len(reads) == 5
    assert Cache(None).file_digest(f) == real(f) and len(reads) == 6


def test_the_lock_does_not_follow_a_planted_symlink(tmp_path):
    """A .lock symlink planted in a shared cache must not make a run create (or truncate)
    the file it points to: the key is computed unlocked instead (issue 28, class 9)."""
    from pipeline.cache import Cache

    cache = Cache(tmp_path / "cache")
    digest = "ab" * 32
    lock = cache.path(digest).with_suffix(".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    target = tmp_path / "elsewhere.txt"
    lock.symlink_to(target)
    with cache.lock(digest):
        pass
    assert not target.exists() and lock.is_symlink()


def test_an_entry_is_written_piece_by_piece_with_the_same_bytes(tmp_path):
    """write_entry streams the arrays from memory (no joined copy of a large entry) and
    writes exactly encode_entry's bytes."""
    from pipeline.cache import write_entry

    arrays = {"W.data": np.arange(1000, dtype=np.float32), "n": np.arange(7), "E": np.ones((3, 5, 3))}
    write_entry(tmp_path / "e.ibc", "key", {"m": 1}, arrays)
    assert (tmp_path / "e.ibc").read_bytes() == encode_entry("key", {"m": 1}, arrays)
    text, meta, got = read_entry(tmp_path / "e.ibc")
    assert text == "key" and np.array_equal(got["W.data"], arrays["W.data"])


def test_read_all_reads_every_array_on_the_cores_and_verifies_each(tmp_path):
    """Arrays.read_all (a codec's ``read_all``: the visibility entry, hundreds of arrays) gives
    the same arrays as reading them one by one; a flipped byte in any of them is its CRC's
    BadEntry, and an entry replaced under the reader (another header) is refused."""
    from pipeline.cache import BadEntry

    rng = np.random.default_rng(3)
    arrays = {f"{i}.a": rng.random((50 + i, 3)).astype(np.float32) for i in range(12)}
    arrays["big"] = rng.random((4000, 9))
    path = tmp_path / "e.ibc"
    path.write_bytes(encode_entry("k", {}, arrays))
    lazy = read_entry(path)[2]
    lazy.read_all()
    assert set(lazy._loaded) == set(arrays) and all(np.array_equal(lazy[k], a) for k, a in arrays.items())
    b = bytearray(path.read_bytes())
    b[-100] ^= 4  # a byte of the last array
    path.write_bytes(bytes(b))
    with pytest.raises(BadEntry, match="CRC"):
        read_entry(path)[2].read_all()
    lazy = read_entry(path)[2]
    path.write_bytes(encode_entry("k", {"other": 1}, arrays))  # replaced after its header was read
    with pytest.raises(BadEntry, match="changed while it was read"):
        lazy.read_all()
    # through Cache.fetch: a bad entry of a read_all codec is a warned miss, rebuilt
    cache, warned = Cache(tmp_path / "c"), []
    codec = Codec(lambda v: ({"x": v}, {}), lambda a, m: np.array(a["x"]), read_all=True)
    cache.fetch("s", 1, {"k": 1}, lambda: np.arange(5.0), codec, warned.append)
    entry = next((tmp_path / "c").rglob("*.ibc"))
    _flip(entry, entry.stat().st_size - 30)
    value, hit = cache.fetch("s", 1, {"k": 1}, lambda: np.arange(5.0), codec, warned.append)
    assert not hit and np.array_equal(value, np.arange(5.0)) and "CRC" in warned[-1] and "rebuilt" in warned[-1]
