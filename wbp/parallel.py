"""Host threads for Warp's CPU backend: one launch split into slices that run at the same time.

Warp runs each CPU launch on the calling thread and releases the GIL while the kernel runs, so a launch
over independent items, split into T slices launched from T Python threads, runs on T cores at once
(measured: two threads, two cores, 2.0x on a compute-bound kernel). ``launch_unary`` and
``launch_messages`` split their particles, and ``Renderer`` its image rows, this way on the CPU
(``cpu_ranges``, ``run_parallel``); on CUDA nothing changes (one launch, graph-capturable). Only tile-free
kernels may be split: Warp's CPU backend keeps tile storage in one arena per process.

The thread count is ``cpu_threads()``: the cores this process may run on, or ``WBP_CPU_THREADS`` when set
(1 restores one launch per call).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable

import warp as wp

from .types import ConfigError

__all__ = ["cpu_ranges", "cpu_threads", "run_parallel", "slices"]

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_workers = 0
_pool_lock = threading.Lock()


def cpu_threads() -> int:
    """Threads for CPU launches: ``WBP_CPU_THREADS`` if set, else the cores this process may use.

    Raises:
        ConfigError: ``WBP_CPU_THREADS`` is not a positive integer (a ValueError, and a WbpError: the CLI
            prints it on one line).
    """
    env = os.environ.get("WBP_CPU_THREADS", "").strip()
    if env:
        if not env.isdigit() or int(env) < 1:
            raise ConfigError(f"WBP_CPU_THREADS must be a positive integer, got {env!r}")
        return int(env)
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def slices(n: int, threads: int, min_items: int = 8) -> list[tuple[int, int]]:
    """Split items 0 .. n-1 into at most ``threads`` contiguous half-open ranges of at least ``min_items``
    items each (fewer ranges when n is small; one range (0, n) for n <= min_items or threads <= 1), sizes
    differing by at most one."""
    k = max(1, min(int(threads), n // max(1, int(min_items))))
    bounds = [n * j // k for j in range(k + 1)]
    return [(bounds[j], bounds[j + 1]) for j in range(k)]


def cpu_ranges(
    device, n: int, threads: int | None, kernel, block_dim: int | None = None, per_thread: int = 1
) -> list[tuple[int, int]]:
    """The item slices of a launch over n items: ``slices(n, threads * per_thread)`` on a CPU device
    (threads: ``cpu_threads()`` when None), one range (0, n) elsewhere. When there are several,
    ``kernel``'s module is loaded here first, so that the pool threads do not all compile or load it at once.

    Args:
        device: The launch's Warp device.
        n: Items (particles) of the launch.
        threads: Host threads; None: ``cpu_threads()``.
        kernel: The Warp kernel to be launched on the slices (tile-free).
        block_dim: The block size it will be launched with (its module is compiled per block size).
        per_thread: Slices per thread, for ``run_parallel(..., workers=threads)`` to balance items of
            unequal cost (a thread that finishes early takes the next slice).
    """
    if not device.is_cpu:
        return [(0, n)]
    ranges = slices(n, (cpu_threads() if threads is None else threads) * max(1, int(per_thread)))
    if len(ranges) > 1:
        wp.load_module(kernel.module, device=device, block_dim=block_dim)
    return ranges


def _executor(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """The shared pool, with at least ``workers`` threads (a larger one replaces it; the old one is not shut
    down, since another thread may still be submitting to it, and its idle threads exit with the process)."""
    global _pool, _pool_workers
    with _pool_lock:
        if _pool is None or _pool_workers < workers:
            _pool_workers = max(workers, cpu_threads() - 1)
            _pool = concurrent.futures.ThreadPoolExecutor(_pool_workers, thread_name_prefix="wbp-cpu")
        return _pool


def run_parallel(fn: Callable[..., None], calls: list[tuple], workers: int | None = None) -> None:
    """Call ``fn(*args)`` once for every argument tuple of ``calls`` (a slice's start and stop, say) on
    ``workers`` threads at the same time (default: one per call), this thread among them; with fewer workers
    than calls each takes the next call not yet taken whenever it is free. Every call is made, also after
    one fails; returns when all are done and re-raises the first error."""
    n_workers = len(calls) if workers is None else max(1, min(int(workers), len(calls)))
    pending = iter(calls)
    lock = threading.Lock()
    errors: list[BaseException] = []

    def work() -> None:
        while True:
            with lock:
                args = next(pending, None)
            if args is None:
                return
            try:
                fn(*args)
            except BaseException as e:  # noqa: BLE001 - re-raised below, after every call is made
                errors.append(e)

    if n_workers > 1:
        pool = _executor(n_workers - 1)
        futures = [pool.submit(work) for _ in range(n_workers - 1)]
        work()
        concurrent.futures.wait(futures)
    else:
        work()
    if errors:
        raise errors[0]
