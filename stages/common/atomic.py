"""Output as one transaction: every file is written to a temporary beside its target and
renamed onto it only when the whole run has succeeded.

A :class:`Transaction` collects the temporaries of a run (the layer, maps, images, JSON);
:meth:`Transaction.commit` renames them all, and on any failure (an exception, Ctrl-C,
SIGTERM turned into an exception by the CLI) :meth:`Transaction.abort` removes them, so
no output of a failed run remains. :func:`atomic_path` is the one-file transaction.

Temporaries are named ``.<target name>.ibl-tmp.<host>.<pid>.<random><suffix>`` in the
target's directory (same file system, so the rename is atomic); :func:`sweep_stale`
removes ours that a killed process (SIGKILL cannot be caught) left behind: those of a
process of this host that no longer runs, and any older than a day.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from stages.common.errors import IblError

#: The marker in every temporary's name, for :func:`sweep_stale`.
TEMP_MARK = ".ibl-tmp."
#: Temporaries older than this (seconds) belong to no running process: no run writes one
#: file for a day.
STALE_AFTER = 24 * 3600.0


def _host() -> str:
    # os.uname().nodename is socket.gethostname() on POSIX, without importing socket
    name = os.uname().nodename if hasattr(os, "uname") else os.environ.get("COMPUTERNAME", "")
    return "".join(c if c.isalnum() or c == "-" else "-" for c in name) or "host"


def _temp_for(target: Path, suffix: str | None) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}{TEMP_MARK}{_host()}.{os.getpid()}.",
                               suffix=suffix or target.suffix, dir=target.parent)
    os.close(fd)
    return Path(tmp)


def _owner_gone(name: str, host: str) -> bool:
    """True when the temporary ``name`` was made by a process of this host that has ended."""
    try:
        their_host, pid = name.split(TEMP_MARK, 1)[1].split(".")[:2]
        pid = int(pid)
    except (IndexError, ValueError):
        return False
    if their_host != host:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


class Transaction:
    """Temporaries waiting to be renamed onto their targets, all or none.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with Transaction() as tx:
    ...     with tx.path(d / "a.txt") as tmp:
    ...         _ = tmp.write_text("a")
    ...     (d / "a.txt").exists()
    False
    >>> (d / "a.txt").read_text()
    'a'
    """

    def __init__(self):
        self._pending: list[tuple[Path, Path]] = []
        self._made_dirs: list[Path] = []

    def mkdir(self, directory: str | os.PathLike) -> Path:
        """Create ``directory`` (and missing parents); :meth:`abort` removes the ones it
        created if they are still empty."""
        directory = Path(directory)
        missing = []
        p = directory
        while not p.exists() and p != p.parent:
            missing.append(p)
            p = p.parent
        directory.mkdir(parents=True, exist_ok=True)
        self._made_dirs.extend(reversed(missing))
        return directory

    @contextlib.contextmanager
    def path(self, target: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
        """Yield a temporary path for ``target``; once the block succeeds it waits for
        :meth:`commit`. The suffix defaults to the target's (writers that pick a format by
        extension still work)."""
        target = Path(target)
        tmp = _temp_for(target, suffix)
        try:
            yield tmp
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            raise
        self._pending.append((tmp, target))

    @property
    def targets(self) -> list[Path]:
        """The files this transaction will create or replace."""
        return [t for _, t in self._pending]

    def commit(self) -> None:
        """Rename every temporary onto its target (permissions 0644)."""
        pending, self._pending = self._pending, []
        self._made_dirs = []
        done = 0
        try:
            for tmp, target in pending:
                os.chmod(tmp, 0o644)
                os.replace(tmp, target)
                done += 1
        except BaseException:
            self._pending = pending[done:]
            self.abort()
            raise

    def abort(self) -> None:
        """Remove every temporary (and the directories it made); the targets are left as
        they were."""
        for tmp, _ in self._pending:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        self._pending = []
        for d in reversed(self._made_dirs):
            with contextlib.suppress(OSError):
                d.rmdir()
        self._made_dirs = []

    def __enter__(self) -> Transaction:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in ``target``'s directory; on success move it onto ``target``.

    On any exception the temporary file is removed and ``target`` is left as it was.
    """
    with Transaction() as tx, tx.path(target, suffix) as tmp:
        yield tmp


