"""The generic cache (pipeline/cache.py): entries are verified on read; a bad one is a miss
with a warning naming the file, and is rebuilt atomically."""

from __future__ import annotations

import io

import numpy as np
import pytest

from conftest import read_primvar
from pipeline.cache import Cache, cache_key, checksum
from scenes import sphere_scene
from stages.common.contract import Codec


def _entry(cache_dir, stage="bake"):
    """The one entry of ``stage`` (the radiance stage keeps the read map beside it)."""
    def of(path):
        with np.load(path, allow_pickle=False) as z:
            return f'"stage":"{stage}"' in str(z["__key__"])
    (path,) = [p for p in cache_dir.rglob("*.npz") if of(p)]
    return path


def _rewrite(path, change):
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    change(data)
    with open(path, "wb") as f:
        np.savez(f, **data)


def _nan(d):
    d["E"] = d["E"].copy()
    d["E"][0, 0, 0] = np.nan


def _altered(d):
    d["E"] = d["E"] * 1.01  # well-formed, finite, wrong


def _shape(d):
    d["E"] = d["E"][:, :-1]
    from pipeline.cache import checksum as cs

    d["__checksum__"] = np.array(cs({k: v for k, v in d.items() if not k.startswith("__")}))


CORRUPTIONS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[:100]),
    "not a zip": lambda p: p.write_bytes(b"hello"),
    "NaN": lambda p: _rewrite(p, _nan),
    "altered values": lambda p: _rewrite(p, _altered),
    "wrong shape": lambda p: _rewrite(p, _shape),
    "no checksum": lambda p: _rewrite(p, lambda d: d.pop("__checksum__")),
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
    x = {"E": np.zeros((2, 2))}
    assert checksum(x) != checksum({"E": np.zeros((4,))})  # same bytes, another shape


def test_every_checksum_form_verifies_and_catches_one_changed_byte():
    """New entries carry a CRC-32; entries written by earlier versions (blake2b, bare
    sha256) still verify; one changed byte, a renamed array or an unknown form fails."""
    from pipeline.cache import verify

    arrays = {"E": np.random.default_rng(0).random((64, 32, 3)), "n": np.arange(3.0)}
    forms = [checksum(arrays), checksum(arrays, "blake2b"), checksum(arrays, "sha256")]
    assert forms[0].startswith("crc32:") and forms[1].startswith("blake2b:") and ":" not in forms[2]
    changed = {"E": arrays["E"].copy(), "n": arrays["n"]}
    changed["E"].reshape(-1).view(np.uint8)[12345] ^= 1
    for stored in forms:
        assert verify(arrays, stored)
        assert not verify(changed, stored)
        assert not verify({"F": arrays["E"], "n": arrays["n"]}, stored)
    assert not verify(arrays, "md5:" + forms[2][:32])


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
