"""Executors of cells: in-process, a local process pool, a Dask cluster.

Every executor yields the rows of each cell as it finishes; workers get their share of
the CPU threads and exit with the runner.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

from threadpoolctl import threadpool_limits

from .cells import run_cell
from .errors import RunnerError

__all__ = ["EXECUTORS", "THREAD_ENV", "process_pool", "worker_share"]


def _inprocess(cells, jobs, scheduler):
    for c in cells:
        yield run_cell(c)


#: The thread-count variables a library reads when it is first loaded (OpenMP's, which
#: torch's intra-op pool follows, and the BLAS libraries'): a worker sets them to its share.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_threads(threads: int) -> None:
    """A worker process's initializer: its thread pools get ``threads`` threads, so
    ``jobs`` workers share the CPUs instead of each running one thread per CPU.

    The pools already loaded (numpy's BLAS) are limited by threadpoolctl; the libraries a
    cell loads later read :data:`THREAD_ENV`, set here where the user has not set them
    (torch sizes its intra-op pool by ``OMP_NUM_THREADS`` when it starts, and is limited
    directly when the worker inherited it started). Oversubscribed pools slow the
    neural proofs and audits severalfold (timings: benchmarks/README.md)."""
    torch = sys.modules.get("torch")
    if torch is not None and "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(threads)
    for var in THREAD_ENV:
        os.environ.setdefault(var, str(threads))
    threadpool_limits(limits=threads)


def _worker_init(threads: int, runner: int) -> None:
    """A pool worker's initializer: its threads (``_worker_threads``), and it exits when
    the runner ``runner`` (a pid) that started it dies (``_exit_with_parent``)."""
    _worker_threads(threads)
    _exit_with_parent(runner)


def _exit_with_parent(parent: int, interval: float = 1.0) -> None:
    """Exit this process once its parent, the process ``parent``, is gone (a daemon
    thread checks every ``interval`` seconds, and this call checks at once). A runner
    killed with SIGKILL left its pool's workers alive and idle for good, each blocked on
    a queue whose writers it holds itself; a cell they are running has nobody to write its
    rows. The parent's pid comes from the parent: a worker that read ``os.getppid()``
    itself and started slowly (a loaded machine) read it after a runner killed in the
    meantime, got its adopter's pid, and watched that for good."""

    if os.getppid() != parent:
        os._exit(1)

    def watch():
        while True:
            time.sleep(interval)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="roacompare-parent-watch", daemon=True).start()


def process_pool(jobs: int):
    """A pool of ``jobs`` worker processes that share the CPUs: each worker's thread pools
    get ``cpu_count // jobs`` threads (see ``_worker_threads``), and each exits when the
    runner dies."""
    return ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init, initargs=(worker_share(jobs), os.getpid()))


def worker_share(jobs: int) -> int:
    """A worker's BLAS / OpenMP / torch threads when ``jobs`` workers share this machine's CPUs."""
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


def _processes(cells, jobs, scheduler):
    pool = process_pool(jobs)
    try:
        futures = [pool.submit(run_cell, c) for c in cells]
        for f in as_completed(futures):
            yield f.result()
    except BaseException:
        # An interrupt, a cell's error or the caller closing the run: stop now. Waiting
        # for the running cells (minutes for a neural synthesis), or letting the cells
        # already queued to a worker start, would only compute rows nobody writes.
        _stop_workers(pool)
        raise
    pool.shutdown()


def _stop_workers(pool) -> None:
    """Cancel a process pool's pending cells and terminate its workers, running cells
    included (their rows are lost: the runner writes a cell's rows only once it returns)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:  # (it cancels the pending cells too)
        terminate()
        return
    # the workers, read before the shutdown (which lets the pool forget them)
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in workers:
        if p.is_alive():
            p.terminate()
    for p in workers:
        p.join()


def _dask(cells, jobs, scheduler):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise RunnerError("the dask executor needs the 'dask' extra: pip install 'roacompare[dask]'") from None
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise RunnerError(f"Dask scheduler at {scheduler!r} does not answer: {exc}") from None
        else:
            cluster = LocalCluster(
                host="127.0.0.1", n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        with client:
            futures = [client.submit(run_cell, c, pure=False) for c in cells]
            for f in as_completed(futures):
                yield f.result()
    finally:
        if cluster is not None:
            cluster.close()


EXECUTORS = {"inprocess": _inprocess, "processes": _processes, "dask": _dask}