@contextlib.contextmanager
def output_path(target: str | os.PathLike, tx: Transaction | None = None,
                suffix: str | None = None) -> Iterator[Path]:
    """A temporary for ``target`` in the run's transaction ``tx``, or a one-file one."""
    if tx is None:
        with atomic_path(target, suffix) as tmp:
            yield tmp
    else:
        with tx.path(target, suffix) as tmp:
            yield tmp


def sweep_stale(directories, older_than: float = STALE_AFTER, now: float | None = None) -> list[Path]:
    """Remove our own temporaries (by :data:`TEMP_MARK`) from ``directories``: those whose
    process (on this host) has ended, and those older than ``older_than`` seconds; returns
    what was removed. Unreadable directories are passed over."""
    now = time.time() if now is None else now
    host = _host()
    removed = []
    for d in {Path(x) for x in directories}:
        try:
            entries = list(os.scandir(d))
        except OSError:
            continue
        for e in entries:
            if not (e.name.startswith(".") and TEMP_MARK in e.name) or not e.is_file(follow_symlinks=False):
                continue
            with contextlib.suppress(OSError):
                if _owner_gone(e.name, host) or now - e.stat(follow_symlinks=False).st_mtime > older_than:
                    os.unlink(e.path)
                    removed.append(Path(e.path))
    return removed


def private_tree_prefix(kind: str) -> str:
    """The prefix of a temporary directory of this process: ``ibl-KIND-HOST.PID-`` (what
    :func:`sweep_stale_trees` recognises once the process has ended)."""
    return f"ibl-{kind}-{_host()}.{os.getpid()}-"


def sweep_stale_trees(directory, kind: str, older_than: float = STALE_AFTER, now: float | None = None) -> list[Path]:
    """Remove the ``ibl-KIND-*`` directories in ``directory`` (the system temp directory) that
    a process of this host left when it was killed (its atexit handler never ran), or that are
    older than ``older_than`` seconds; only the running user's. Returns what was removed."""
    import shutil

    now = time.time() if now is None else now
    host, prefix, removed = _host(), f"ibl-{kind}-", []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for e in entries:
        if not e.name.startswith(prefix) or not e.is_dir(follow_symlinks=False):
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            st = e.stat(follow_symlinks=False)
            if st.st_uid != os.getuid():
                continue
            their_host, pid = e.name[len(prefix):].rsplit("-", 1)[0].rsplit(".", 1)  # mkdtemp's suffix has no "-"
            gone = their_host == host and not _alive(int(pid))
            if gone or now - st.st_mtime > older_than:
                shutil.rmtree(e.path, ignore_errors=True)
                removed.append(Path(e.path))
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def make_directory(directory, tx, what: str) -> Path:
    """Create the output ``directory`` (and missing parents) in the transaction ``tx`` (None:
    directly), or an IblError: ``DIR: cannot create the WHAT: reason``."""
    directory = Path(directory)
    try:
        if tx is not None:
            tx.mkdir(directory)
        else:
            directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IblError(f"{directory}: cannot create the {what}: {exc.strerror}") from None
    return directory


def check_destinations(outputs, inputs) -> None:
    """Refuse, before anything is written, an output that would overwrite an input (after
    resolving symlinks and aliases), that two outputs share, or that cannot be written."""
    seen: dict[Path, Path] = {}
    resolved_inputs = {}
    for p in inputs:
        if p:
            resolved_inputs[Path(p).resolve()] = p
    for out in outputs:
        out = Path(out)
        resolved = out.resolve()
        if resolved in resolved_inputs:
            raise IblError(f"{out}: output would overwrite the input file {resolved_inputs[resolved]}")
        if resolved in seen:
            raise IblError(f"{out}: two outputs would be written to the same file")
        seen[resolved] = out
        if not out.parent.is_dir():
            raise IblError(f"{out}: directory does not exist ({out.parent})")
        if out.is_dir():
            raise IblError(f"{out}: output path is a directory")
        if not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
            raise IblError(f"{out}: output is not writable")
