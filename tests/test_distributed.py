"""Scale-out (wbp.distributed): worker processes and Ray match one process; failures stay local."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from wbp.apps.cli import main
from wbp.distributed import _pin_cuda, map_scenes, parse_devices

ARGS = ["--particles", "30", "--iterations", "3"]


def _probe(item, device):
    """Worker-side probe: fails on negative items, else reports where and how it ran."""
    import warp as wp

    if item < 0:
        raise ValueError(f"negative item {item}")
    time.sleep(0.3)  # long enough that both workers take items
    from wbp.parallel import cpu_threads

    return {
        "square": item * item,
        "pid": os.getpid(),
        "device": device,
        "warp": wp.is_cpu_available(),
        "threads": cpu_threads(),
    }


def _crashy(item, device):
    """Worker-side: item 2 kills its worker process (as a crash in native code would), the others take a
    moment and report themselves."""
    if item == 2:
        time.sleep(0.2)  # its neighbour is running when it dies
        os._exit(3)
    time.sleep(0.3)
    return item * 10


def _marking(item, device):
    """Worker-side: leaves a file per item started (item = (folder, i)), then takes a while."""
    folder, i = item
    (folder / f"started_{i}").write_text("")
    time.sleep(1.0)
    return i


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three small synthetic scene folders (160x120, two tools each) under one batch folder."""
    out = tmp_path_factory.mktemp("batch")
    args = ["synth", "--out", str(out), "--scenes", "3", "--clutter", "none", "--tools", "2"]
    assert main([*args, "--seed", "5", "--width", "160", "--height", "120", "--device", "cpu"]) == 0
    return out


@pytest.fixture(scope="module")
def single(scenes, tmp_path_factory):
    """The batch localised in this process: estimate.json bytes by scene name."""
    out = tmp_path_factory.mktemp("single")
    assert main(["localize", str(scenes), "--out", str(out), "--device", "cpu", *ARGS]) == 0
    return _estimates(out)


def _estimates(out):
    return {p.parent.name: p.read_bytes() for p in sorted(out.glob("*/estimate.json"))}


def test_parse_devices_and_cuda_pinning(monkeypatch):
    """Device lists parse; a CUDA worker is pinned to its GPU (counted within CUDA_VISIBLE_DEVICES)."""
    assert parse_devices("cuda:0, cuda:1") == ["cuda:0", "cuda:1"]
    assert parse_devices("cpu,cpu") == ["cpu", "cpu"] and parse_devices(None) is None
    assert parse_devices("cuda,cuda:01") == ["cuda:0", "cuda:1"]  # as Warp names them
    for bad in ("gpu0", "cuda:", "cpu:", "cpu:0", "cuda:-1", "cuda:x", "cpu,,cpu"):
        with pytest.raises(ValueError, match="bad device"):
            parse_devices(bad)
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert _pin_cuda("cuda:1") == "cuda:0" and os.environ["CUDA_VISIBLE_DEVICES"] == "1"
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6")
    assert _pin_cuda("cuda:1") == "cuda:0" and os.environ["CUDA_VISIBLE_DEVICES"] == "6"
    assert _pin_cuda("cpu") == "cpu"


