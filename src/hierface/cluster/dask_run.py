"""Dask start-up for the commands: connect to a scheduler, or start a local cluster, or neither.

``--scheduler ADDRESS`` (or the ``DASK_SCHEDULER_ADDRESS`` environment variable) connects to a
running scheduler (``dask scheduler`` + ``dask worker ADDRESS`` on the machines; ``docs/cluster.md``);
``--workers N`` starts a local cluster of ``N`` single-threaded worker processes; with neither the
command runs in this process as before. The dashboard link is printed when there is one.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence

from hierface.errors import HierfaceError
from hierface.progress import PROGRESS_LINE_S  # one interval for every progress line in a log

__all__ = ["ClusterError", "SYNC", "scheduler_address", "open_client", "compute", "report_progress",
           "as_completed_results",
           "add_cluster_options", "worker_environ"]

log = logging.getLogger(__name__)

ENV_VAR = "DASK_SCHEDULER_ADDRESS"


class ClusterError(HierfaceError):
    """The Dask scheduler cannot be reached, or cluster options contradict each other."""


def add_cluster_options(parser) -> None:
    """``--scheduler`` and ``--workers`` for a command's argument parser."""
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help=f"run the work on this Dask scheduler (e.g. tcp://host:8786; default: ${ENV_VAR} if "
                             "set). Workers must see the same files (corpus, videos, output folder)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="start a local Dask cluster of N worker processes for the work")


def scheduler_address(scheduler: str | None) -> str | None:
    """The scheduler to use: the option, else ``$DASK_SCHEDULER_ADDRESS``, else ``None``."""
    return scheduler or os.environ.get(ENV_VAR) or None


@contextlib.contextmanager
def open_client(*, scheduler: str | None = None, workers: int | None = None, say=print,
                timeout: float = 20.0) -> Iterator[object | None]:
    """A ``distributed.Client`` for the command, or ``None`` for the single-process path.

    Parameters
    ----------
    scheduler : scheduler address (``$DASK_SCHEDULER_ADDRESS`` when ``None``).
    workers : start a ``LocalCluster`` of this many single-threaded worker processes.
    say : where the dashboard line goes.
    """
    address = scheduler_address(scheduler)
    if address and workers:
        raise ClusterError("give either --scheduler (or DASK_SCHEDULER_ADDRESS) or --workers, not both")
    if workers is not None and workers < 1:
        raise ClusterError(f"--workers must be >= 1, got {workers}")
    if not address and not workers:
        yield None
        return
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    try:
        if address:
            try:
                client = Client(address, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise ClusterError(f"cannot reach the Dask scheduler at {address} ({exc}); start one with "
                                   "`dask scheduler` or check the address") from None
        else:
            with dask.config.set({"distributed.nanny.pre-spawn-environ": worker_environ()}):
                cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                       dashboard_address=":0")
            client = Client(cluster)
        with client:
            link = getattr(client, "dashboard_link", None)
            n = len(client.scheduler_info().get("workers", {}))
            say(f"dask: {n} worker(s) at {client.scheduler.address}" + (f"; dashboard {link}" if link else ""))
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def worker_environ() -> dict:
    """The environment Dask's nannies give local worker processes, without ``MALLOC_TRIM_THRESHOLD_``.

    Dask sets ``MALLOC_TRIM_THRESHOLD_=65536`` so that workers hand freed memory back to the OS. Setting
    it switches off glibc's adaptive mmap threshold, so every large numpy temporary of the training tasks
    is a fresh mapping that must be faulted in again: a chunk PCA and its merges (face-sized, one core)
    took 7.2-7.4 s of wall time with it against 5.9-6.1 s without. The single-threaded BLAS settings are
    kept.
    """
    import dask

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    return env


#: pass this instead of a client to run the same task graph on Dask's synchronous scheduler
#: (one thread, in order: tests and debugging)
SYNC = "synchronous"


def compute(client, tasks: Sequence, *, progress: bool, retries: int = 0, label: str = "cluster") -> list:
    """Compute ``dask.delayed`` tasks on ``client`` (a ``distributed.Client``, or :data:`SYNC`).

    With ``progress``, on a terminal Dask's progress bar is shown; when stderr is not a terminal (a log
    file), one line ``LABEL: k/n tasks done`` every :data:`PROGRESS_LINE_S` seconds and at the end, so
    that a log is not flooded with bar redraws.
    """
    import sys

    import dask

    if client == SYNC:
        return list(dask.compute(*tasks, scheduler="synchronous"))
    from distributed import progress as bar, wait

    futures = client.compute(list(tasks), retries=retries)
    if progress and sys.stderr.isatty():
        bar(futures)
    elif progress:
        report_progress(futures, label=label, stream=sys.stderr)
    wait(futures)
    return client.gather(futures)


def report_progress(futures: Sequence, *, label: str, stream, every_s: float | None = None) -> None:
    """Write ``LABEL: k/n tasks done`` to ``stream`` as ``futures`` finish: at most one line per ``every_s``
    seconds (default :data:`PROGRESS_LINE_S`), and always the last one. Failed tasks count as done (their
    error is raised by the caller's ``gather``)."""
    import time

    from distributed import as_completed

    every = PROGRESS_LINE_S if every_s is None else float(every_s)
    n, done, last = len(futures), 0, time.monotonic()
    for _ in as_completed(list(futures)):
        done += 1
        now = time.monotonic()
        if done == n or now - last >= every:
            print(f"{label}: {done}/{n} tasks done", file=stream, flush=True)
            last = now


def as_completed_results(client, tasks: Sequence, *, retries: int = 0):
    """Yield the results of ``dask.delayed`` tasks as they finish (in order with :data:`SYNC`)."""
    if client == SYNC:
        for t in tasks:
            yield t.compute(scheduler="synchronous")
        return
    from distributed import as_completed

    futures = client.compute(list(tasks), retries=retries)
    try:
        for fut in as_completed(futures):
            yield fut.result()
    except BaseException:
        client.cancel(futures)
        raise
