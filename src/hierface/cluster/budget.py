"""The thread budget of a command: BLAS and OpenMP threads per worker thread.

A command that runs ``jobs`` threads of numpy work on a machine with ``C`` cores should give
each BLAS (and OpenMP) call ``max(1, C // jobs)`` threads: with BLAS's default of a thread per
core, two ``--jobs`` threads each start a multi-threaded BLAS and fight over the same cores
(``hierface train`` of model1 on the 1-minute GRID dev corpus, 2 cores: 1.46x slower than with
``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1``). The commands set this themselves, so nobody needs
the environment variables. A long-running server whose every session is one thread of numpy work
holds each BLAS (and OpenMP, and OpenCV) pool to one thread for the life of the process
(:func:`hold_thread_budget`).

:func:`release_free_heap` hands memory the process has freed back to the OS between stages: glibc keeps
freed heap (in every thread's arena) for reuse, so after the hierarchy of ``hierface train`` the
process held 600 MB on the 1-minute dev corpus of which 310 MB were free (1.07 GB after 63
minutes), and the speech stage started from there.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import threadpoolctl

__all__ = ["available_cores", "threads_per_job", "thread_budget", "hold_thread_budget", "release_free_heap"]

log = logging.getLogger(__name__)


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def threads_per_job(jobs: int, *, cores: int | None = None) -> int:
    """BLAS/OpenMP threads for each of ``jobs`` concurrent workers: ``max(1, cores // jobs)``."""
    cores = available_cores() if cores is None else int(cores)
    return max(1, cores // max(1, int(jobs)))


@contextlib.contextmanager
def thread_budget(jobs: int, *, cores: int | None = None) -> Iterator[int]:
    """Limit BLAS and OpenMP thread pools for ``jobs`` concurrent workers inside the block.

    Yields the per-call thread count; the previous limits are restored on exit.
    """
    from threadpoolctl import threadpool_limits

    n = threads_per_job(jobs, cores=cores)
    log.debug("thread budget: %d job(s), %d BLAS/OpenMP thread(s) each", jobs, n)
    with threadpool_limits(limits=n):
        yield n


def hold_thread_budget(threads: int = 1) -> threadpoolctl.threadpool_limits:
    """Limit the BLAS, OpenMP and OpenCV thread pools to ``threads`` for the rest of the process.

    For ``hierface serve``: every live session renders in its own thread, and a BLAS pool of a
    thread per core makes each small matrix product spin threads that fight the other sessions (and
    the encoder) for the cores (a live frame's reconstruction, compositing and JPEG on 2 cores:
    ~6.6 ms of CPU with one thread, 15-57 ms with BLAS's default depending on the machine's load).
    Call it once the libraries are loaded: a BLAS library loaded later keeps its own default.

    Returns the ``threadpoolctl`` limiter (``restore_original_limits()`` undoes the BLAS and OpenMP
    part; OpenCV's pool stays as set).
    """
    import cv2
    from threadpoolctl import threadpool_limits

    n = int(threads)
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    cv2.setNumThreads(n)
    log.debug("thread budget for the process: %d BLAS/OpenMP/OpenCV thread(s)", n)
    return threadpool_limits(limits=n)


def release_free_heap() -> bool:
    """Return the heap the process has freed to the OS (a garbage collection, then glibc's ``malloc_trim``).

    Returns False where there is no glibc (nothing else is done there); the memory in use is unchanged.
    """
    import ctypes
    import ctypes.util
    import gc

    gc.collect()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True