def test_two_workers_order_and_failure_capture():
    """Two spawned workers share the items; results come back in item order (and each to on_result as it
    arrives); a raising item is captured."""
    items = [3, 1, -2, 4, 2, 5]
    seen = []
    results = map_scenes(_probe, items, ["cpu", "cpu"], progress=False, on_result=seen.append)
    assert [r.index for r in results] == list(range(len(items)))
    assert sorted(r.index for r in seen) == list(range(len(items)))  # each result, failures too, once
    assert [r.item for r in results] == items
    bad = results[2]
    assert not bad.ok and bad.error_type == "ValueError" and "negative item -2" in bad.error
    assert bad.one_line() == "ValueError: negative item -2" and "Traceback" in bad.traceback
    good = [r for r in results if r.ok]
    assert [r.value["square"] for r in good] == [9, 1, 16, 4, 25]
    pids = {r.value["pid"] for r in good}
    assert len(pids) == 2 and os.getpid() not in pids  # two fresh processes, not this one
    assert all(r.value["warp"] and r.value["device"] == "cpu" for r in good)
    if "WBP_CPU_THREADS" not in os.environ:  # the two CPU workers share the cores
        from wbp.parallel import cpu_threads

        assert all(r.value["threads"] == max(1, cpu_threads() // 2) for r in good)


def test_dead_worker_fails_its_item_alone():
    """A worker process that dies breaks the pool; the item it ran fails alone (WorkerDied, run again by
    itself to tell it from the one beside it), and every other item completes."""
    items = list(range(6))
    seen = []
    results = map_scenes(_crashy, items, ["cpu", "cpu"], progress=False, on_result=seen.append)
    assert sorted(r.index for r in seen) == items  # each once
    assert [r.ok for r in results] == [True, True, False, True, True, True]
    assert results[2].error_type == "WorkerDied" and "died while running it" in results[2].error
    assert [r.value for r in results if r.ok] == [0, 10, 30, 40, 50]
    # Those that ran again alone say so (they were reported as any other), and the summary counts them.
    again = [r.index for r in results if r.rerun]
    assert 2 in again and all(results[i].ok for i in again if i != 2)
    assert not any(r.rerun for r in results if r.index not in again)
    from wbp.distributed import summarize

    assert f"1 failed ({len(again)} run again alone after a worker process died)" in summarize(results, 1.0)


def test_worker_that_fails_to_start_hands_its_items_on(caplog):
    """A worker whose device cannot be opened (an absent GPU, cuda:63) runs nothing: every item runs on the
    worker that started, and the failed start is logged once. With no worker started, each item fails with
    the reason."""
    items = list(range(5))
    with caplog.at_level("WARNING", logger="wbp.distributed"):
        results = map_scenes(_probe, items, ["cuda:63", "cpu"], progress=False)
    assert all(r.ok for r in results), [r.one_line() for r in results]
    assert [r.value["square"] for r in results] == [i * i for i in items]
    assert {r.device for r in results} == {"cpu"} and os.getpid() not in {r.value["pid"] for r in results}
    starts = [m for m in caplog.messages if "worker for cuda:63 failed to start" in m]
    assert len(starts) == 1 and "other worker" in starts[0]
    results = map_scenes(_probe, [1, 2], ["cuda:63", "cuda:62"], progress=False)
    assert all(not r.ok and "failed to start" in r.error for r in results)


def test_thousands_of_items_over_two_workers():
    """Thousands of items over two workers complete (a pipe of started indices, read only after the round,
    filled after about 3,500 and blocked the workers for good); run in a child process with a time limit,
    so that a hang fails the test instead of stopping the suite."""
    code = (
        "import operator\n"
        "from wbp.distributed import map_scenes\n"
        "items = [str(i) for i in range(6000)]\n"
        "r = map_scenes(operator.add, items, ['cpu', 'cpu'], progress=False)\n"
        "assert [x.value for x in r] == [i + 'cpu' for i in items]\n"
        "print('ok', len(r))\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its workers in its process group, stopped with it on a hang
    )
    try:
        out, err = child.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)
        child.communicate()
        pytest.fail("6000 items over two workers did not finish in 240 s")
    assert child.returncode == 0 and "ok 6000" in out, err[-2000:]


def test_eval_with_ray_leaves_the_devices_to_the_cluster(tmp_path, monkeypatch):
    """`run_eval` with Ray and no devices passes none (the cluster's GPUs when it has any), not this
    machine's device; without Ray it runs on the device given."""
    import wbp.distributed
    from wbp.eval import BenchScene, EvalSettings, run_eval

    class Stop(Exception):
        pass

    asked = []

    def fake(fn, jobs, devices, ray_address, **kwargs):
        asked.append((devices, ray_address))
        raise Stop

    monkeypatch.setattr(wbp.distributed, "map_scenes", fake)
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "camera.json").write_text(json.dumps({"width": 8, "height": 8}))
    scenes = [BenchScene(name="s", folder=folder, clutter="uncluttered", seed=0)]
    for k, ray_address in enumerate(("auto", None)):
        with pytest.raises(Stop):
            run_eval(
                ["MP+RGB-D"], scenes, "cpu", EvalSettings(), tmp_path / f"o{k}", False, None, ray_address
            )
    assert asked == [(None, "auto"), (["cpu"], None)]


def test_interrupt_stops_the_workers(tmp_path):
    """An exception in the parent (Ctrl-C, here raised by on_result at the first result) propagates at once
    and the workers are stopped: no worker process is left, and the queued items never start."""
    import multiprocessing as mp

    def stop(result):
        raise KeyboardInterrupt

    items = [(tmp_path, i) for i in range(8)]
    with pytest.raises(KeyboardInterrupt):
        map_scenes(_marking, items, ["cpu", "cpu"], progress=False, on_result=stop)
    deadline = time.monotonic() + 10.0
    while mp.active_children() and time.monotonic() < deadline:  # terminated, gone once reaped
        time.sleep(0.05)
    assert not mp.active_children()
    started = len(list(tmp_path.glob("started_*")))
    time.sleep(1.2)  # longer than an item: a worker left running would have started another
    # Each worker's first item, and what it took in the time the parent took to stop them (one more each
    # on an idle machine; the old bound of 3 failed under load, when both finished before the stop).
    assert len(list(tmp_path.glob("started_*"))) == started < len(items)


