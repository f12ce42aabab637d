"""Many assets in one command: a process pool (``--jobs N``) or a Dask cluster (``--dask``).

Each asset is one :func:`run_one` call, a plain function of picklable options, so the same
work runs in local processes or on Dask workers. Assets share the diffuse-map cache; the
cache's per-key lock makes the first asset that needs an HDR bake it while the others
wait and then read it (one HDR, one bake, whatever the number of workers). A failing
asset is reported and the others go on; the batch exits non-zero if any failed.

On SIGINT or SIGTERM the batch stops at once: queued assets are cancelled, the workers are
stopped (each aborts its transaction on the way out, so an asset is written whole or not
at all), temporaries of stopped workers are removed, and :class:`BatchInterrupted` carries
the assets that were written before it, which stay.

On a farm, point ``--cache-dir`` at storage every worker sees (with POSIX locks, e.g. NFS
v4 or a parallel file system) and ``--dask`` at the studio's scheduler
(``tcp://scheduler:8786``); ``--dask local`` starts a LocalCluster of ``--jobs`` worker
processes on this machine.
"""

from __future__ import annotations

import contextlib
import io
import time
from dataclasses import dataclass, field
from pathlib import Path

from stages.common.errors import IblError, Terminated
from stages.common.options import Option, OptionError, float_in, int_in, path

#: Schemes a Dask scheduler address may have (distributed's comm backends).
DASK_SCHEMES = ("tcp", "tls", "ucx", "ws", "wss", "inproc")


def dask_address(text: str) -> str:
    """``local``, or ``SCHEME://HOST[:PORT]`` (``tcp://scheduler:8786``)."""
    if text == "local":
        return text
    scheme, sep, rest = text.partition("://")
    host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not sep or scheme not in DASK_SCHEMES or not (host or rest) or (port and not port.isdigit()):
        raise OptionError(
            f"expected 'local' or SCHEME://HOST[:PORT] with SCHEME one of {', '.join(DASK_SCHEMES)}, got {text!r}")
    return text


#: The batch's options (flags of ``run`` only: not fields of a run's options).
BATCH_OPTIONS = (
    Option("out_dir", None, "batch: write each <scene stem>.ibl.usd into DIR (default: beside each scene)",
           parse=path, metavar="DIR"),
    Option("jobs", 1, "batch: run N assets at once in worker processes (or N LocalCluster workers)",
           parse=int_in(1, 1024), metavar="N"),
    Option("dask", None, "batch: run the assets on a Dask cluster (tcp://host:8786), or 'local' for a "
           "LocalCluster; --cache-dir must be storage every worker sees", parse=dask_address, metavar="ADDRESS"),
    Option("dask_timeout", 20.0, "batch: how long to wait for the Dask scheduler", parse=float_in(0.0, 86400.0),
           metavar="SECONDS"),
)


@dataclass
class JobResult:
    """What one asset's run did (picklable: it travels back from workers)."""

    scene: str
    ok: bool
    seconds: float
    output: str | None = None
    lit: int = 0
    baked: int = 0
    cached: int = 0
    error: str | None = None
    warnings: list[str] = field(default_factory=list)
    worker: str = ""


class BatchInterrupted(BaseException):
    """A batch stopped by SIGINT or SIGTERM (``cause``: the KeyboardInterrupt or the CLI's
    Terminated); ``done``: the results of the assets that finished before it; ``written``:
    the outputs that changed on disk during the batch (set by :func:`written_since`: a task
    a cluster was already running may finish after the signal, and its output is whole)."""

    def __init__(self, cause: BaseException, done: list):
        super().__init__(str(cause))
        self.cause, self.done = cause, done
        self.written: list[str] = []


def output_stamps(opts_list) -> dict:
    """Each asset's output path -> (size, mtime_ns) now (None: absent)."""
    import os

    out = {}
    for o in opts_list:
        p = str(o.output)
        try:
            st = os.stat(p)
            out[p] = (st.st_size, st.st_mtime_ns)
        except OSError:
            out[p] = None
    return out


def written_since(before: dict, opts_list) -> list[str]:
    """The outputs whose file appeared or changed since ``before`` (:func:`output_stamps`)."""
    now = output_stamps(opts_list)
    return [p for p, stamp in now.items() if stamp is not None and stamp != before.get(p)]


_IN_WORKER = False  # set in worker processes of --jobs (never in the CLI's own process)


def _worker_init() -> None:
    """A ``--jobs`` worker: SIGTERM (the batch stopping it) unwinds the running asset as
    Ctrl-C does, so its transaction is aborted before the worker exits (run_one); SIGINT
    from the terminal is left to the batch, which stops the workers itself."""
    import signal

    global _IN_WORKER
    _IN_WORKER = True

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_one(opts) -> JobResult:
    """Run one asset (``pipeline.run.RunOptions``); errors become a failed result, never a raise."""
    import os
    import socket

    from pipeline.run import run

    t0 = time.perf_counter()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    try:
        res = run(opts, stream=io.StringIO())
        return JobResult(str(opts.scene), True, time.perf_counter() - t0, str(res.output) if res.output else None,
                         res.lit, res.baked, res.cached, warnings=list(res.warnings), worker=worker)
    except IblError as exc:
        return JobResult(str(opts.scene), False, time.perf_counter() - t0, error=str(exc), worker=worker)
    except Exception as exc:  # a bug or a library failure on one asset must not stop the batch
        return JobResult(str(opts.scene), False, time.perf_counter() - t0,
                         error=f"{type(exc).__name__}: {exc}", worker=worker)
    except KeyboardInterrupt:
        if _IN_WORKER:  # stopped by the batch: the asset's transaction is aborted; leave now
            os._exit(143)
        raise


