"""Scale-out: run one function over many scenes, in process, on every GPU of a machine, or on a Ray cluster.

``map_scenes(fn, items, devices, ray_address)`` calls ``fn(item, device)`` for every item and returns one
``Result`` per item, in item order, whichever way the work ran:

- in process (``devices`` None or one device, no ``ray_address``): a plain loop in this process;
- one worker process per device (several devices): a ``concurrent.futures.ProcessPoolExecutor`` with the
  "spawn" context and one worker per device. Each worker takes one device from a queue when it starts and
  keeps it; items are handed to whichever worker is idle by the executor's own call queue (no scheduler
  of ours). A CUDA worker is pinned through ``CUDA_VISIBLE_DEVICES`` before Warp initialises, so inside it
  the device is ``cuda:0``; the ``Result`` records the device as given (``cuda:1``). CPU workers share
  the cores: each launches with cores // (CPU workers) host threads (``WBP_CPU_THREADS``, wbp.parallel)
  unless that is set;
- Ray tasks (``ray_address``): ``ray.remote(num_gpus=1)`` for CUDA work, else ``num_cpus=1``, on the
  cluster at ``ray_address`` (``"local"`` starts a local instance; an already initialised Ray is reused).
  Ray pins a GPU task through ``CUDA_VISIBLE_DEVICES`` and, by default, runs each GPU task in a fresh
  worker process (``max_calls=1``), so Warp always initialises on the GPU the task was given.

Warp is initialised inside every worker (spawned processes inherit nothing from this one). ``fn`` must be
a top-level (importable) function and the items and return values picklable; items should be small (scene
folder paths plus settings), so every worker reads its scene itself. With Ray on several machines the
paths must therefore name a shared file system.

An exception in one item is caught where it ran and becomes an error ``Result`` (exception type, message,
traceback); it is logged on the ``wbp.distributed`` logger and the other items complete. A worker process
that dies (a crash in native code, an out-of-memory kill) fails only the item it ran (``WorkerDied``: the
items that had started run again one at a time to tell which), and the rest go on in a new pool. A worker
that fails to start (Warp cannot open its device) hands its items to the workers that did start. Ctrl-C
(or any exception in the parent, ``on_result``'s included) stops the worker processes and propagates; a
parent killed outright (SIGKILL, or a SIGTERM that the CLI does not turn into an exception) takes its worker
processes with it (``_die_with_parent``), so none is left running, or holding a GPU, under init.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from .types import WbpError

__all__ = ["Result", "add_scaleout_options", "map_scenes", "parse_devices", "summarize"]

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Result:
    """The outcome of ``fn(item, device)`` for one item."""

    index: int
    """Position of the item in the input."""
    item: Any
    """The item itself."""
    device: str
    """Device the item ran on, as given (``cuda:1``, ``cpu``; ``ray:cuda`` / ``ray:cpu`` for Ray tasks)."""
    value: Any = None
    """What ``fn`` returned (None on failure)."""
    error_type: str | None = None
    """Exception class name on failure, else None."""
    error: str | None = None
    """Exception message on failure, else None."""
    traceback: str | None = None
    """Formatted traceback on failure, else None."""
    seconds: float = 0.0
    """Wall time of ``fn`` [s]."""
    rerun: bool = False
    """Whether the item ran again, alone, after a worker process died while it (or its neighbour) ran."""

    @property
    def ok(self) -> bool:
        """Whether the item succeeded."""
        return self.error_type is None

    def one_line(self) -> str:
        """The failure as one line: ``Type: first line of the message`` (empty when ok)."""
        if self.ok:
            return ""
        first = (self.error or "").strip().splitlines()
        return f"{self.error_type}: {first[0] if first else ''}".rstrip(": ")


def parse_devices(spec: str | Sequence[str] | None) -> list[str] | None:
    """Devices from a comma-separated list (``"cuda:0,cuda:1"``), or None when none are given.

    Raises:
        ValueError: An entry is empty or is neither ``cpu`` nor ``cuda[:N]``.
    """
    if spec is None:
        return None
    parts = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec)]
    out = []
    for p in parts:
        kind, colon, idx = p.partition(":")
        if kind not in ("cpu", "cuda") or (colon and not idx.isdigit()) or (kind == "cpu" and colon):
            raise ValueError(f"bad device {p!r} in {spec!r}; expected cpu or cuda:N")
        out.append(f"cuda:{int(idx or 0)}" if kind == "cuda" else "cpu")  # cuda:01 is cuda:1
    return out or None


def add_scaleout_options(p: argparse.ArgumentParser) -> None:
    """Add ``--devices`` and ``--ray`` (the ``map_scenes`` arguments) to a subcommand's parser."""
    p.add_argument(
        "--devices",
        default=None,
        help="comma-separated devices, one worker process each (e.g. cuda:0,cuda:1 or cpu,cpu)",
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run the scenes as Ray tasks on this cluster ('auto', 'ray://host:10001'; 'local' starts one)",
    )