def test_batch_two_workers_identical(scenes, single, tmp_path, capsys):
    """`wbp localize BATCH --devices cpu,cpu` writes estimate.json files byte-identical to one process."""
    assert set(single) == {"scene_0000", "scene_0001", "scene_0002"}
    out = tmp_path / "multi"
    assert main(["localize", str(scenes), "--out", str(out), "--devices", "cpu,cpu", *ARGS]) == 0
    assert _estimates(out) == single
    printed = capsys.readouterr().out
    assert "3 ok, 0 failed" in printed and "scenes/s" in printed


def test_batch_failed_scene_reported(scenes, single, tmp_path, capsys):
    """A scene with a corrupt depth.png is reported (exit 2, one-line error); the other scenes complete."""
    bad = tmp_path / "bad"
    shutil.copytree(scenes, bad)
    (bad / "scene_0001" / "depth.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(["localize", str(bad), "--out", str(out), "--devices", "cpu,cpu", *ARGS]) == 2
    printed = capsys.readouterr().out
    assert "2 ok, 1 failed" in printed
    line = next(x for x in printed.splitlines() if x.startswith("  failed: scene_0001"))
    assert "SceneError" in line and "depth.png" in line
    got = _estimates(out)
    assert set(got) == {"scene_0000", "scene_0002"}
    assert all(got[k] == single[k] for k in got)


def test_eval_two_workers_identical_tables(tmp_path):
    """`wbp eval --devices cpu,cpu` gives the same tables and per-instance errors as one process."""
    common = ["--scenes", "2", "--methods", "DRN+ICP,MP+RGB", "--particles", "20", "--iterations", "3"]
    common += ["--width", "160", "--height", "120", "--cache", str(tmp_path / "c"), "--quiet"]
    common += ["--icp-points", "150", "--icp-iterations", "5"]
    assert main(["eval", "--out", str(tmp_path / "a"), "--device", "cpu", *common]) == 0
    assert main(["eval", "--out", str(tmp_path / "b"), "--devices", "cpu,cpu", *common]) == 0

    def load(d):
        t1 = json.loads((tmp_path / d / "table1.json").read_text())
        t2 = json.loads((tmp_path / d / "table2.json").read_text())
        rows = [json.loads(x) for x in (tmp_path / d / "results.jsonl").read_text().splitlines()]
        for r in rows:
            r.pop("seconds")
        return t1["methods"], t2["classes"], rows

    a, b = load("a"), load("b")
    assert len(a[2]) > 0
    assert a == b


def test_batch_ray_identical(scenes, single, tmp_path):
    """The batch as Ray tasks on a local instance (2 CPUs) writes the single-process estimate.json files."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray"
        assert main(["localize", str(scenes), "--out", str(out), "--ray", "local", *ARGS]) == 0
        # CUDA tasks on a cluster without a GPU could never be scheduled: refused, not waited on for good.
        with pytest.raises(RuntimeError, match="a local Ray instance has no GPU"):
            map_scenes(_probe, [1], ["cuda:0"], ray_address="local", progress=False)
    finally:
        ray.shutdown()
    assert _estimates(out) == single


_ORPHAN_SCRIPT = """
import os, sys, time
from pathlib import Path
from wbp.distributed import map_scenes

def item(i, device):
    Path(sys.argv[1], f"pid_{os.getpid()}").write_text("")
    time.sleep(120)

if __name__ == "__main__":
    map_scenes(item, list(range(4)), ["cpu", "cpu"], progress=False)
"""


def _alive(pid: int) -> bool:
    """Whether a process runs (a zombie no container init reaps counts as gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc for the workers' state")
def test_workers_die_with_their_parent(tmp_path):
    """A parent killed outright (SIGKILL: nothing of it runs) takes its worker processes with it; they were
    left running under init, to finish their items, write after the run was given up and wait for good."""
    script = tmp_path / "batch.py"
    script.write_text(_ORPHAN_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    try:
        deadline = time.monotonic() + 90.0
        while len(list(tmp_path.glob("pid_*"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = [int(p.name[4:]) for p in tmp_path.glob("pid_*")]
        assert len(workers) == 2 and all(_alive(w) for w in workers)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10.0
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    assert not left


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc)."""
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="reads /proc for the worker processes")
def test_sigterm_to_a_batch_stops_its_workers(scenes, tmp_path):
    """`wbp localize BATCH --devices cpu,cpu` sent SIGTERM (a scheduler's stop) exits 143 after stopping its
    worker processes, says how many scenes it solved, and leaves no worker running."""
    argv = [sys.executable, "-m", "wbp.apps.cli", "localize", str(scenes), "--out", str(tmp_path / "o")]
    argv += ["--devices", "cpu,cpu", "--particles", "400", "--iterations", "400"]
    parent = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while len(_children(parent.pid)) < 3 and time.monotonic() < deadline:  # two workers + a tracker
            time.sleep(0.2)
        workers = _children(parent.pid)
        assert len(workers) >= 2
        time.sleep(2.0)  # the workers have taken their scenes
        parent.send_signal(signal.SIGTERM)
        _, err = parent.communicate(timeout=60)
    finally:
        parent.kill()
    assert parent.returncode == 143, err
    assert "wbp localize: terminated (SIGTERM)" in err and "scenes solved in" in err, err
    deadline = time.monotonic() + 10.0
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)]


def test_sigterm_stops_the_run_as_ctrl_c_does(monkeypatch, capsys):
    """SIGTERM is raised in the CLI's main thread as an exception (exit code 143), and the handler is put
    back after the command (test_sigterm_to_a_batch_stops_its_workers: a real batch)."""
    import wbp.apps.localize_cmd

    def terminated(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5.0)  # the handler raises here
        raise AssertionError("SIGTERM did not stop the run")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(wbp.apps.localize_cmd, "run_localize", terminated)
    assert main(["localize", "x", "--out", "y"]) == 143
    assert "wbp localize: terminated (SIGTERM)" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == before


def test_batch_resume_keeps_what_matches(scenes, single, tmp_path, capsys):
    """--resume keeps a scene whose run.json records these settings and these scene files (its estimate.json
    untouched), and runs again one that was cut short (no run.json), one whose files changed, and every one
    under other settings; without --resume every scene runs."""
    batch = tmp_path / "batch"
    shutil.copytree(scenes, batch)
    out = tmp_path / "out"
    args = ["localize", str(batch), "--out", str(out), "--device", "cpu", *ARGS]
    assert main(args) == 0
    assert _estimates(out) == single
    record = json.loads((out / "scene_0000" / "run.json").read_text())
    assert record["config"]["n_particles"] == 30 and record["heatmaps"] == "auto"
    assert set(record["scene_files"]) >= {"camera.json", "rgb.png", "depth.png", "objects.json"}
    stamp = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/estimate.json")}
    (out / "scene_0002" / "run.json").unlink()  # cut short after its estimate, before its record
    rgb = batch / "scene_0001" / "rgb.png"
    rgb.write_bytes(rgb.read_bytes() + b"\0")  # a changed scene (trailing bytes: the image reads the same)
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    printed = capsys.readouterr().out
    kept = [line for line in printed.splitlines() if line.startswith("[") and "kept from the run" in line]
    assert len(kept) == 1 and "] scene_0000: kept from the run resumed (30 particles" in kept[0], printed
    assert "of 3 scene(s) (1 kept from the run resumed)" in printed
    now = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/estimate.json")}
    assert now["scene_0000"] == stamp["scene_0000"]
    assert now["scene_0001"] != stamp["scene_0001"] and now["scene_0002"] != stamp["scene_0002"]
    assert _estimates(out) == single  # the same solves
    assert main([*args, "--resume", "--seed", "1"]) == 0  # other settings: nothing kept
    assert "kept" not in capsys.readouterr().out
    assert main([*args, "--resume", "--seed", "1"]) == 0
    assert "(3 kept from the run resumed)" in capsys.readouterr().out
    # A trace asked for now that the earlier run did not write: solved again; kept after, with or without.
    assert main([*args, "--resume", "--seed", "1", "--trace"]) == 0
    assert "kept" not in capsys.readouterr().out and (out / "scene_0000" / "trace.rrd").is_file()
    assert main([*args, "--resume", "--seed", "1"]) == 0
    assert "(3 kept from the run resumed)" in capsys.readouterr().out


def test_batch_checks_and_notes(scenes, tmp_path, capsys, monkeypatch):
    """A batch refuses an --out that is a file and devices whose default settings differ before any scene,
    hands the workers absolute paths (a Ray task runs in the cluster's own folder), writes failures.txt with
    each failure's traceback, and notes estimates in OUT of scenes not in this batch."""
    import argparse

    from wbp.apps.localize_cmd import LocalizeJob, _same_settings_everywhere
    from wbp.types import SceneError

    (tmp_path / "file").write_text("")
    assert main(["localize", str(scenes), "--out", str(tmp_path / "file"), "--device", "cpu", *ARGS]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    run = dict(method="MP+RGB-D", seed=0, particles=None, iterations=None, config=[])
    with pytest.raises(SceneError, match="n_particles 150 on cpu, 300 on cuda:0.*give --particles, --iter"):
        _same_settings_everywhere(argparse.Namespace(**run), ["cpu", "cuda:0"])
    run.update(particles=40, iterations=5, config=["max_rays=16"])
    _same_settings_everywhere(argparse.Namespace(**run), ["cpu", "cuda:0"])  # made alike: accepted

    seen: list[LocalizeJob] = []

    def record_jobs(fn, jobs, *args, **kwargs):
        seen.extend(jobs)
        return map_scenes(fn, jobs, *args, **kwargs)

    monkeypatch.setattr("wbp.distributed.map_scenes", record_jobs)
    bad = tmp_path / "bad"
    shutil.copytree(scenes, bad)
    (bad / "scene_0001" / "depth.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    (out / "elsewhere").mkdir(parents=True)
    (out / "elsewhere" / "estimate.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    assert main(["localize", "bad", "--out", "out", "--device", "cpu", *ARGS]) == 2
    printed = capsys.readouterr().out
    assert all(os.path.isabs(j.scene) and os.path.isabs(j.out) for j in seen) and len(seen) == 3
    failures = (out / "failures.txt").read_text()
    assert failures.startswith("scene_0001 on cpu: SceneError") and "Traceback" in failures
    assert "1 failed (tracebacks in out/failures.txt)" in printed
    assert "note: out also holds the estimates of 1 scene(s) not in bad: elsewhere" in printed
    shutil.copy(scenes / "scene_0001" / "depth.png", bad / "scene_0001" / "depth.png")
    assert main(["localize", "bad", "--out", "out", "--device", "cpu", "--resume", *ARGS]) == 0
    assert not (out / "failures.txt").exists()  # none failed this time: the old list goes


def test_bad_cpu_threads_and_no_ray_cluster_are_one_line_errors(scenes, tmp_path, capsys, monkeypatch):
    import types

    monkeypatch.setenv("WBP_CPU_THREADS", "two")
    assert main(["localize", str(scenes), "--out", str(tmp_path / "o"), "--devices", "cpu,cpu", *ARGS]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("WBP_CPU_THREADS must be a positive integer, got 'two'") and "\n" not in err
    monkeypatch.delenv("WBP_CPU_THREADS")

    def no_cluster(**kwargs):
        raise ConnectionError("Could not find any running Ray instance")

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=no_cluster)
    monkeypatch.setitem(sys.modules, "ray", fake)
    assert main(["localize", str(scenes), "--out", str(tmp_path / "o"), "--ray", "auto", *ARGS]) == 2
    err = capsys.readouterr().err.strip()
    assert "--ray auto: cannot connect to a Ray cluster (Could not find any running Ray instance)" in err


def test_batch_resume_into_the_scenes_and_after_a_retrained_network(scenes, tmp_path, capsys, monkeypatch):
    """--out the batch folder itself (each estimate beside its scene) resumes (the scene's hash left out what
    this command wrote there, which made every scene look changed); a scene whose heatmaps the network
    filled runs again once the weights file holds another network (a retrain keeps the file's name)."""
    import wbp.apps.localize_cmd as cmd

    batch = tmp_path / "batch"
    shutil.copytree(scenes, batch)
    args = ["localize", str(batch), "--out", str(batch), "--device", "cpu", *ARGS]
    assert main(args) == 0
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    assert "(3 kept from the run resumed)" in capsys.readouterr().out

    out = tmp_path / "learned"
    learned = ["localize", str(batch), "--out", str(out), "--device", "cpu", "--heatmaps", "learned", *ARGS]
    assert main(learned) == 0
    assert len(json.loads((out / "scene_0000" / "run.json").read_text())["weights_sha256"]) == 64
    capsys.readouterr()
    assert main([*learned, "--resume"]) == 0
    assert "(3 kept from the run resumed)" in capsys.readouterr().out
    monkeypatch.setattr(cmd, "_weights_hash", lambda weights: "f" * 64)  # the file retrained in place
    assert main([*learned, "--resume"]) == 0
    assert "kept" not in capsys.readouterr().out