def _progress(total: int, stream):
    from tqdm import tqdm

    return tqdm(total=total, desc="assets", unit="asset", file=stream, leave=False, disable=None)


def run_local(opts_list, jobs: int, stream) -> list[JobResult]:
    """Run the assets in ``jobs`` worker processes (spawned: no state shared but the cache)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if jobs <= 1:
        out = []
        try:
            with _progress(len(opts_list), stream) as bar:
                for o in opts_list:
                    out.append(run_one(o))
                    bar.update(1)
        except (KeyboardInterrupt, Terminated) as exc:  # the running asset aborted its own transaction
            raise BatchInterrupted(exc, out) from None
        return out
    results: dict[int, JobResult] = {}
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init)
    try:
        futures = {pool.submit(run_one, o): i for i, o in enumerate(opts_list)}
        with _progress(len(opts_list), stream) as bar:
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
    except BaseException as exc:  # Ctrl-C, SIGTERM (Terminated), or anything else on the way out
        _stop_pool(pool, opts_list)
        if isinstance(exc, KeyboardInterrupt | Terminated):
            raise BatchInterrupted(exc, [results[i] for i in sorted(results)]) from None
        raise
    pool.shutdown(wait=True)
    return [results[i] for i in range(len(opts_list))]


def _stop_pool(pool, opts_list) -> None:
    """Cancel the queued assets, stop every worker (SIGTERM: each aborts its asset's
    transaction; SIGKILL after 10 s), then remove the temporaries of stopped workers beside
    the outputs."""
    from stages.common.atomic import sweep_stale

    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 10.0
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()
    sweep_stale({Path(o.output).parent for o in opts_list})  # the stopped workers' (their processes are gone)


def run_dask(opts_list, address: str, jobs: int, stream, timeout: float = 20.0) -> list[JobResult]:
    """Run the assets on a Dask cluster: ``address`` of a scheduler, or ``local`` for a
    LocalCluster of ``jobs`` single-threaded worker processes on loopback."""
    import logging

    try:
        import dask
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise IblError("--dask needs dask.distributed (pip install 'dask[distributed]')") from None
    # distributed's own log lines (INFO, and the errors of a cluster stopped by a signal:
    # "Couldn't gather keys") are not ours to print: silenced here and in its workers; what
    # fails reaches the user as the asset's FAILED row or the batch's one line
    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    dask.config.set({"logging.distributed": "critical"})
    cluster = None
    try:
        if address == "local":
            cluster = LocalCluster(n_workers=max(jobs, 1), threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None, silence_logs=logging.CRITICAL)
            client = Client(cluster)
        else:
            client = Client(address, timeout=f"{timeout}s")
    except OSError as exc:
        raise IblError(f"--dask {address}: cannot reach the scheduler: {exc}") from None
    results: dict[int, JobResult] = {}
    futures = []
    try:
        futures = client.map(run_one, opts_list, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        with _progress(len(opts_list), stream) as bar:
            for fut in as_completed(futures):
                i = index[fut.key]
                try:
                    results[i] = fut.result()
                except Exception as exc:  # the worker died or the task could not run there
                    results[i] = JobResult(str(opts_list[i].scene), False, 0.0, error=f"on the cluster: {exc}")
                bar.update(1)
        return [results[i] for i in range(len(opts_list))]
    except (KeyboardInterrupt, Terminated) as exc:
        with contextlib.suppress(Exception):
            client.cancel(futures, force=True)
        raise BatchInterrupted(exc, [results[i] for i in sorted(results)]) from None
    finally:
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()
            from stages.common.atomic import sweep_stale

            sweep_stale({Path(o.output).parent for o in opts_list})  # stopped local workers' temporaries


def summary_table(results: list[JobResult]) -> str:
    """One line per asset (status, seconds, meshes lit, maps baked/cached, output or error)."""
    width = max([len(Path(r.scene).name) for r in results] + [5])
    lines = [f"{'asset':<{width}}  status  seconds  lit  baked  cached  output / error"]
    for r in results:
        what = r.output if r.ok else r.error
        lines.append(f"{Path(r.scene).name:<{width}}  {'ok' if r.ok else 'FAILED':<6}  {r.seconds:7.2f}  "
                     f"{r.lit:>3}  {r.baked:>5}  {r.cached:>6}  {what}")
    failed = sum(not r.ok for r in results)
    lines.append(f"{len(results) - failed} of {len(results)} assets ok, {failed} failed; "
                 f"{sum(r.baked for r in results)} map(s) baked, {sum(r.cached for r in results)} from the cache")
    return "\n".join(lines)
