"""Output transactions (stages/common/atomic.py): all files or none, inputs untouched."""

from __future__ import annotations

import os
import time

import pytest

from stages.common.atomic import TEMP_MARK, Transaction, atomic_path, check_destinations, sweep_stale
from stages.common.errors import IblError


def test_commit_renames_all_and_abort_leaves_nothing(tmp_path):
    (tmp_path / "b.txt").write_text("old")
    with Transaction() as tx:
        for name in ("a.txt", "b.txt"):
            with tx.path(tmp_path / name) as tmp:
                tmp.write_text(name)
        assert (tmp_path / "b.txt").read_text() == "old" and not (tmp_path / "a.txt").exists()
    assert (tmp_path / "a.txt").read_text() == "a.txt" and (tmp_path / "b.txt").read_text() == "b.txt"
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(RuntimeError), Transaction() as tx:
        tx.mkdir(tmp_path / "new" / "deeper")
        with tx.path(tmp_path / "new" / "deeper" / "x.exr") as tmp:
            tmp.write_bytes(b"x")
        with tx.path(tmp_path / "a.txt") as tmp:
            tmp.write_text("changed")
        raise RuntimeError("a later stage failed")
    assert sorted(os.listdir(tmp_path)) == before and (tmp_path / "a.txt").read_text() == "a.txt"


def test_a_failing_writer_leaves_no_temporary(tmp_path):
    with pytest.raises(ValueError), atomic_path(tmp_path / "x.usda") as tmp:
        tmp.write_text("half")
        raise ValueError
    assert os.listdir(tmp_path) == []


def test_destinations_refuse_inputs_through_symlinks_and_duplicates(tmp_path):
    scene = tmp_path / "scene.usda"
    scene.write_text("#usda 1.0\n")
    (tmp_path / "alias.usda").symlink_to(scene)
    with pytest.raises(IblError, match="overwrite the input"):
        check_destinations([tmp_path / "alias.usda"], [scene])
    with pytest.raises(IblError, match="overwrite the input"):
        check_destinations([tmp_path / "." / "scene.usda"], [scene])
    with pytest.raises(IblError, match="same file"):
        check_destinations([tmp_path / "o.usda", tmp_path / "sub" / ".." / "o.usda"], [scene])
    with pytest.raises(IblError, match="does not exist"):
        check_destinations([tmp_path / "nodir" / "o.usda"], [scene])
    check_destinations([tmp_path / "o.usda"], [scene])


def test_sweep_removes_only_our_stale_temporaries(tmp_path):
    import subprocess
    import sys

    from stages.common.atomic import _host

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    ours_old = tmp_path / f".x.usda{TEMP_MARK}otherhost.1.abc.usda"
    ours_new = tmp_path / f".y.usda{TEMP_MARK}otherhost.1.def.usda"
    ours_dead = tmp_path / f".z.usda{TEMP_MARK}{_host()}.{dead_pid}.ghi.usda"
    ours_alive = tmp_path / f".w.usda{TEMP_MARK}{_host()}.{os.getpid()}.jkl.usda"
    other = tmp_path / ".hidden_user_file"
    for p in (ours_old, ours_new, ours_dead, ours_alive, other):
        p.write_text("x")
    old = time.time() - 2 * 24 * 3600
    os.utime(ours_old, (old, old))
    os.utime(other, (old, old))
    assert sorted(sweep_stale([tmp_path])) == sorted([ours_old, ours_dead])
    assert ours_new.exists() and ours_alive.exists() and other.exists()


def test_usdz_extractions_of_killed_runs_are_swept(tmp_path):
    """A killed run's ``ibl-usdz-HOST.PID-*`` directory (its atexit handler never ran) is
    removed at the next start; a live process's and other users' names are kept (issue 28,
    class 11)."""
    import os
    import subprocess
    import sys

    from stages.common.atomic import private_tree_prefix, sweep_stale_trees

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    host_pid = private_tree_prefix("usdz")[len("ibl-usdz-"):].rsplit(".", 1)[0]
    gone = tmp_path / f"ibl-usdz-{host_pid}.{int(dead.stdout)}-abc"
    live = tmp_path / f"{private_tree_prefix('usdz')}def"
    other = tmp_path / "ibl-usdz-elsewhere.1-ghi"
    for d in (gone, live, other):
        (d / "sub").mkdir(parents=True)
        (d / "sub" / "tex.png").write_bytes(b"x")
    removed = sweep_stale_trees(tmp_path, "usdz")
    assert removed == [gone] and not gone.exists() and live.exists() and other.exists()
    os.utime(other, (0, 0))  # a day old: removed whoever made it
    assert sweep_stale_trees(tmp_path, "usdz") == [other]