# ---------------------------------------------------------------------------------------------------------
# Running one item (in whatever process)
# ---------------------------------------------------------------------------------------------------------


def _call(fn: Callable, index: int, item: Any, device: str, label: str) -> Result:
    t0 = time.perf_counter()
    try:
        value = fn(item, device)
    except Exception as e:  # one item's failure must not stop the others
        return Result(
            index=index,
            item=item,
            device=label,
            error_type=type(e).__name__,
            error=str(e),
            traceback=traceback.format_exc(),
            seconds=time.perf_counter() - t0,
        )
    return Result(index=index, item=item, device=label, value=value, seconds=time.perf_counter() - t0)


def _init_warp(device: str) -> None:
    import warp as wp

    from . import quiet_warp

    # Workers stay quiet (no init banner or module-load lines per process); the parent reports.
    quiet_warp()
    wp.init()
    wp.get_device(device)  # fails here, once, if the device is absent


def _pin_cuda(device: str) -> str:
    """Restrict this (fresh) process to one GPU before CUDA initialises; returns the local device name."""
    if not device.startswith("cuda"):
        return device
    index = int(device.partition(":")[2] or 0)
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible:  # cuda:N counts within the parent's visible devices
        ids = [v.strip() for v in visible.split(",") if v.strip()]
        if index >= len(ids):
            raise RuntimeError(
                f"{device}: only {len(ids)} device(s) visible (CUDA_VISIBLE_DEVICES={visible})"
            )
        os.environ["CUDA_VISIBLE_DEVICES"] = ids[index]
    else:
        os.environ["CUDA_VISIBLE_DEVICES"] = str(index)
    return "cuda:0"


# State of a pool worker process (set once by _pool_init, read by _pool_run).
_WORKER: dict[str, Any] = {}


PARENT_POLL_S = 0.5
"""How often a pool worker looks whether its parent is still alive [s] (where the kernel cannot tell it)."""


