"""wbp.parallel: the particle slices, the thread count and the threaded calls."""

import threading

import pytest

from wbp.parallel import cpu_threads, run_parallel, slices


def test_slices_cover_in_order_and_balanced():
    """Slices are contiguous, cover 0 .. n-1 once, differ in size by at most one and hold >= min_items."""
    assert slices(300, 2) == [(0, 150), (150, 300)]
    assert slices(10, 4, min_items=8) == [(0, 10)]  # too few items to split
    assert slices(7, 1) == [(0, 7)] and slices(0, 4) == [(0, 0)]
    for n, threads in [(301, 3), (1000, 7), (33, 4), (64, 64)]:
        ranges = slices(n, threads, min_items=8)
        assert ranges[0][0] == 0 and ranges[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:], strict=False))
        sizes = [b - a for a, b in ranges]
        assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 8 and len(ranges) <= threads


def test_cpu_threads_from_environment(monkeypatch):
    """WBP_CPU_THREADS overrides the core count; anything but a positive integer is refused."""
    monkeypatch.setenv("WBP_CPU_THREADS", "3")
    assert cpu_threads() == 3
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv("WBP_CPU_THREADS", bad)
        with pytest.raises(ValueError, match="WBP_CPU_THREADS"):
            cpu_threads()
    monkeypatch.delenv("WBP_CPU_THREADS")
    assert cpu_threads() >= 1


def test_run_parallel_calls_every_range_at_once_and_reraises():
    """Every range is called once, the first on this thread and the others concurrently; an error in any
    range is raised after all have finished."""
    barrier = threading.Barrier(3, timeout=10)  # passes only if the three calls run at the same time
    seen, threads = [], set()

    def fn(a, b):
        barrier.wait()
        seen.append((a, b))
        threads.add(threading.get_ident())

    ranges = [(0, 2), (2, 4), (4, 6)]
    run_parallel(fn, ranges)
    assert sorted(seen) == ranges and threading.get_ident() in threads and len(threads) == 3

    done = []

    def failing(a, b):
        if a == 2:
            raise RuntimeError("slice 2 failed")
        done.append(a)

    with pytest.raises(RuntimeError, match="slice 2 failed"):
        run_parallel(failing, ranges)
    assert sorted(done) == [0, 4]


def test_run_parallel_with_fewer_workers_takes_calls_as_workers_free():
    """With 2 workers for 7 calls every call is made once, never more than two at a time, on two threads
    (this one among them), and a slow call does not hold back the others: the other worker takes them; an
    error is raised after every call is made."""
    import time

    lock = threading.Lock()
    running, peak, seen, threads = [0], [0], [], {}

    def fn(k):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.6 if k == 0 else 0.01)
        with lock:
            running[0] -= 1
            seen.append(k)
            threads[k] = threading.get_ident()

    calls = [(k,) for k in range(7)]
    run_parallel(fn, calls, workers=2)
    assert sorted(seen) == list(range(7)) and peak[0] == 2
    assert len(set(threads.values())) == 2 and threading.get_ident() in threads.values()
    # the slow first call's thread made no other: the other worker took all six meanwhile
    assert all(threads[k] != threads[0] for k in range(1, 7))

    done = []

    def failing(k):
        if k == 1:
            raise RuntimeError("call 1 failed")
        done.append(k)

    with pytest.raises(RuntimeError, match="call 1 failed"):
        run_parallel(failing, calls, workers=3)
    assert sorted(done) == [0, 2, 3, 4, 5, 6]
