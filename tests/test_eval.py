"""The evaluation (wbp.eval): the no-heat joint rule, table aggregation, and a CPU smoke run of `wbp eval`."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wbp.apps.cli import main
from wbp.eval import EvalSettings, device_name, fill_missing_parts, run_eval, table1, table2
from wbp.model import axis_angle_matrix
from wbp.synth import tool_model
from wbp.types import Config


def _angle_about(R, axis):
    """Signed rotation angle of R about a unit axis (R assumed to be such a rotation)."""
    ang = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    return ang * np.sign(np.dot([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]], axis) or 1.0)


def test_no_heat_part_placed_through_joint(rng):
    """A part without a pose is placed from its neighbour through the joint at a value within the limits."""
    model = tool_model("longnose_pliers")
    j = model.joints[0]
    pose = np.eye(4)
    pose[:3, :3] = axis_angle_matrix(rng.normal(size=3), rng.uniform(0, np.pi))
    pose[:3, 3] = [0.0, 0.0, 0.7]
    for known in (j.parent, j.child):
        name = model.parts[known].name
        out = fill_missing_parts(model, {name: pose}, rng)
        parent, child = out[model.parts[j.parent].name], out[model.parts[j.child].name]
        motion = np.linalg.inv(parent @ j.origin) @ child @ np.linalg.inv(j.child_offset)
        np.testing.assert_allclose(motion[:3, 3], 0.0, atol=1e-9)
        q = _angle_about(motion[:3, :3], j.axis)
        np.testing.assert_allclose(motion[:3, :3], axis_angle_matrix(j.axis, q), atol=1e-9)
        assert j.lower - 1e-9 <= q <= j.upper + 1e-9
        np.testing.assert_array_equal(out[name], pose)


def _rows(rng, methods):
    rows = []
    for m in methods:
        for i in range(30):
            rows.append(
                {
                    "method": m,
                    "clutter": "cluttered" if i % 3 else "uncluttered",
                    "class": ["hammer", "screwdriver", "clamp"][i % 3 if i < 15 else (i + 1) % 3],
                    "add": float(rng.uniform(0, 0.1)),
                    "add_s": float(rng.uniform(0, 0.05)),
                }
            )
    return rows


def test_tables_equal_hand_aggregation(rng):
    """Table 1 / 2 numbers equal a NumPy aggregation of the per-instance rows."""
    methods = ["DRN+ICP", "MP+RGB-D"]
    rows = _rows(rng, methods)
    t1, t2 = table1(rows, methods), table2(rows, methods)
    for m in methods:
        for split in ("cluttered", "uncluttered", "overall"):
            sel = [r for r in rows if r["method"] == m and split in ("overall", r["clutter"])]
            a = 100 * np.array([r["add"] for r in sel])
            s = 100 * np.array([r["add_s"] for r in sel])
            assert t1[m][split]["n"] == len(sel)
            np.testing.assert_allclose(t1[m][split]["add_cm"], [a.mean(), a.std()])
            np.testing.assert_allclose(t1[m][split]["adds_cm"], [s.mean(), s.std()])
        for c in ("hammer", "screwdriver", "clamp"):
            e = np.array([r["add"] for r in rows if r["method"] == m and r["class"] == c])
            assert t2["classes"][c][m] == np.mean(e < 0.04)
        sd = np.array([r["add_s"] for r in rows if r["method"] == m and r["class"] == "screwdriver"])
        np.testing.assert_allclose(t2["screwdriver_adds_cm"][m], 100 * sd.mean())


@pytest.mark.parametrize("order", [("MP+RGB", "MP+RGB+ICP"), ("MP+RGB+ICP", "MP+RGB")])
def test_method_seconds_do_not_depend_on_order(monkeypatch, order):
    """A method's time on a scene is the same whichever method ran first: MP+RGB+ICP's holds the MP+RGB solve
    it refines, cached or not (on a fake clock: the solve takes 5 s, the ICP 2 s)."""
    import types

    import wbp.eval as ev

    clock = [0.0]

    def solve(*args, **kwargs):
        clock[0] += 5.0
        return types.SimpleNamespace(estimates={})

    def refine(*args):
        clock[0] += 2.0
        return {}

    monkeypatch.setattr(ev.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(ev, "localize", solve)
    monkeypatch.setattr(ev, "icp_refine", refine)
    cache: dict = {}
    for m in order:
        ev.run_method(m, None, {}, EvalSettings(), "cpu", cache)
    assert cache["_seconds"] == {"MP+RGB": 5.0, "MP+RGB+ICP": 7.0}


def test_cli_smoke_eval(tmp_path):
    """`wbp eval` on 2 small scenes with 2 methods writes every file; the JSON shapes follow the spec."""
    out = tmp_path / "out"
    args = ["eval", "--out", str(out), "--scenes", "2", "--methods", "DRN+ICP,Parts-PF", "--particles", "20"]
    args += ["--iterations", "3", "--width", "160", "--height", "120", "--cache", str(tmp_path / "c")]
    args += ["--icp-points", "150", "--icp-iterations", "10", "--device", "cpu", "--quiet"]
    assert main(args) == 0
    for f in ("table1.md", "table1.json", "table2.md", "table2.json", "pass_rate.png", "results.jsonl"):
        assert (out / f).stat().st_size > 0, f
    assert not (out / "results.partial.jsonl").exists()  # removed once the run completes
    t1 = json.loads((out / "table1.json").read_text())
    assert set(t1) == {"device", "settings", "methods"} and set(t1["methods"]) == {"DRN+ICP", "Parts-PF"}
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    for m, splits in t1["methods"].items():
        assert set(splits) == {"cluttered", "uncluttered", "overall"}
        for split, v in splits.items():
            assert set(v) == {"add_cm", "adds_cm", "n"} and len(v["add_cm"]) == 2
            sel = [100 * r["add"] for r in rows if r["method"] == m and split in ("overall", r["clutter"])]
            assert v["n"] == len(sel) > 0
            np.testing.assert_allclose(v["add_cm"], [np.mean(sel), np.std(sel)])
    t2 = json.loads((out / "table2.json").read_text())
    assert {"device", "classes"} <= set(t2)
    assert all(set(v) == {"DRN+ICP", "Parts-PF"} for v in t2["classes"].values())
    assert (out / "pass_rate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_merge_of_runs_apart_equals_one_run(tmp_path, capsys):
    """`wbp eval --merge`: methods run apart, and scenes run apart with one run cut short (it left only its
    results.partial.jsonl) and a `--config` that sets a default, give the tables of one run of everything
    (the same JSON, settings included); overlapping rows, other settings and other solver configurations are
    refused with one line and exit code 2."""
    common = ["--particles", "20", "--iterations", "3", "--width", "160", "--height", "120"]
    common += ["--cache", str(tmp_path / "c"), "--icp-points", "150", "--icp-iterations", "10"]
    common += ["--device", "cpu", "--quiet"]

    def run(name: str, *extra: str) -> Path:
        assert main(["eval", "--out", str(tmp_path / name), *extra, *common]) == 0
        return tmp_path / name

    whole = run("whole", "--scenes", "2", "--methods", "DRN+ICP,Parts-PF")
    icp = run("icp", "--scenes", "2", "--methods", "DRN+ICP")
    first = run("pf0", "--uncluttered", "1", "--cluttered", "0", "--methods", "Parts-PF")
    roll = f"object_flip_roll={Config.object_flip_roll}"  # the default, spelled out: the same solver
    cut = run("pf1", "--uncluttered", "0", "--cluttered", "1", "--methods", "Parts-PF", "--config", roll)
    (cut / "results.jsonl").rename(cut / "results.partial.jsonl")  # as a run cut short leaves it
    for f in ("table1.json", "table1.md", "table2.json", "table2.md"):
        (cut / f).unlink()
    capsys.readouterr()
    assert main(["eval", "--merge", str(icp), str(first), str(cut), "--out", str(tmp_path / "m")]) == 0
    assert "merged 3 runs: 2 scenes" in capsys.readouterr().out
    merged = tmp_path / "m"
    for f in ("table1.json", "table2.json"):
        a, b = (json.loads((d / f).read_text()) for d in (whole, merged))
        assert a == b, f
    cpu = device_name("cpu")
    assert (
        f"pf1 (partial, {cpu}): scenes per method: Parts-PF 1; --config {roll}\n"
        in (merged / "table1.md").read_text()
    )
    assert timeless(read_rows(merged)) == timeless(read_rows(whole))

    assert main(["eval", "--merge", str(whole), str(icp), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "DRN+ICP on " in err and "is in both" in err and len(err.splitlines()) == 1
    other = tmp_path / "other"
    assert (
        main(["eval", "--out", str(other), "--scenes", "1", "--methods", "DRN+ICP", "--seed", "1", *common])
        == 0
    )
    assert main(["eval", "--merge", str(first), str(other), "--out", str(tmp_path / "y")]) == 2
    # DRN+ICP runs no solver: the solvers' seeds are not compared, the seed itself is
    assert capsys.readouterr().err.strip().endswith("were run with other settings (seed: 0 vs 1)")
    # the same settings, another solver (other code, or a --config): refused
    run_file = first / "run.json"
    made = json.loads(run_file.read_text())
    # scenes of other generator code: other scenes, refused
    run_file.write_text(json.dumps({**made, "generator": "0" * 64}))
    assert main(["eval", "--merge", str(first), str(cut), "--out", str(tmp_path / "z")]) == 2
    assert "ran on scenes of other generator code" in capsys.readouterr().err
    assert made["solver_defaults"] == json.loads(json.dumps(dataclasses.asdict(Config())))
    assert made["solver_configs"]["Parts-PF"]["use_messages"] is False
    assert made["solver_configs"]["MP+RGB-D"]["n_particles"] == 20
    solvers = json.loads(json.dumps(made["solver_configs"]))
    for config in made["solver_configs"].values():
        config["object_flip_roll"] = 0.25
    run_file.write_text(json.dumps(made))
    assert main(["eval", "--merge", str(first), str(cut), "--out", str(tmp_path / "z")]) == 2
    expected = f"solver object_flip_roll: 0.25 vs {Config.object_flip_roll!r} (Parts-PF)"
    assert expected in capsys.readouterr().err
    # other defaults but the same solvers: merged; without the solvers on record, the defaults must agree
    made["solver_configs"] = solvers
    made["solver_defaults"]["n_particles"] = 7  # every method sets its own
    run_file.write_text(json.dumps(made))
    assert main(["eval", "--merge", str(first), str(cut), "--out", str(tmp_path / "z")]) == 0
    made_z = json.loads((tmp_path / "z" / "run.json").read_text())
    assert "solver_defaults" not in made_z and made_z["solver_configs"] == solvers  # the defaults differ
    del made["solver_configs"]
    made["solver_defaults"]["object_flip_roll"] = 0.25
    run_file.write_text(json.dumps(made))
    assert main(["eval", "--merge", str(first), str(cut), "--out", str(tmp_path / "z")]) == 2
    assert f"solver default object_flip_roll: 0.25 vs {Config.object_flip_roll!r}" in capsys.readouterr().err
    # a literal --config on one side without the solvers on record: refused too
    made["solver_defaults"] = json.loads(json.dumps(dataclasses.asdict(Config())))
    run_file.write_text(json.dumps(made))
    assert main(["eval", "--merge", str(first), str(cut), "--out", str(tmp_path / "z")]) == 2
    assert f"config: [] vs ['{roll}']" in capsys.readouterr().err
    del made["solver_defaults"]  # as a run made before they were recorded: merged, and the tables say so
    made["settings"]["config"] = [roll]
    run_file.write_text(json.dumps(made))
    z2 = tmp_path / "z2"
    assert main(["eval", "--merge", str(cut), str(first), "--out", str(z2)]) == 0
    assert "pf0 (complete, " in (z2 / "table1.md").read_text()
    assert f"Parts-PF 1; --config {roll}; solver defaults not on record" in (z2 / "table1.md").read_text()
    assert "solver_defaults" not in json.loads((z2 / "run.json").read_text())
    # Nothing is written over: not a folder that holds rows, not one of the runs merged.
    capsys.readouterr()
    before = {(d, f): (d / f).read_bytes() for d in (z2, first) for f in ("results.jsonl", "run.json")}
    for out in (z2, first):
        assert main(["eval", "--merge", str(cut), str(first), "--out", str(out)]) == 2
        assert "holds the rows of an earlier run" in capsys.readouterr().err
    assert before == {
        (d, f): (d / f).read_bytes() for d in (z2, first) for f in ("results.jsonl", "run.json")
    }
    # Run options would have no effect with --merge: refused, not ignored.
    args = ["eval", "--merge", str(cut), str(first), "--out", str(tmp_path / "z3"), "--methods", "DRN+ICP"]
    assert main([*args, "--config", "bogus=1"]) == 2
    assert "--methods, --config would have no effect" in capsys.readouterr().err
    assert not (tmp_path / "z3").exists()


def test_resume_runs_only_the_scenes_left(tmp_path, capsys):
    """`wbp eval --resume` on a run cut short in the middle of its second scene's rows (and of a line) keeps
    the first scene's rows as they were and runs the second again: the tables of one uninterrupted run. A
    finished run resumes to itself; a run of other settings is refused with one line and exit code 2."""
    common = ["--scenes", "2", "--methods", "Parts-PF", "--particles", "20", "--iterations", "3"]
    common += [
        "--width",
        "160",
        "--height",
        "120",
        "--cache",
        str(tmp_path / "c"),
        "--device",
        "cpu",
        "--quiet",
    ]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main(["eval", "--out", str(whole), *common]) == 0
    rows = read_rows(whole)
    first = rows[0]["scene"]
    shutil.copytree(whole, cut)
    for f in ("results.jsonl", "table1.json", "table1.md", "table2.json", "table2.md", "pass_rate.png"):
        (cut / f).unlink()
    kept = [{**r, "seconds": -1.0} for r in rows if r["scene"] == first]  # marks rows not run again
    rest = [r for r in rows if r["scene"] != first]
    assert len(rest) >= 2
    cut_off = [json.dumps(r) + "\n" for r in [*kept, {**rest[0], "seconds": -2.0}]] + [
        json.dumps(rest[1])[:40]
    ]
    (cut / "results.partial.jsonl").write_text("".join(cut_off))  # the second scene's rows cut short
    capsys.readouterr()
    assert main(["eval", "--out", str(cut), "--resume", *common]) == 0
    assert "; 1 scenes kept from the run resumed" in capsys.readouterr().out
    again = read_rows(cut)
    assert [r["seconds"] for r in again if r["scene"] == first] == [-1.0] * len(kept)
    assert all(r["seconds"] > 0 for r in again if r["scene"] != first)  # run again, the cut-off row too
    assert timeless(again) == timeless(rows)
    assert [r["scene"] for r in again] == [r["scene"] for r in rows]
    for f in ("table1.json", "table2.json"):
        assert json.loads((cut / f).read_text()) == json.loads((whole / f).read_text()), f
    assert main(["eval", "--out", str(cut), "--resume", *common]) == 0
    assert "; 2 scenes kept" in capsys.readouterr().out
    assert main(["eval", "--out", str(cut), "--resume", "--seed", "1", *common]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot resume" in err and "seed: 0 vs 1" in err and len(err.splitlines()) == 1
    made = json.loads((cut / "run.json").read_text())
    made["solver_defaults"]["n_particles"] = 7  # other defaults, the same solvers: resumed
    (cut / "run.json").write_text(json.dumps(made))
    assert main(["eval", "--out", str(cut), "--resume", *common]) == 0
    assert "; 2 scenes kept" in capsys.readouterr().out
    assert main(["eval", "--out", str(cut), "--resume", "--config", "object_flip_roll=0.25", *common]) == 2
    err = capsys.readouterr().err
    assert f"solver object_flip_roll: {Config.object_flip_roll!r} vs 0.25 (Parts-PF)" in err
    made = json.loads((cut / "run.json").read_text())
    del made["solver_configs"]  # a run that did not record its solvers: refused, its defaults the same or not
    (cut / "run.json").write_text(json.dumps(made))
    kept_before = (cut / "results.jsonl").read_text()
    for n in (7, 300):
        made["solver_defaults"]["n_particles"] = n
        (cut / "run.json").write_text(json.dumps(made))
        assert main(["eval", "--out", str(cut), "--resume", *common]) == 2
        assert "predates the solver configurations on record" in capsys.readouterr().err
        assert "solver_configs" not in json.loads((cut / "run.json").read_text())  # its record left as it was
    assert (cut / "results.jsonl").read_text() == kept_before
    # a method named twice would give each instance two rows: refused before anything runs
    assert main(["eval", "--out", str(tmp_path / "twice"), *common, "--methods", "Parts-PF,Parts-PF"]) == 2
    assert "--methods: method(s) given more than once: Parts-PF" in capsys.readouterr().err
    assert not (tmp_path / "twice").exists()
    with pytest.raises(ValueError, match="more than once: Parts-PF"):
        run_eval(["Parts-PF", "MP+RGB", "Parts-PF"], [], "cpu", EvalSettings(), tmp_path / "twice")
    assert not (tmp_path / "twice").exists()


def test_eval_keeps_earlier_rows(tmp_path, capsys, monkeypatch):
    """Nothing an earlier run measured is lost or mixed in: a run without --resume into a folder holding
    rows is refused, a resume with fewer scenes is refused, and a resumed run keeps its rows in the partial
    file alone until it ends (a stale results.jsonl cannot stand for it)."""
    common = ["--methods", "Parts-PF", "--particles", "10", "--iterations", "2", "--width", "96"]
    common += ["--height", "72", "--cache", "c", "--device", "cpu", "--quiet"]
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    assert main(["eval", "--out", str(out), "--scenes", "2", *common]) == 0
    rows = (out / "results.jsonl").read_bytes()
    two = {r["scene"] for r in read_rows(out)}
    capsys.readouterr()

    def no_scenes(*args, **kwargs):
        raise AssertionError("scenes generated before the refusal")

    with monkeypatch.context() as m:  # refused before the scenes are generated (minutes, uncached)
        m.setattr("wbp.eval.benchmark_scenes", no_scenes)
        assert main(["eval", "--out", str(out), "--scenes", "2", "--seed", "1", *common]) == 2
        err = capsys.readouterr().err.strip()
        assert "holds the rows of an earlier run (results.jsonl): --resume continues it" in err, err
        # Tables a user keeps in a folder of their own (no run.json), which the run would write over.
        mine = tmp_path / "mine"
        mine.mkdir()
        (mine / "table1.md").write_text("my notes")
        assert main(["eval", "--out", str(mine), "--scenes", "2", *common]) == 2
        err = capsys.readouterr().err.strip()
        assert "holds table1.md of no wbp eval run (it has no run.json)" in err, err
        # Nothing to resume there: a fresh run, refused alike.
        assert main(["eval", "--out", str(mine), "--scenes", "2", "--resume", *common]) == 2
        assert "holds table1.md of no wbp eval run" in capsys.readouterr().err
        # A run whose scenes another generator made (an edit of wbp.synth since): its rows, other scenes'.
        record = json.loads((out / "run.json").read_text())
        (out / "run.json").write_text(json.dumps({**record, "generator": "0" * 64}))
        assert main(["eval", "--out", str(out), "--scenes", "2", "--resume", *common]) == 2
        assert "names another one (wbp.synth.generator_digest)" in capsys.readouterr().err
        (out / "run.json").write_text(json.dumps(record))
        assert main(["eval", "--merge", str(out), "--out", str(mine)]) == 2
        assert "holds table1.md of no wbp eval run" in capsys.readouterr().err
        assert (mine / "table1.md").read_text() == "my notes"
    assert main(["eval", "--out", str(out), "--scenes", "1", "--resume", *common]) == 2
    err = capsys.readouterr().err.strip()
    assert "with fewer scenes: it holds rows of 1 scene(s) not asked for now" in err, err
    assert (out / "results.jsonl").read_bytes() == rows  # both refusals left the run as it was

    def cut_short(fn, jobs, *args, **kwargs):
        # The workers get absolute scene folders (a Ray task runs in the cluster's own folder); here the
        # cache was given relative to the working folder.
        assert jobs and all(job.scene.folder.is_absolute() for job in jobs)
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr("wbp.distributed.map_scenes", cut_short)
        assert main(["eval", "--out", str(out), "--scenes", "3", "--resume", *common]) == 130  # interrupted
    assert not (out / "results.jsonl").exists()  # the 2-scene rows no longer pass for the 3-scene run
    kept = [json.loads(x) for x in (out / "results.partial.jsonl").read_text().splitlines()]
    assert {r["scene"] for r in kept} == two
    assert main(["eval", "--out", str(out), "--scenes", "3", "--resume", *common]) == 0
    assert "; 2 scenes kept from the run resumed" in capsys.readouterr().out
    three = {r["scene"] for r in read_rows(out)}
    assert len(three) == 3 and two < three


def read_rows(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / "results.jsonl").read_text().splitlines()]


def timeless(rows: list[dict]) -> set[str]:
    """The rows without their wall times, as comparable strings."""
    return {json.dumps({k: v for k, v in r.items() if k != "seconds"}, sort_keys=True) for r in rows}


def test_cli_eval_learned_heatmaps(tmp_path, monkeypatch):
    """`wbp eval --heatmaps learned` uses the network's heatmaps and says so, its weights recorded by their
    absolute path (given relative: another folder's same string is another file); without weights it stops."""
    import torch

    from wbp.seg import DRNSeg, save_weights, seg_classes

    torch.manual_seed(0)
    weights = tmp_path / "tiny.pt"
    save_weights(DRNSeg(1 + len(seg_classes()), 0.125).eval(), weights, {"frame_res": [80, 60]})
    out = tmp_path / "out"
    args = ["eval", "--out", str(out), "--scenes", "1", "--methods", "Parts-PF", "--particles", "10"]
    args += ["--iterations", "2", "--width", "160", "--height", "120", "--cache", str(tmp_path / "c")]
    args += ["--device", "cpu", "--quiet", "--heatmaps", "learned"]
    assert main([*args, "--seg-weights", str(tmp_path / "none.pt")]) == 2
    assert not (tmp_path / "c").exists()  # refused before any scene was generated
    monkeypatch.chdir(tmp_path)
    assert main([*args, "--seg-weights", "tiny.pt"]) == 0
    t1 = json.loads((out / "table1.json").read_text())
    assert t1["settings"]["heatmaps"] == "learned" and t1["settings"]["seg_weights"] == str(weights)
    assert f"Heatmaps: learned (wbp.seg, weights {weights})" in (out / "table1.md").read_text()
    sim = tmp_path / "sim"
    assert main([*args[:-2], "--out", str(sim)]) == 0  # the same run on the simulated heatmaps differs
    adds = [
        [json.loads(x)["add"] for x in (d / "results.jsonl").read_text().splitlines()] for d in (out, sim)
    ]
    assert len(adds[0]) == len(adds[1]) > 0 and adds[0] != adds[1]


def test_benchmark_scenes_cached_and_manifest_written_only_on_change(tmp_path, capsys):
    """Scene i keeps its seed whatever the count asked for (a prefix of the full benchmark); a second call
    with nothing new leaves the manifest untouched (runs sharing the cache read it concurrently), and a
    change rewrites it whole, with no temporary file left behind."""
    from wbp.eval import BENCH_SEED, CACHE_FORMAT, benchmark_scenes
    from wbp.synth import generator_digest, scene_seed

    one = benchmark_scenes(tmp_path, 1, 0, width=64, height=48, progress=False)
    manifest = next(tmp_path.glob("bench_*")) / "manifest.json"
    before = (manifest.read_bytes(), manifest.stat().st_mtime_ns)
    again = benchmark_scenes(tmp_path, 1, 0, width=64, height=48, progress=False)
    assert [(s.name, s.seed) for s in again] == [(s.name, s.seed) for s in one]
    assert (manifest.read_bytes(), manifest.stat().st_mtime_ns) == before
    two = benchmark_scenes(tmp_path, 2, 0, width=64, height=48, progress=False)
    assert [s.seed for s in two] == [scene_seed(BENCH_SEED, 0), scene_seed(BENCH_SEED, 1)]
    assert two[0].folder == one[0].folder
    assert sorted(json.loads(manifest.read_text())["scenes"]) == ["uncluttered_000", "uncluttered_001"]
    assert not list(manifest.parent.glob("*.tmp"))
    # A cache an older wbp wrote (another format: its camera.json's K in another pixel convention) is
    # regenerated, not read.
    old = json.loads(manifest.read_text())
    old["format"] = 1
    manifest.write_text(json.dumps(old))
    camera = two[0].folder / "camera.json"
    camera.write_text(camera.read_text().replace("31.5", "32.0"))
    benchmark_scenes(tmp_path, 2, 0, width=64, height=48, progress=False)
    assert json.loads(camera.read_text())["K"][0][2] == 31.5
    assert json.loads(manifest.read_text())["format"] == CACHE_FORMAT
    # Scenes other generator code made (an edit of wbp.synth with the format left as it was): regenerated.
    old = json.loads(manifest.read_text())
    assert old["generator"] == generator_digest()
    old["generator"] = "0" * 64
    manifest.write_text(json.dumps(old))
    camera.write_text(camera.read_text().replace("31.5", "32.0"))
    capsys.readouterr()
    benchmark_scenes(tmp_path, 2, 0, width=64, height=48, progress=False)
    assert "were made by other scene-generator code: generating them again" in capsys.readouterr().err
    assert json.loads(camera.read_text())["K"][0][2] == 31.5
    assert json.loads(manifest.read_text())["generator"] == generator_digest()


def test_generator_digest_covers_the_generator_and_the_assets(tmp_path, monkeypatch):
    """The digest changes with the source of a generator module, the assets' code and any byte of a tool's
    files, not with the segmentation weights beside them."""
    import shutil

    import wbp.assets
    import wbp.synth_sensor
    from wbp import synth

    def digest():
        synth.generator_digest.cache_clear()
        return synth.generator_digest()

    base = synth.generator_digest()
    copy = tmp_path / "synth_sensor.py"
    copy.write_text(Path(wbp.synth_sensor.__file__).read_text() + "\n# an edit\n")
    with monkeypatch.context() as m:
        m.setattr(wbp.synth_sensor, "__file__", str(copy))
        assert digest() != base
    assets = tmp_path / "assets"
    shutil.copytree(Path(wbp.assets.__file__).parent, assets)
    mesh = next(f for f in sorted(assets.rglob("*")) if f.suffix.lower() in (".stl", ".obj", ".ply", ".dae"))
    with monkeypatch.context() as m:
        m.setattr(wbp.assets, "__file__", str(assets / "__init__.py"))
        assert digest() == base  # the same files elsewhere: the same digest
        (assets / "seg_weights.json").write_text("{}")
        assert digest() == base
        code = (assets / "__init__.py").read_text()
        (assets / "__init__.py").write_text(code + "\n# an edit\n")
        assert digest() != base
        (assets / "__init__.py").write_text(code)
        data = mesh.read_bytes()
        mesh.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # one bit of one mesh
        assert digest() != base, mesh.name
    synth.generator_digest.cache_clear()
    assert synth.generator_digest() == base


def _tamper(folder: Path, file: str, data: bytes) -> None:
    """Write ``data`` over a cached scene's file and record its hash in the manifest, as if generated so: a
    damage the cache's own check cannot see."""
    import hashlib

    (folder / file).write_bytes(data)
    manifest_file = folder.parent / "manifest.json"
    manifest = json.loads(manifest_file.read_text())
    manifest["scenes"][folder.name]["files"][file] = hashlib.sha256(data).hexdigest()
    manifest_file.write_text(json.dumps(manifest))


def _heat_bytes(folder: Path) -> dict[str, bytes]:
    return {
        f.relative_to(folder).as_posix(): f.read_bytes() for f in sorted((folder / "heatmaps").rglob("*.png"))
    }


def test_benchmark_cache_never_reuses_scenes_of_other_settings(tmp_path, capsys):
    """A scene is reused only when it was made with the same settings: a quality that rounds to the same two
    decimals gets a folder of its own (its heatmaps differ), and a scene whose manifest entry records other
    settings (a cache an older wbp mixed) is generated again."""
    from wbp.eval import benchmark_scenes

    kw = dict(width=160, height=120, progress=False)
    a = benchmark_scenes(tmp_path, 1, 0, quality=0.504, **kw)[0]
    b = benchmark_scenes(tmp_path, 1, 0, quality=0.5, **kw)[0]
    assert a.folder != b.folder and "0.504" in a.folder.parent.name
    assert _heat_bytes(a.folder) != _heat_bytes(b.folder)
    assert benchmark_scenes(tmp_path, 1, 0, quality=0.504, **kw)[0].folder == a.folder  # reused
    # The 0.5 folder holding a 0.504 scene (as the old cache's reuse left it): regenerated at 0.5.
    fresh = _heat_bytes(b.folder)
    for f, data in _heat_bytes(a.folder).items():
        (b.folder / f).write_bytes(data)
    manifest_file = b.folder.parent / "manifest.json"
    manifest = json.loads(manifest_file.read_text())
    manifest["scenes"][b.name]["synth_config"]["quality"] = 0.504
    manifest["scenes"][b.name]["files"] = json.loads((a.folder.parent / "manifest.json").read_text())[
        "scenes"
    ][a.name]["files"]
    manifest_file.write_text(json.dumps(manifest))
    capsys.readouterr()
    benchmark_scenes(tmp_path, 1, 0, quality=0.5, **kw)
    assert "was made with other settings: generating it again" in capsys.readouterr().err
    assert _heat_bytes(b.folder) == fresh
    manifest = json.loads(manifest_file.read_text())
    assert manifest["scenes"][b.name]["synth_config"]["quality"] == 0.5
    # A manifest whose header says other settings is not trusted for any scene either.
    manifest["quality"] = 0.504
    manifest_file.write_text(json.dumps(manifest))
    benchmark_scenes(tmp_path, 1, 0, quality=0.5, **kw)
    assert "other settings: generating them again" in capsys.readouterr().err
    assert json.loads(manifest_file.read_text())["quality"] == 0.5


def test_benchmark_cache_regenerates_damaged_scenes(tmp_path, capsys, monkeypatch):
    """A cached scene missing a heatmap, with a truncated image or a garbled gt.json is generated again (said
    on stderr), as is every scene of a manifest that does not parse; the manifest is written after each scene
    made, so that a generation cut short keeps those it made."""
    import wbp.synth
    from wbp.eval import benchmark_scenes

    kw = dict(width=160, height=120, progress=False)
    scene = benchmark_scenes(tmp_path, 1, 0, **kw)[0]
    folder = scene.folder
    whole = {f: (folder / f).read_bytes() for f in ("rgb.png", "gt.json")} | {"heat": _heat_bytes(folder)}
    damages = [
        lambda: shutil.rmtree(next((folder / "heatmaps").iterdir())),
        lambda: (folder / "rgb.png").write_bytes(whole["rgb.png"][:100]),
        lambda: (folder / "gt.json").write_text("{garbled"),
    ]
    said_for = ("is incomplete (heatmaps/", "is damaged (rgb.png", "is damaged (gt.json")
    for damage, said in zip(damages, said_for, strict=True):
        damage()
        capsys.readouterr()
        assert benchmark_scenes(tmp_path, 1, 0, **kw)[0].folder == folder
        assert said in capsys.readouterr().err
        assert {f: (folder / f).read_bytes() for f in ("rgb.png", "gt.json")} | {
            "heat": _heat_bytes(folder)
        } == whole
    manifest_file = folder.parent / "manifest.json"
    for garbage in ("", "garbage", "[1, 2]", '{"scenes": 3}'):
        manifest_file.write_text(garbage)
        benchmark_scenes(tmp_path, 1, 0, **kw)
        err = capsys.readouterr().err
        assert f"{manifest_file} does not read" in err and len(err.strip().splitlines()) == 1, err
        assert json.loads(manifest_file.read_text())["scenes"]["uncluttered_000"]["seed"] == scene.seed
    # Cut short while making the third scene: the second is on record, and not made again.
    generate = wbp.synth.generate_scene
    made = []

    def cut_at_third(seed, *args):
        if len(made) == 1:
            raise KeyboardInterrupt
        made.append(seed)
        return generate(seed, *args)

    with monkeypatch.context() as m:
        m.setattr(wbp.synth, "generate_scene", cut_at_third)
        with pytest.raises(KeyboardInterrupt):
            benchmark_scenes(tmp_path, 3, 0, **kw)
    assert sorted(json.loads(manifest_file.read_text())["scenes"]) == ["uncluttered_000", "uncluttered_001"]
    stamp = (folder.parent / "uncluttered_001" / "synth.json").stat().st_mtime_ns
    made.clear()
    monkeypatch.setattr(
        wbp.synth, "generate_scene", lambda seed, *args: made.append(seed) or generate(seed, *args)
    )
    three = benchmark_scenes(tmp_path, 3, 0, **kw)
    assert made == [three[2].seed]  # only the scene not made yet
    assert (folder.parent / "uncluttered_001" / "synth.json").stat().st_mtime_ns == stamp


def test_damaged_scene_fails_in_one_line_and_resume_continues(tmp_path, capsys):
    """A scene that does not read (a damage the cache's check cannot see) or misses heat fails with a one-line
    error naming it, the file and the cache folder to delete, the finished scenes' partial file, --resume and
    --merge; its traceback goes to failures.txt. Once the scene is whole again, --resume runs it alone."""
    from wbp.eval import benchmark_scenes

    cache = tmp_path / "c"
    scenes = benchmark_scenes(cache, 2, 0, width=160, height=120, progress=False)
    rgb = scenes[1].folder / "rgb.png"
    _tamper(scenes[1].folder, "rgb.png", rgb.read_bytes()[:100])
    out = tmp_path / "out"
    args = ["eval", "--out", str(out), "--uncluttered", "2", "--cluttered", "0", "--methods", "Parts-PF"]
    args += [
        "--particles",
        "10",
        "--iterations",
        "2",
        "--width",
        "160",
        "--height",
        "120",
        "--cache",
        str(cache),
    ]
    args += ["--device", "cpu", "--quiet"]
    capsys.readouterr()
    assert main(args) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(
        "wbp eval: error: 1 of 2 scene(s) failed: uncluttered_001 ("
    ), err
    for said in (
        str(rgb),
        f"delete {scenes[1].folder.parent}",
        f"{out / 'results.partial.jsonl'}",
        "--resume",
    ):
        assert said in err[0], said
    assert f"wbp eval --merge {out} --out OTHER" in err[0] and str(out / "failures.txt") in err[0]
    assert "Traceback" in (out / "failures.txt").read_text()
    partial = [json.loads(x) for x in (out / "results.partial.jsonl").read_text().splitlines()]
    assert {r["scene"] for r in partial} == {"uncluttered_000"} and not (out / "table1.json").exists()
    # A scene without the heatmaps of an object fails so too, rather than run with no heat.
    heat = scenes[1].folder / "heatmaps"
    shutil.rmtree(scenes[1].folder)
    benchmark_scenes(cache, 2, 0, width=160, height=120, progress=False)  # whole again
    obj = next(heat.iterdir())
    saved = {f: f.read_bytes() for f in obj.iterdir()}
    shutil.rmtree(obj)
    manifest_file = cache / scenes[1].folder.parent.name / "manifest.json"
    manifest = json.loads(manifest_file.read_text())
    files = manifest["scenes"]["uncluttered_001"]["files"]
    manifest["scenes"]["uncluttered_001"]["files"] = {
        f: h for f, h in files.items() if not f.startswith(f"heatmaps/{obj.name}/")
    }
    manifest_file.write_text(json.dumps(manifest))
    assert main([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"is incomplete (no heatmap {obj.name}/" in err and "1 of 1 scene(s) failed" in err, err
    obj.mkdir()
    for f, data in saved.items():
        f.write_bytes(data)  # the manifest no longer lists them: the scene is generated again
    assert main([*args, "--resume"]) == 0
    assert "; 1 scenes kept from the run resumed" in capsys.readouterr().out
    assert {r["scene"] for r in read_rows(out)} == {"uncluttered_000", "uncluttered_001"}
    assert not (out / "failures.txt").exists()


@pytest.mark.parametrize(
    "extra, said",
    [
        (["--icp-iterations", "0"], "--icp-iterations and --icp-points must be >= 1, got 0 and 1000"),
        (["--icp-iterations", "-5"], "--icp-iterations and --icp-points must be >= 1, got -5 and 1000"),
        (["--icp-points", "0"], "--icp-iterations and --icp-points must be >= 1, got 25 and 0"),
        (["--seg-weights", "/nonexistent.pt"], "--seg-weights is for --heatmaps learned"),
        (["--out", ""], "--out is empty"),
        (["--out", " ", "--merge", "x"], "--out is empty"),
    ],
)
def test_cli_eval_refuses_bad_arguments_before_any_work(tmp_path, capsys, extra, said):
    """Out-of-range ICP settings, segmentation weights without learned heatmaps and an empty --out are
    refused with one line and exit code 2 before any scene is generated."""
    args = [
        "eval",
        "--out",
        str(tmp_path / "o"),
        "--scenes",
        "1",
        "--methods",
        "MP+RGB+ICP",
        "--device",
        "cpu",
    ]
    args += ["--width", "160", "--height", "120", "--cache", str(tmp_path / "c"), "--quiet", *extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert said in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "c").exists() and not (tmp_path / "o").exists()


def _strict_json(file: Path):
    """The file read as standard JSON (no NaN or Infinity, as JSON.parse)."""

    def refuse(name):
        raise ValueError(f"{file}: {name} is not JSON")

    return json.loads(file.read_text(), parse_constant=refuse)


def test_resume_refuses_another_device_and_other_settings_before_generating(tmp_path, capsys):
    """A run resumed on another device is refused with one line saying the seconds would mix, its record left
    as it was; so is a resume with another image size or quality, before that size's scenes are generated. A
    run recorded before the hardware was resumes on the device its line names. A finished run resumed runs
    nothing and reports no scene rate; the tables are standard JSON (an empty split is null) and table2.json
    carries the settings too."""
    cache = tmp_path / "c"
    common = ["--uncluttered", "1", "--cluttered", "0", "--methods", "Parts-PF", "--particles", "10"]
    common += ["--iterations", "2", "--cache", str(cache), "--device", "cpu", "--quiet"]
    out = tmp_path / "o"
    assert main(["eval", "--out", str(out), "--width", "160", "--height", "120", *common]) == 0
    t1, t2 = (_strict_json(out / f) for f in ("table1.json", "table2.json"))
    assert t1["methods"]["Parts-PF"]["cluttered"] == {"add_cm": [None, None], "adds_cm": [None, None], "n": 0}
    assert t2["settings"] == t1["settings"] and t2["device"] == t1["device"]
    capsys.readouterr()
    size = ["--width", "160", "--height", "120"]
    assert main(["eval", "--out", str(out), "--resume", *size, *common]) == 0
    said = capsys.readouterr().out
    assert "(no scene left to run); 1 scenes kept" in said and "scenes/s" not in said
    run_file = out / "run.json"
    made = json.loads(run_file.read_text())
    assert made["hardware"] == [f"cpu ({device_name('cpu').split(' (', 1)[1]}"]
    gpu = {**made, "device": "cuda:0 (NVIDIA H100 80GB HBM3)", "hardware": ["cuda (NVIDIA H100 80GB HBM3)"]}
    run_file.write_text(json.dumps(gpu))
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    assert main(["eval", "--out", str(out), "--resume", *size, *common]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "it ran on cuda:0 (NVIDIA H100 80GB HBM3)" in err, err
    assert "seconds would mix two devices" in err and "another --out" in err
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    legacy = {k: v for k, v in made.items() if k != "hardware"}  # as wbp wrote it before
    run_file.write_text(json.dumps({**legacy, "device": gpu["device"]}))
    assert main(["eval", "--out", str(out), "--resume", *size, *common]) == 2
    assert "seconds would mix" in capsys.readouterr().err
    run_file.write_text(json.dumps(legacy))
    assert main(["eval", "--out", str(out), "--resume", *size, *common]) == 0
    for other, what in (
        (["--width", "96", "--height", "72"], "image: '160x120' vs '96x72'"),
        (["--quality", "0.25", *size], "quality: 0.5 vs 0.25"),
    ):
        assert main(["eval", "--out", str(out), "--resume", *other, *common]) == 2
        assert what in capsys.readouterr().err
    assert sorted(p.name for p in cache.iterdir()) == ["bench_q0.50_160x120"]  # nothing generated for them


def test_run_headers_name_the_device_and_the_workers(tmp_path, monkeypatch):
    """With --devices the header says how many worker processes ran, with a local Ray instance the kind and
    model of the device its tasks ran on (the scenes run here in process: only the records are checked)."""
    import warp as wp

    import wbp.distributed
    from wbp.eval import benchmark_scenes

    real = wbp.distributed.map_scenes
    monkeypatch.setattr(
        wbp.distributed,
        "map_scenes",
        lambda fn, jobs, devices, ray, progress, on_result: real(fn, jobs, ["cpu"], None, False, on_result),
    )
    scenes = benchmark_scenes(tmp_path / "c", 1, 0, width=160, height=120, progress=False)
    settings = EvalSettings(particles=10, iterations=2)
    here = device_name("cuda:0" if wp.is_cuda_available() else "cpu")
    for kw, line in (
        ({"devices": ["cpu", "cpu"]}, f"{device_name('cpu')}, 2 worker processes"),
        ({"ray_address": "local"}, f"ray local: Ray tasks on {here}"),
        ({"ray_address": "local", "devices": ["cpu"]}, f"ray local: Ray tasks on {device_name('cpu')}"),
    ):
        out = tmp_path / f"o{len(list(tmp_path.iterdir()))}"
        result = run_eval(["Parts-PF"], scenes, "cpu", settings, out, progress=False, **kw)
        assert result["device"] == line
        assert f"Device: {line}\n" in (out / "table1.md").read_text()
        assert json.loads((out / "run.json").read_text())["device"] == line


def test_merge_and_resume_compare_only_the_settings_the_methods_use(tmp_path, capsys):
    """Runs that differ only in settings none of their methods use go together: MP+RGB-D runs of other
    --icp-points, DRN+ICP runs of other --particles, a DRN+ICP run beside an MP+RGB-D run of other particles
    (each setting of the merged tables then as the run that uses it ran it); a real difference is refused,
    between any two of the runs merged. A resume with other ICP points of a run without ICP goes on."""
    cache = tmp_path / "c"
    size = ["--width", "160", "--height", "120", "--cache", str(cache), "--device", "cpu", "--quiet"]
    size += ["--iterations", "2", "--icp-iterations", "5"]
    u, c = ["--uncluttered", "1", "--cluttered", "0"], ["--uncluttered", "0", "--cluttered", "1"]

    def run(name: str, *extra: str) -> str:
        assert main(["eval", "--out", str(tmp_path / name), *size, *extra]) == 0
        return str(tmp_path / name)

    def merge(*folders: str) -> int:
        return main(
            ["eval", "--merge", *folders, "--out", str(tmp_path / f"m{len(list(tmp_path.iterdir()))}")]
        )

    mp = ["--methods", "MP+RGB-D", "--particles", "10"]
    mp_u = run("mp_u", *u, *mp, "--icp-points", "100")
    mp_c = run("mp_c", *c, *mp, "--icp-points", "200")
    drn = ["--methods", "DRN+ICP", "--icp-points", "150"]
    drn_u = run("drn_u", *u, *drn, "--particles", "10")
    drn_c = run("drn_c", *c, *drn, "--particles", "30")
    capsys.readouterr()
    assert merge(mp_u, mp_c) == 0
    assert merge(drn_u, drn_c) == 0
    assert merge(drn_c, mp_u) == 0
    merged = json.loads((tmp_path / f"m{len(list(tmp_path.iterdir())) - 1}" / "table1.json").read_text())
    assert merged["settings"]["particles"] == 10 and merged["settings"]["icp_points"] == 150
    # Real differences: ICP points between ICP runs, particles between solver runs (through a third run).
    drn_other = run("drn_o", *u, "--methods", "DRN+ICP", "--icp-points", "120")
    mp_other = run("mp_o", *c, "--methods", "MP+RGB-D", "--particles", "12")
    capsys.readouterr()
    assert merge(drn_c, drn_other) == 2
    assert "icp_points: 150 vs 120" in capsys.readouterr().err
    assert merge(drn_c, mp_u, mp_other) == 2  # the two that differ, neither the first
    err = capsys.readouterr().err.strip()
    assert "particles: 10 vs 12" in err and len(err.splitlines()) == 1, err
    # Resume: ICP points mean nothing to MP+RGB-D.
    assert main(["eval", "--out", mp_u, "--resume", *size, *u, *mp, "--icp-points", "300"]) == 0
    assert "1 scenes kept" in capsys.readouterr().out
    assert (
        main(
            [
                "eval",
                "--out",
                drn_u,
                "--resume",
                *size,
                *u,
                *drn[:2],
                "--icp-points",
                "300",
                "--particles",
                "10",
            ]
        )
        == 2
    )
    assert "icp_points: 150 vs 300" in capsys.readouterr().err


def test_part_clouds_back_project_heat_pixel_centres(rng):
    """Every ICP cloud point is a heat pixel (> threshold, with depth) back-projected through its centre: it
    projects to (u, v) (OpenCV's K) and keeps the pixel's depth; on noise-free synthetic depth it lies on the
    part's surface at the ground truth."""
    import trimesh

    from wbp.eval import EvalSettings, part_clouds
    from wbp.synth import SynthConfig, generate_scene

    result = generate_scene(3, SynthConfig(tools=("clamp",), width=160, height=120), "cpu")
    scene, model = result.scene, tool_model("clamp")
    settings = EvalSettings(icp_points=200)
    clouds = part_clouds(scene, {"clamp": model}, settings, rng)
    frame, K = scene.frame, np.asarray(scene.frame.K)
    assert len(clouds) >= 2
    for (_, name), pts in clouds.items():
        assert settings.min_points <= len(pts) <= settings.icp_points
        uv = pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        np.testing.assert_allclose(uv, np.round(uv), atol=1e-6)
        u, v = np.round(uv).astype(int).T
        np.testing.assert_allclose(pts[:, 2], frame.depth[v, u], rtol=1e-6)
        assert (frame.heatmaps["clamp"][name][v, u] > settings.heat_threshold).all()
        part = next(p for p in model.parts if p.name == name)
        gt = scene.gt["clamp"][name]
        local = (pts - gt[:3, 3]) @ gt[:3, :3]
        _, dist, _ = trimesh.proximity.closest_point(part.mesh, local)
        assert np.median(dist) < 1e-3, np.median(dist)


def test_workers_get_absolute_weights_and_the_record_keeps_them_as_given(tmp_path, monkeypatch):
    """--seg-weights given relative reaches the workers absolute (a Ray task resolves a relative path in the
    cluster's folder, another file or none); run.json records it as given, so resume and merge compare it."""
    from wbp.eval import EvalSettings, benchmark_scenes, run_eval

    scenes = benchmark_scenes(tmp_path / "cache", 1, 0, width=64, height=48, progress=False)
    monkeypatch.chdir(tmp_path)
    seen = []

    def capture(fn, jobs, *args, **kwargs):
        seen.extend(jobs)
        raise KeyboardInterrupt

    monkeypatch.setattr("wbp.distributed.map_scenes", capture)
    settings = EvalSettings(particles=4, iterations=1, heatmaps="learned", seg_weights="w.pt")
    with pytest.raises(KeyboardInterrupt):
        run_eval(["MP+RGB-D"], scenes, "cpu", settings, tmp_path / "out", progress=False)
    (job,) = seen
    assert job.settings.seg_weights == str(tmp_path / "w.pt")
    assert json.loads((tmp_path / "out" / "run.json").read_text())["settings"]["seg_weights"] == "w.pt"