def _die_with_parent(parent: int) -> None:
    """End this worker process when ``parent`` (the process that started it) is gone: at once on Linux
    (``PR_SET_PDEATHSIG``), else within ``PARENT_POLL_S`` by a watching thread (on Linux too, in case the
    kernel's signal could not be asked for). A worker left behind would finish its item, write its output
    after the run was given up, and then wait for work for good, holding its device."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="wbp-parent-watch", daemon=True).start()


def _pool_init(device_queue, cpu_threads: int | None = None, started=None, parent: int | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the workers itself
    if parent is not None:
        _die_with_parent(parent)
    device = device_queue.get()
    _WORKER["label"] = device
    _WORKER["started"] = started
    if device == "cpu" and cpu_threads and "WBP_CPU_THREADS" not in os.environ:
        os.environ["WBP_CPU_THREADS"] = str(cpu_threads)  # CPU workers share the cores (wbp.parallel)
    try:
        _WORKER["device"] = _pin_cuda(device)
        _init_warp(_WORKER["device"])
    except Exception as e:  # reported with every item this worker takes, instead of breaking the pool
        pinned = (
            f" (CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES')})" if device != "cpu" else ""
        )
        _WORKER["init_error"] = (type(e).__name__, f"worker for {device} failed to start{pinned}: {e}")


@dataclasses.dataclass
class _NotRun:
    """What a worker that failed to start hands back for an item: the item goes to the other workers."""

    pid: int
    device: str
    error_type: str
    error: str


def _pool_run(fn: Callable, index: int, item: Any) -> Result | _NotRun:
    if "init_error" in _WORKER:
        return _NotRun(os.getpid(), _WORKER["label"], *_WORKER["init_error"])
    if _WORKER.get("started") is not None:
        _WORKER["started"][index] = 1  # shared memory: the parent sees it if this process dies
    return _call(fn, index, item, _WORKER["device"], _WORKER["label"])


def _ray_run(fn: Callable, index: int, item: Any, use_gpu: bool) -> Result:
    # Ray has set CUDA_VISIBLE_DEVICES to the task's GPU, so it is cuda:0 here.
    device = "cuda:0" if use_gpu else "cpu"
    label = "ray:cuda" if use_gpu else "ray:cpu"
    if not use_gpu and "WBP_CPU_THREADS" not in os.environ:
        os.environ["WBP_CPU_THREADS"] = "1"  # the task holds num_cpus=1 (wbp.parallel)
    try:
        _init_warp(device)
    except Exception as e:
        return Result(index=index, item=item, device=label, error_type=type(e).__name__, error=str(e))
    return _call(fn, index, item, device, label)


# ---------------------------------------------------------------------------------------------------------
# The three ways
# ---------------------------------------------------------------------------------------------------------


def _bar(n: int, progress: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=n, desc=desc, unit="scene", disable=not progress)


def _in_process(fn, items, device, progress, on_result) -> list[Result]:
    out = []
    with _bar(len(items), progress, f"scenes on {device}") as bar:
        for i, item in enumerate(items):
            out.append(_call(fn, i, item, device, device))
            on_result(out[-1])
            bar.update()
    return out


def _process_pool(fn, items, devices, progress, on_result) -> list[Result]:
    """The items over one worker process per device. A worker process that dies (a crash in native code, an
    out-of-memory kill) breaks the executor; the items that had started then run again one at a time, so
    that the one whose worker dies again fails alone (``WorkerDied``), and the others go on in a new pool.
    A worker that fails to start (its GPU is absent or taken) hands back every item it takes; those run in a
    new pool without its device, and fail with its reason only when no worker started."""
    out: list[Result | None] = [None] * len(items)
    with _bar(len(items), progress, f"scenes on {len(devices)} workers") as bar:

        def finish(i: int, result: Result) -> None:
            out[i] = result
            on_result(result)
            bar.update()

        devices = list(devices)
        todo = list(range(len(items)))
        while todo:
            started, broken, dead = _pool_round(fn, items, todo, devices, finish)
            todo = [i for i in todo if out[i] is None]
            for failed in dead:  # its items were handed back: they go to the workers that did start
                devices.remove(failed.device)
                log.warning("%s; its items go to the %d other worker(s)", failed.error, len(devices))
            if dead and not devices:  # no worker started: each item fails with the last one's reason
                last = dead[-1]
                for i in todo:
                    kind, error = last.error_type, last.error
                    finish(
                        i, Result(index=i, item=items[i], device=last.device, error_type=kind, error=error)
                    )
                break
            if not broken:
                continue  # the items handed back (if any) run in a new pool of the workers that started
            suspects = [i for i in todo if i in started]
            log.warning(
                "a worker process died (%s); rerunning %d started item(s) alone", broken, len(suspects)
            )
            for i in suspects:
                alone = lambda j, r: finish(j, dataclasses.replace(r, rerun=True))  # noqa: E731
                _, again, _ = _pool_round(fn, items, [i], devices[:1], alone)
                if again and out[i] is None:
                    error = f"its worker process died while running it ({again})"
                    finish(
                        i,
                        Result(
                            index=i,
                            item=items[i],
                            device=devices[0],
                            error_type="WorkerDied",
                            error=error,
                            rerun=True,
                        ),
                    )
            if not suspects:  # the workers died before they ran anything: no new pool would do better
                for i in todo:
                    error = f"the worker processes died before running it ({broken})"
                    finish(
                        i, Result(index=i, item=items[i], device="?", error_type="WorkerDied", error=error)
                    )
            todo = [i for i in todo if out[i] is None]
    return out  # type: ignore[return-value]


def _pool_round(fn, items, indices, devices, finish) -> tuple[set[int], str | None, list[_NotRun]]:
    """Run ``items[indices]`` on a fresh pool of one worker per device; ``finish(i, result)`` for every item
    that completed. Returns the indices whose run started, why a worker process died (else None), and one
    ``_NotRun`` per worker that failed to start (the items it took are left unfinished). Any exception here
    (Ctrl-C) cancels what is queued and terminates the workers before it propagates."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from .parallel import cpu_threads

    ctx = mp.get_context("spawn")
    # A flag per item in shared memory, not a queue: the parent reads it only after the round, and a pipe's
    # buffer holds a few thousand indices (a larger batch blocked its workers for good).
    queue, started_flags = ctx.Queue(), ctx.Array("b", len(items), lock=False)
    for d in devices:
        queue.put(d)
    n_cpu = sum(d == "cpu" for d in devices)
    threads = max(1, cpu_threads() // n_cpu) if n_cpu else None
    pool = ProcessPoolExecutor(
        len(devices),
        mp_context=ctx,
        initializer=_pool_init,
        initargs=(queue, threads, started_flags, os.getpid()),
    )
    broken, dead = None, {}
    try:
        futures = {pool.submit(_pool_run, fn, i, items[i]): i for i in indices}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                result = fut.result()
            except BrokenProcessPool as e:
                broken = str(e) or "BrokenProcessPool"
                continue
            except Exception as e:  # a result that did not pickle
                result = Result(index=i, item=items[i], device="?", error_type=type(e).__name__, error=str(e))
            if isinstance(result, _NotRun):
                dead[result.pid] = result
                continue
            finish(i, result)
    except BaseException:
        procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        raise
    pool.shutdown(wait=True)
    started = {i for i in indices if started_flags[i]}
    return started, broken, list(dead.values())


def _ray(fn, items, devices, ray_address, progress, on_result) -> list[Result]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'wbp[ray]'") from None
    started = False
    if not ray.is_initialized():
        try:
            ray.init(address=None if ray_address == "local" else ray_address, log_to_driver=False)
        except ConnectionError as e:  # no cluster there: a one-line error, not Ray's traceback
            raise WbpError(f"--ray {ray_address}: cannot connect to a Ray cluster ({e})") from None
        started = True
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        use_gpu = any(d.startswith("cuda") for d in devices) if devices else gpus > 0
        if use_gpu and gpus <= 0:  # the tasks could never be scheduled: Ray would wait for a GPU for good
            where = "a local Ray instance" if ray_address == "local" else f"the Ray cluster at {ray_address}"
            raise RuntimeError(f"{where} has no GPU for the CUDA tasks asked for; give a CPU device")
        # max_calls=1 (Ray's default for GPU tasks, stated here): a fresh worker per GPU task, so Warp never
        # keeps a context on a GPU that Ray has since given to another task.
        resources = {"num_gpus": 1, "max_calls": 1} if use_gpu else {"num_cpus": 1}
        task = ray.remote(**resources)(_ray_run)
        refs = [task.remote(fn, i, item, use_gpu) for i, item in enumerate(items)]
        index = {ref: i for i, ref in enumerate(refs)}
        out: list[Result | None] = [None] * len(items)
        pending = list(refs)
        with _bar(len(items), progress, "scenes on ray") as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index[ref]
                    try:
                        out[i] = ray.get(ref)
                    except Exception as e:  # the worker died or the task could not run
                        out[i] = Result(
                            index=i, item=items[i], device="ray", error_type=type(e).__name__, error=str(e)
                        )
                    on_result(out[i])
                    bar.update()
        return out  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def map_scenes(
    fn: Callable[[Any, str], Any],
    items: Sequence[Any],
    devices: list[str] | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    on_result: Callable[[Result], None] | None = None,
) -> list[Result]:
    """Run ``fn(item, device)`` for every item, in process, one process per device, or as Ray tasks.

    Args:
        fn: A top-level (picklable) function of (item, Warp device); its return value must pickle.
        items: Picklable work items (e.g. scene folder paths plus settings).
        devices: Devices to spread the items over (``["cuda:0", "cuda:1"]``; the same device may appear
            more than once for several workers on it). None or one device: run in this process (default
            ``cuda:0`` when present, else ``cpu``). With ``ray_address``, only their kind counts (any CUDA
            device: one GPU per task); None there means GPU tasks when the cluster has GPUs.
        ray_address: Address of a running Ray cluster (``ray.init(address=...)``), ``"auto"``, or
            ``"local"`` to start a local instance. None: no Ray.
        progress: Show a progress bar over the items.
        on_result: Called in this process with each ``Result`` as it arrives (completion order), e.g. to
            save partial output of a long run.

    Returns:
        One ``Result`` per item, in item order; failed items carry the exception (``Result.ok`` False).
    """
    items = list(items)
    on_result = on_result or (lambda r: None)
    if ray_address is not None:
        results = _ray(fn, items, devices, ray_address, progress, on_result)
    elif devices is None or len(devices) <= 1:
        if devices:
            device = devices[0]
        else:
            import warp as wp

            device = "cuda:0" if wp.is_cuda_available() else "cpu"
        results = _in_process(fn, items, device, progress, on_result)
    else:
        results = _process_pool(fn, items, devices, progress, on_result)
    for r in results:  # the caller reports failures (they are in the results): a warning here printed twice
        if not r.ok:
            log.debug("item %d (%s) failed on %s: %s", r.index, r.item, r.device, r.one_line())
            if r.traceback:
                log.debug("%s", r.traceback)
    return results


def summarize(results: Sequence[Result], seconds: float, name: Callable[[Any], str] = str) -> str:
    """A short report: counts, the one-line error of each failure, total time and items per second.

    Args:
        results: What ``map_scenes`` returned.
        seconds: Total wall time [s].
        name: How to name an item in the failure lines.
    """
    ok = sum(r.ok for r in results)
    failed = [r for r in results if not r.ok]
    rate = len(results) / seconds if seconds > 0 else float("inf")
    rerun = sum(r.rerun for r in results)
    again = f" ({rerun} run again alone after a worker process died)" if rerun else ""
    lines = [f"{ok} ok, {len(failed)} failed{again}, {seconds:.1f} s, {rate:.2f} scenes/s"]
    lines += [f"  failed: {name(r.item)}: {r.one_line()}" for r in failed]
    return "\n".join(lines)
