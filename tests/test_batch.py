"""Batch runs: many assets, one shared cache (one HDR baked once), failures reported."""

from __future__ import annotations

import hashlib
import shutil

import pytest

from conftest import ROOT


def _assets(tmp_path, n=3, broken=True):
    for name in ("sky_sun.usda", "sky_sun.geom.usdc", "sky_sun.exr"):
        shutil.copy(ROOT / "samples" / name, tmp_path / name)
    scenes = []
    for i in range(n):
        p = tmp_path / f"asset{i}.usda"
        shutil.copy(tmp_path / "sky_sun.usda", p)
        scenes.append(p)
    if broken:
        bad = tmp_path / "broken.usda"
        bad.write_text("#usda 1.0\ndef Mesh \"M\" {\n int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0, 1, 9]\n"
                       " point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]\n}\n")
        scenes.insert(1, bad)
    return scenes


def _digest(paths):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_jobs_share_the_cache_keep_going_and_fail_the_batch(tmp_path, run_cli):
    scenes = _assets(tmp_path)
    before = _digest(scenes)
    code, out, err = run_cli("run", *scenes, "--jobs", "2", "--out-dir", tmp_path / "out",
                             "--cache-dir", tmp_path / "cache")
    assert code == 1  # one asset failed
    lines = out.splitlines()
    assert "broken.usda  FAILED" in out and "faceVertexIndices reference point 9" in out
    assert sum(" ok " in ln for ln in lines) == 3
    assert "3 of 4 assets ok, 1 failed; 1 map(s) baked, 2 from the cache" in out  # one HDR, one bake
    for i in range(3):
        assert (tmp_path / "out" / f"asset{i}.ibl.usd").is_file()
    assert not (tmp_path / "out" / "broken.ibl.usd").exists()
    assert _digest(scenes) == before  # inputs untouched


def test_dask_local_cluster_runs_the_same_work(tmp_path, run_cli):
    pytest.importorskip("distributed")
    scenes = _assets(tmp_path, broken=False)
    code, out, err = run_cli("run", *scenes, "--dask", "local", "--jobs", "2", "--out-dir", tmp_path / "out",
                             "--cache-dir", tmp_path / "cache")
    assert code == 0, out + err
    assert "3 of 3 assets ok, 0 failed; 1 map(s) baked, 2 from the cache" in out
    for i in range(3):
        assert (tmp_path / "out" / f"asset{i}.ibl.usd").is_file()


def test_unreachable_scheduler_is_one_line(tmp_path, run_cli):
    pytest.importorskip("distributed")
    scenes = _assets(tmp_path, n=2, broken=False)
    code, out, err = run_cli("run", *scenes, "--dask", "tcp://127.0.0.1:9", "--dask-timeout", "2",
                             "--out-dir", tmp_path / "out")
    assert code == 1 and "cannot reach the scheduler" in err and err.count("\n") == 1


@pytest.mark.parametrize("flag", [["-o", "x.usda"], ["--render", "x.png"], ["--dry-run"]])
def test_single_output_flags_are_refused_for_a_batch(tmp_path, run_cli, flag):
    scenes = _assets(tmp_path, n=2, broken=False)
    with pytest.raises(SystemExit) as exc:
        run_cli("run", *scenes, *flag)
    assert exc.value.code == 2


@pytest.mark.parametrize("mode", [["--jobs", "2"], ["--jobs", "1"], ["--dask", "local", "--jobs", "2"]])
def test_sigterm_stops_a_batch_at_once_and_says_what_was_written(tmp_path, mode):
    """Issue 28, class 6: SIGTERM to a batch cancels the queue and stops the workers (within
    seconds, not after every queued asset), keeps the finished outputs whole, leaves no
    partial output or temporary, and names the outputs that were written (exit 143)."""
    import signal
    import subprocess
    import sys
    import time

    scenes = _assets(tmp_path, n=8, broken=False)
    out = tmp_path / "out"
    args = ["run", *map(str, scenes), "--out-dir", str(out), "--occlusion", "transfer", "--occlusion-rays", "2048",
            "--no-cache", *mode]
    p = subprocess.Popen([sys.executable, "-c", "from pipeline.cli import entry; entry()", *args], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not (out.is_dir() and any(q.suffix == ".usd" and not q.name.startswith(".") for q in out.iterdir())) \
            and time.monotonic() - t0 < 120:  # a first output committed (not a temporary)
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGTERM)
    t_sig = time.monotonic()
    _, err = p.communicate(timeout=60)
    stopped_in = time.monotonic() - t_sig
    assert p.returncode == 143, err
    line = [x for x in err.splitlines() if x.startswith("ibl-pipeline:")]
    assert len(line) == 1 and "terminated (SIGTERM)" in line[0] and "had been written and stay" in line[0], err
    written = sorted(q for q in out.iterdir())
    assert written and all(q.suffix == ".usd" and not q.name.startswith(".") for q in written), written
    assert len(written) < len(scenes)  # the queue was cancelled, not run to the end
    for q in written:
        assert q.name in line[0]
        from pxr import Usd

        assert Usd.Stage.Open(str(q)) is not None  # complete
    assert stopped_in < 20, stopped_in
    assert "distributed." not in err  # no raw log lines of a cluster being stopped
