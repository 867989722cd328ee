"""The command line: help, synth -> localize round trip through a scene folder, one-line errors (exit 2)."""

import json
import logging
import re
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from wbp.apps.cli import main
from wbp.io import load_scene_models, read_estimate, read_scene, write_scene
from wbp.solver import STAGES
from wbp.types import Config, ConfigError, JointType, WbpError


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """One small synthetic scene folder with two tools, written by `wbp synth`."""
    out = tmp_path_factory.mktemp("synth")
    args = ["synth", "--out", str(out), "--scenes", "1", "--clutter", "none", "--tools", "2"]
    assert main([*args, "--seed", "3", "--width", "160", "--height", "120", "--device", "cpu"]) == 0
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


def test_synth_refuses_a_folder_of_earlier_scenes(scene_dir, capsys):
    """`wbp synth` into a folder that holds scene folders stops with one line (new scenes would replace some
    and leave the others: a data set of two sizes), and writes nothing."""
    before = sorted(p.name for p in scene_dir.parent.rglob("*"))
    args = ["synth", "--out", str(scene_dir.parent), "--scenes", "2", "--width", "64", "--height", "48"]
    assert main([*args, "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"already holds 1 scene folder(s) ({scene_dir.name})" in err
    assert sorted(p.name for p in scene_dir.parent.rglob("*")) == before


def test_help_lists_subcommands(capsys):
    """`wbp --help` lists every subcommand."""
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for cmd in ("demo", "localize", "synth"):
        assert cmd in text


def test_localize_round_trip(scene_dir, tmp_path, capsys, monkeypatch):
    """`wbp localize` reads a scene folder and writes estimate.json with every object and part; prints ADD,
    and how long reading the scene took when that was slow (here: any time at all)."""
    out = tmp_path / "out"
    args = ["localize", str(scene_dir), "--out", str(out), "--device", "cpu"]
    monkeypatch.setattr("wbp.apps.localize_cmd.SLOW_LOAD_S", 0.0)
    assert main([*args, "--particles", "40", "--iterations", "5"]) == 0
    captured = capsys.readouterr()
    assert "ADD cm" in captured.out
    scene = read_scene(scene_dir)
    n_tri = sum(len(p.mesh.faces) for m in load_scene_models(scene).values() for p in m.parts)
    loaded = f"read the scene and {len(scene.objects)} object model(s), {n_tri:,} triangles, in "
    assert loaded in captured.err, captured.err
    est = read_estimate(out / "estimate.json")
    assert set(est) == {o.name for o in scene.objects}
    for name, e in est.items():
        assert set(e["parts"]) == set(scene.gt[name])
        for T in e["parts"].values():
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
            np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        assert np.isfinite(e["score"])
    # estimate.json is plain JSON of the documented shape
    raw = json.loads((out / "estimate.json").read_text())
    assert set(next(iter(raw.values()))) == {"parts", "joints", "score", "joint_residuals"}
    # the residuals written are those of the poses and joint values written
    models = load_scene_models(scene)
    from wbp.localize import error_rows

    for row in error_rows(scene, models, est):  # the file read back scores as the run printed it
        assert f"{row['object']:<18} {100 * row['add']:7.2f} {100 * row['add_s']:9.2f}" in captured.out
    for name, e in est.items():
        again = models[name].joint_residuals(e["parts"], e["joints"])
        assert set(e["joint_residuals"]) == set(again) == set(models[name].joint_names)
        for j, (dt, dr) in e["joint_residuals"].items():
            assert dt == pytest.approx(again[j][0], abs=1e-5) and dr == pytest.approx(again[j][1], abs=1e-3)


def _input_notes(err: str) -> int:
    """The notes on the input in a run's stderr (a tiny run's estimates may add joint notes of their own)."""
    return err.count("note:") - err.count("note: estimate of ")


def _edit_json(file, edit):
    data = json.loads(file.read_text())
    edit(data)
    file.write_text(json.dumps(data))


def _broken(scene_dir, tmp_path, edit):
    bad = tmp_path / "bad"
    shutil.copytree(scene_dir, bad)
    edit(bad)
    return bad


@pytest.mark.parametrize(
    "what, edit, message",
    [
        ("missing folder", lambda d: shutil.rmtree(d), "bad"),
        ("missing depth", lambda d: (d / "depth.png").unlink(), "depth.png"),
        (
            "K not 3x3",
            lambda d: (d / "camera.json").write_text(
                json.dumps({**json.loads((d / "camera.json").read_text()), "K": [[1, 0], [0, 1]]})
            ),
            "camera.json",
        ),
        ("heatmap part not in URDF", None, "not_a_part"),
        (
            "distortion",
            lambda d: _edit_json(d / "camera.json", lambda c: c.update(D=[0.1, 0, 0, 0, 0])),
            "camera.json: D = [0.1, 0.0, 0.0, 0.0, 0.0]: wbp takes undistorted images",
        ),
        (
            "NaN in K",
            lambda d: _edit_json(d / "camera.json", lambda c: c["K"][0].__setitem__(2, None)),
            "K must be finite, got [[",
        ),
        (
            "URDF a folder",
            lambda d: _edit_json(d / "objects.json", lambda o: o[0].__setitem__("urdf", ".")),
            "is a folder, not a URDF file: ",
        ),
        (
            "object without name",
            lambda d: _edit_json(d / "objects.json", lambda o: o[0].pop("name")),
            "entry 0 must be an object with a string 'name' and 'urdf'",
        ),
        (
            "not a scene",
            lambda d: (d / "camera.json").rename(d / "camera.json.bak"),
            "no camera.json, nor a subfolder with one: neither a scene folder",
        ),
    ],
)
def test_bad_scene_one_line_exit_2(scene_dir, tmp_path, capsys, what, edit, message):
    """A malformed scene folder gives exit code 2 and a one-line message naming the file, no traceback."""
    if edit is None:

        def edit(d):
            scene = read_scene(d)
            obj = scene.objects[0].name
            heat = next(iter(scene.frame.heatmaps[obj].values()))
            scene.frame.heatmaps[obj]["not_a_part"] = heat
            write_scene(d, scene)

    bad = _broken(scene_dir, tmp_path, edit)
    code = main(["localize", str(bad), "--out", str(tmp_path / "o"), "--device", "cpu", "--iterations", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 2, what
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert message in err


def test_localize_notes_parts_without_heatmap(scene_dir, tmp_path, capsys):
    """An object with heatmaps for some of its parts: `wbp localize` runs, and says on stderr which parts have
    none (they count as having no heat); a scene with every heatmap gets no note."""

    def drop_one(d):
        scene = read_scene(d)
        obj = scene.objects[1].name
        part = sorted(scene.frame.heatmaps[obj])[0]
        del scene.frame.heatmaps[obj][part]
        write_scene(d, scene)
        (d / "dropped.txt").write_text(f"{obj} {part}")

    bad = _broken(scene_dir, tmp_path, drop_one)
    obj, part = (bad / "dropped.txt").read_text().split()
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "20", "--iterations", "1"]
    capsys.readouterr()
    assert main(["localize", str(bad), *args]) == 0
    err = capsys.readouterr().err
    assert (
        f"note: {bad / 'heatmaps' / obj}: no heatmap for part(s) {part}; they count as having no heat" in err
    )
    assert _input_notes(err) == 1
    assert main(["localize", str(scene_dir), *args]) == 0
    assert "note:" not in capsys.readouterr().err


def test_localize_notes_heatmaps_without_strong_heat(scene_dir, tmp_path, capsys):
    """Heatmaps saved as 0/1 masks (no pixel above init_heat_threshold) get a note: their object starts around
    the image centre; the run prints the settings it used (particles, iterations, rays)."""

    def masks(d):
        scene = read_scene(d)
        obj = scene.objects[0].name
        for part, h in scene.frame.heatmaps[obj].items():
            scene.frame.heatmaps[obj][part] = (h > 0.5).astype(np.float32) / 255.0
        write_scene(d, scene)
        (d / "weak.txt").write_text(obj)

    bad = _broken(scene_dir, tmp_path, masks)
    obj = (bad / "weak.txt").read_text()
    capsys.readouterr()
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "20", "--iterations", "2"]
    assert main(["localize", str(bad), *args]) == 0
    out, err = capsys.readouterr()
    assert (
        f"note: {bad / 'heatmaps' / obj}: no pixel above init_heat_threshold 0.5 (peak 0.00392, a 0/1 mask? "
        "heatmaps are 255 = 1.0); its particles start around the image centre"
    ) in err
    assert _input_notes(err) == 1
    assert "x 20 particles, 2 iterations, about 16x16 rays per part on cpu" in out


def _scale_depth(factor):
    def edit(d):
        scene = read_scene(d)
        scene.frame.depth = (scene.frame.depth * factor).astype(np.float32)
        write_scene(d, scene)

    return edit


def _saturate_depth(d):
    raw = cv2.imread(str(d / "depth.png"), cv2.IMREAD_UNCHANGED)
    raw[::7, ::3] = 65535  # 1/21 of the pixels: a driver's "no depth"
    cv2.imwrite(str(d / "depth.png"), raw)


def _scale_K(factor):
    def edit(d):
        camera = json.loads((d / "camera.json").read_text())
        K = np.array(camera["K"])
        K[:2] = (K[:2] + [[0, 0, 0.5], [0, 0, 0.5]]) * factor - [
            [0, 0, 0.5],
            [0, 0, 0.5],
        ]  # for factor x size
        camera["K"] = K.tolist()
        (d / "camera.json").write_text(json.dumps(camera))

    return edit


def _millimetre_mesh(d):
    """The first object's URDF copied with its meshes scaled by 1000 (a mesh in millimetres)."""
    objects = json.loads((d / "objects.json").read_text())
    src = Path(read_scene(d).objects[0].urdf)
    shutil.copytree(src.parent, d / "tool")
    urdf = d / "tool" / src.name
    text = urdf.read_text()
    assert "scale=" not in text and text.count('.stl"/>') >= 2
    urdf.write_text(text.replace('.stl"/>', '.stl" scale="1000 1000 1000"/>'))
    objects[0]["urdf"] = f"tool/{src.name}"
    (d / "objects.json").write_text(json.dumps(objects))


def _gt_times(factor):
    def edit(d):
        gt = json.loads((d / "gt.json").read_text())
        for parts in gt.values():
            for T in parts.values():
                for r in range(3):
                    T[r][3] *= factor
        (d / "gt.json").write_text(json.dumps(gt))

    return edit


def _saturate_heatmap(d):
    scene = read_scene(d)
    obj = scene.objects[0].name
    part = sorted(scene.frame.heatmaps[obj])[0]
    scene.frame.heatmaps[obj][part] = np.ones_like(scene.frame.heatmaps[obj][part])
    write_scene(d, scene)


HEAT = r"heat, back-projected at the observed depth, is (?P<r>[0-9.e+-]+) times the size of"


@pytest.mark.parametrize(
    "edit, pattern, ratio",
    [
        # Depth 10x too far or too near: the median depth stays plausible, the heat's size does not.
        (_scale_depth(10.0), rf"camera.json: the objects' {HEAT} their models \(median of 2", (3, 30)),
        (_scale_depth(0.1), rf"camera.json: the objects' {HEAT} their models \(median of 2", (0.03, 0.3)),
        (
            _saturate_depth,
            r"depth.png: 972 pixel\(s\) \(5.1 %\) at 65535, the uint16 maximum, read as 65.535 m",
            None,
        ),
        (_scale_K(4), r"camera.json: principal point \(319.5, 239.5\) outside the 160x120 image", None),
        # The sensor's full-size K on images of half its size: the principal point at the image's corner.
        (
            _scale_K(2),
            r"camera.json: principal point \(159.5, 119.5\) is 50 % of the 160x120 image off",
            None,
        ),
        (_millimetre_mesh, rf"objects.json: (?P<name>\w+)'s {HEAT} its model", (1e-4, 1e-2)),
        (
            _saturate_heatmap,
            r"heatmaps/\w+/\w+.png: above init_heat_threshold 0.5 on 100 % of the image",
            None,
        ),
        (
            _gt_times(1000.0),
            r"gt.json: its parts lie at median z (?P<r>[0-9.e+-]+) m, the observed",
            (500, 2000),
        ),
        (
            _gt_times(-1.0),
            r"gt.json: its parts lie at median z (?P<r>[0-9.e+-]+) m, the observed",
            (-2, -0.5),
        ),
    ],
    ids=[
        "depth x10",
        "depth x0.1",
        "depth 65535",
        "K of 640x480",
        "K of 320x240",
        "mesh in mm",
        "heatmap all 255",
        "gt in mm",
        "gt behind",
    ],
)
def test_localize_notes_inputs_in_wrong_units(scene_dir, tmp_path, capsys, edit, pattern, ratio):
    """Input that reads but cannot be what it should (a depth, K or mesh off by a factor, depth at the
    uint16 maximum, a saturated heatmap) gets a note naming the file to check, and the run goes on; the
    scene as written gets none (test_localize_notes_parts_without_heatmaps)."""
    bad = _broken(scene_dir, tmp_path, edit)
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "10", "--iterations", "1"]
    capsys.readouterr()
    assert main(["localize", str(bad), *args]) == 0
    err = capsys.readouterr().err
    m = re.search(rf"note: {re.escape(str(bad))}/{pattern}", err)
    assert m, err
    if ratio is not None:
        assert ratio[0] < float(m["r"]) < ratio[1], err
    if edit is _millimetre_mesh:  # that object's note alone: the other's size is right
        assert m["name"] == json.loads((scene_dir / "objects.json").read_text())[0]["name"], err
        assert _input_notes(err) == 1, err
    assert "median depth" not in err  # the plausible-range check alone misses each of these


def test_localize_notes_a_depth_scale_off_by_a_thousand(scene_dir, tmp_path, capsys):
    """depth.png in millimetres read with depth_scale 1 (the table ~700 m away) gets a note naming
    camera.json's depth_scale; the right scale gets none."""

    def metres_per_unit_one(d):
        camera = json.loads((d / "camera.json").read_text())
        assert camera["depth_scale"] == 0.001
        camera["depth_scale"] = 1.0
        (d / "camera.json").write_text(json.dumps(camera))

    bad = _broken(scene_dir, tmp_path, metres_per_unit_one)
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "10", "--iterations", "1"]
    capsys.readouterr()
    assert main(["localize", str(bad), *args]) == 0
    err = capsys.readouterr().err
    assert re.search(
        rf"note: {re.escape(str(bad / 'depth.png'))}: median depth [0-9.]+ m, outside 0.05-20", err
    )
    assert "check depth_scale in camera.json" in err
    assert main(["localize", str(scene_dir), *args]) == 0
    assert "depth.png" not in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--devices", "cpu,cpu"], "one scene runs on one device"),
        (["--ray", "local"], "--ray runs a folder of scenes"),
        (["--config", "anneal=2"], "anneal must be in"),
        (["--seed", "2", "--config", "seed=3"], "seed is set with --seed"),
        (["--config", "n_particles=50"], "n_particles is set with --particles"),
        (["--config", "n_iterations=5"], "n_iterations is set with --iterations"),
        (["--config", "anneal=0.5", "--config", "anneal=0.4"], "anneal given twice"),
    ],
)
def test_localize_refuses_options_it_would_ignore(scene_dir, tmp_path, capsys, extra, message):
    """Options one scene cannot honour, and a bad --config, stop `wbp localize` with one line and exit 2
    before the scene loads (nothing is written)."""
    out = tmp_path / "o"
    code = main(["localize", str(scene_dir), "--out", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_outputs_that_cannot_be_written_are_one_line(scene_dir, tmp_path, capsys):
    """An output path that is a file's child or a folder stops `wbp localize` and `wbp demo` with one line
    naming it and exit 2, the demo before it solves anything; an estimate.json in the way leaves no .tmp."""
    afile = tmp_path / "afile"
    afile.write_text("")
    runs = [
        (["localize", str(scene_dir), "--out", str(afile / "o")], str(afile / "o")),
        (
            ["localize", str(scene_dir), "--out", str(afile)],
            f"--out {afile}: is a file, not a folder to write into",
        ),
        (["demo", "--out", str(afile / "x.rrd")], str(afile)),
        (["demo", "--no-trace", "--json", str(afile / "x.json")], str(afile)),
        (["demo", "--out", str(tmp_path)], f"{tmp_path}: is a folder, not a file to write the trace to"),
        (["demo", "--out", str(tmp_path / "t.rrd"), "--no-trace"], "--no-trace writes none"),
        # A trace without .rrd, which the viewer will not open; a --json that would replace the trace.
        (["demo", "--out", str(tmp_path / "mytrace")], "the trace is written as a .rrd file"),
        (
            ["demo", "--out", str(tmp_path / "t.rrd"), "--json", str(tmp_path / "t.rrd")],
            "give them two names",
        ),
        (
            ["demo", "--no-trace", "--trace-every", "2"],
            "--trace-every shapes a trace, and this run writes none",
        ),
        (["demo", "--trace-points", "0"], "trace_points must be an integer >= 1, got 0"),
        # the default's value given without a trace is refused as any other (it was taken for no option)
        (["demo", "--no-trace", "--trace-points", "300"], "--trace-points shapes a trace"),
        (["localize", str(scene_dir), "--out", str(tmp_path / "o2"), "--trace-every", "3"], "writes none"),
        (
            ["localize", str(scene_dir), "--out", str(tmp_path / "o2"), "--trace", "--trace-every", "0"],
            ">= 1",
        ),
    ]
    if Path("/proc").is_dir():  # no one may create a file there, root included
        runs.append((["demo", "--out", "/proc/wbp_demo.rrd"], "/proc/wbp_demo.rrd"))
    for argv, message in runs:
        assert main([*argv, "--device", "cpu"]) == 2, argv
        captured = capsys.readouterr()
        err = captured.err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
        assert "synthesised" not in captured.out, argv  # refused before the demo's scene is made
    assert not (tmp_path / "mytrace").exists() and not (tmp_path / "o2").exists()
    out = tmp_path / "est"
    (out / "estimate.json").mkdir(parents=True)
    args = ["localize", str(scene_dir), "--out", str(out), "--device", "cpu", "--particles", "10"]
    assert main([*args, "--iterations", "1"]) == 2
    assert "estimate.json: is a folder, not a file to write the estimate to" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["estimate.json"]


def test_localize_batch_profile_and_skipped_folders(scene_dir, tmp_path, capsys):
    """A batch refuses --profile (it times one scene), names the subfolders it skips, and prints each
    scene's settings."""
    batch = tmp_path / "batch"
    shutil.copytree(scene_dir, batch / "s0")
    (batch / "notes").mkdir()
    args = ["localize", str(batch), "--out", str(tmp_path / "o"), "--device", "cpu"]
    assert main([*args, "--profile"]) == 2
    assert "--profile times one scene" in capsys.readouterr().err
    bad_devices = ["localize", str(batch), "--out", str(tmp_path / "o"), "--devices", "cpu,cuda:7"]
    assert main(bad_devices) == 2
    assert "device 'cuda:7' is not available" in capsys.readouterr().err
    # with --ray, --device names the tasks' device: checked, not ignored (it ran on the CPU before)
    assert (
        main(["localize", str(batch), "--out", str(tmp_path / "o"), "--ray", "local", "--device", "cuda:7"])
        == 2
    )
    assert "device 'cuda:7' is not available" in capsys.readouterr().err
    assert main([*args, "--particles", "20", "--iterations", "1"]) == 0
    out = capsys.readouterr().out
    assert "skipped 1 folder(s) without camera.json: notes" in out
    assert (
        "[1/1] s0: ok, 2 objects on cpu (20 particles, 1 iterations, about 16x16 rays per part, seed 0)"
        in out
    )


def test_localize_batch_failure_leaves_no_earlier_estimate(scene_dir, tmp_path, capsys, caplog):
    """A scene that fails in a batch keeps no estimate.json or trace.rrd of an earlier run (it would read as
    this run's); the others are written; the summary counts both."""
    batch, out = tmp_path / "batch", tmp_path / "o"
    for name in ("s0", "s1"):
        shutil.copytree(scene_dir, batch / name)
    args = ["localize", str(batch), "--out", str(out), "--device", "cpu", "--particles", "20"]
    assert main([*args, "--iterations", "1", "--trace"]) == 0
    assert (out / "s1" / "estimate.json").is_file() and (out / "s1" / "trace.rrd").is_file()
    capsys.readouterr()
    (batch / "s1" / "depth.png").write_bytes(b"not a png")
    assert main([*args, "--iterations", "1"]) == 2
    text = capsys.readouterr().out
    assert re.search(r"\[[12]/2\] s1: FAILED on cpu: ", text), text
    # reported by the CLI's lines, not again as a warning of the library's log (stderr outside pytest)
    assert not [r for r in caplog.records if r.name == "wbp.distributed" and r.levelno >= logging.WARNING]
    assert "estimate.json of 1 scene(s); 1 failed" in text
    assert not (out / "s1" / "estimate.json").exists() and not (out / "s1" / "trace.rrd").exists()
    assert (out / "s0" / "estimate.json").is_file() and not (out / "s0" / "trace.rrd").exists()


def test_localize_trace_records_real_solver(scene_dir, tmp_path, capsys):
    """`wbp localize --trace` records the real solver: entities for every part, iterations 0..K-1; the
    summary names the seed and says what share of the run the trace took, for the four iterations recorded."""
    rr = pytest.importorskip("rerun")
    out = tmp_path / "out"
    args = ["localize", str(scene_dir), "--out", str(out), "--device", "cpu", "--trace"]
    assert main([*args, "--particles", "30", "--iterations", "4", "--seed", "5"]) == 0
    text = capsys.readouterr().out
    from wbp.benchutil import device_name

    on = re.escape(f"on cpu ({device_name('cpu')}, ") + r"\d+ threads, eager launches\), seed 5: ([0-9.]+) s"
    run_s = float(re.search(on, text).group(1))  # the CPU named: its timings are its own
    trace = re.search(
        r"of which the trace ([0-9.]+) s: 4 iterations recorded, ([0-9.]+) ms each \(([0-9.]+) ms", text
    )
    assert trace, text
    trace_s, each_ms, render_ms = map(float, trace.groups())
    assert 0 < render_ms <= each_ms and each_ms == pytest.approx(
        trace_s * 1e3 / 4, abs=5 / 4 + 0.05
    )  # printed to 10 ms, 0.1 ms
    assert trace_s <= run_s + 0.01
    entities: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(out / "trace.rrd").store().stream():
        entities.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk)
    scene = read_scene(scene_dir)
    iterations = set()
    for obj in scene.objects:
        for part in scene.gt[obj.name]:
            assert f"world/particles/{obj.name}/{part}" in entities
            assert f"world/objects/{obj.name}/{part}/mesh" in entities
            for c in entities[f"metrics/{obj.name}/{part}/add_m"]:
                iterations |= set(c.to_record_batch().column("iteration").to_pylist())
    assert iterations == {0, 1, 2, 3}


def test_config_overrides_parse_and_refuse():
    """--config NAME=VALUE parses by field type; unknown names, bad and out-of-range values are refused."""
    base = Config()
    cfg = base.with_overrides(["occlusion_margin=0.03", "use_depth=false", "max_rays = 8", "seed=4"])
    assert (cfg.occlusion_margin, cfg.use_depth, cfg.max_rays, cfg.seed) == (0.03, False, 8, 4)
    assert base.with_overrides([]) == base and base.occlusion_margin == Config().occlusion_margin
    for bad, message in [
        ("occlusion", "expected NAME=VALUE"),
        ("no_such=1", "Config has no field 'no_such'"),
        ("use_depth=maybe", "bool value expected"),
        ("max_rays=1.5", "int value expected"),
        ("n_particles=0", "n_particles must be >= 1"),
        ("object_flip_jitter=0", "object_flip_jitter must be >= 1, got 0"),
        ("object_flip_top=-2", r"object_flip_top must be >= 0 \(0: every turn\), got -2"),
        ("object_flip_refine=-1", "object_flip_every and object_flip_refine must be >= 0"),
        ("depth_sigma=nan", "depth_sigma must be a finite number, got nan"),
        ("anneal=inf", "anneal must be a finite number"),
        ("anneal=1.5", r"anneal must be in \(0.0, 1.0\], got 1.5"),
        ("message_particles=-3", r"message_particles must be in \[0, inf\], got -3"),
        ("heat_threshold=7", r"heat_threshold must be in \[0.0, 1.0\)"),
        ("init_heat_threshold=1", r"init_heat_threshold must be in \[0.0, 1.0\), got 1.0"),  # no pixel passes
        ("diffuse_pos=-1", r"diffuse_pos must be in \[0.0, inf\]"),
        ("max_rays=-1", r"max_rays must be in \[0, 32768\], got -1"),
        ("max_rays=4294967297", r"max_rays must be in \[0, 32768\]"),  # would wrap to 1 in the kernel
    ]:
        with pytest.raises(WbpError, match=message):
            base.with_overrides([bad])
    assert base.with_overrides(["heat_threshold=0.999"]).heat_threshold == 0.999
    # Parsed by the field's type, whatever the current value's: a NumPy bool, an int in a float field.
    assert Config(use_depth=np.bool_(True)).with_overrides(["use_depth=false"]).use_depth is False
    assert Config(sigma_t=1).with_overrides(["sigma_t=0.5"]).sigma_t == 0.5


def test_config_checks_types_of_direct_construction():
    """Config built in Python refuses a float count, a bool number and NaN, which --config cannot give."""
    from wbp.types import ConfigError

    for kwargs, message in [
        ({"n_particles": 300.0}, "n_particles must be an int, got 300.0"),
        ({"rgb_weight": True}, "rgb_weight must be a finite number, got True"),
        ({"use_depth": 1}, "use_depth must be a bool, got 1"),
        ({"sigma_t": float("nan")}, "sigma_t must be a finite number, got nan"),
        ({"seed": 2**31}, r"seed must be in \[0, 1073741824\], got 2147483648"),  # the device seed is int32
        ({"seed": -1}, r"seed must be in \[0, "),
    ]:
        with pytest.raises(ConfigError, match=message):
            Config(**kwargs)
    assert Config(anneal=1, n_particles=np.int64(5)).n_particles == 5  # an int for a float, a NumPy int


def test_eval_bad_config_stops_before_scenes(tmp_path, capsys):
    """`wbp eval --config` with an unknown field exits 2 with one line, before generating any scene."""
    args = ["eval", "--out", str(tmp_path / "o"), "--scenes", "1", "--cache", str(tmp_path / "c")]
    assert main([*args, "--device", "cpu", "--config", "occlusion_margn=0.03"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Config has no field 'occlusion_margn'" in err[0]
    assert not (tmp_path / "c").exists()
    for extra, message in (
        (["--device", "cpu", "--config", "seed=1"], "seed is set with --seed"),
        (["--device", "cpu", "--config", "anneal=0.5", "--config", "anneal=0.5"], "anneal given twice"),
        (["--device", "cuda:7"], "device 'cuda:7' is not available"),
        (["--device", "cpu", "--width", "4"], "--width and --height must be at least 8"),
    ):
        assert main([*args, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--particles", "0"], "n_particles must be >= 1, got 0"),
        (["--iterations", "-2"], "n_iterations must be >= 0, got -2"),
        (["--config", "aug_axis_frac=1.5"], "aug_axis_frac must be in [0, 1]"),
    ],
)
def test_demo_out_of_range_options_exit_with_one_line(capsys, option, message):
    """`wbp demo` with an out-of-range particle count, iteration count or Config value exits 2 with the
    field named on one line (a ConfigError is a WbpError), before any scene is made."""
    assert main(["demo", "--device", "cpu", *option]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("wbp demo: error: ") and message in err[0], err


def test_localize_config_applies_after_method():
    """`wbp localize --method MP+RGB --config ...` sets the fields after the method's own settings."""
    from wbp.apps.cli import build_parser
    from wbp.apps.localize_cmd import _config

    argv = ["localize", "s", "--out", "o", "--method", "MP+RGB", "--config", "use_depth=true"]
    args = build_parser().parse_args([*argv, "--config", "occlusion_margin=0.04"])
    cfg = _config(args, "cpu")
    assert cfg.use_depth and cfg.occlusion_margin == 0.04 and cfg.max_rays == 16  # CPU default kept
    assert not _config(build_parser().parse_args(argv[:6]), "cpu").use_depth


def test_browser_thumbnail_files_in_heatmaps_are_skipped(scene_dir, tmp_path):
    """A file browser's Thumbs.db or desktop.ini under heatmaps/ is left out, like .DS_Store; any other
    stray file is refused (test_bad_scene_one_line_exit_2)."""

    def thumbnails(d):
        obj = sorted(p for p in (d / "heatmaps").iterdir())[0]
        for name in ("Thumbs.db", "desktop.ini", ".DS_Store"):
            (d / "heatmaps" / name).write_bytes(b"\0")
            (obj / name).write_bytes(b"\0")

    bad = _broken(scene_dir, tmp_path, thumbnails)
    a, b = read_scene(scene_dir).frame.heatmaps, read_scene(bad).frame.heatmaps
    assert a.keys() == b.keys() and all(a[o].keys() == b[o].keys() for o in a)


def test_synth_refuses_a_negative_seed(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "s"), "--seed", "-3", "--device", "cpu"]) == 2
    assert capsys.readouterr().err.strip().endswith("--seed must be >= 0, got -3")
    assert not (tmp_path / "s").exists()


def test_localize_with_no_iterations_reports_no_iteration_time(scene_dir, tmp_path, capsys):
    """--iterations 0 gives the initial estimate; the report has no time per iteration (there is none)."""
    args = ["localize", str(scene_dir), "--out", str(tmp_path / "o"), "--device", "cpu", "--iterations", "0"]
    assert main([*args, "--particles", "10"]) == 0
    out = capsys.readouterr().out
    assert (
        re.search(r"0 iterations, .* seed 0: [0-9.]+ s; set-up [0-9.]+ s", out) and "ms/iteration" not in out
    )
    assert (tmp_path / "o" / "estimate.json").is_file()


def test_trace_without_rerun_is_one_line_before_the_solve(scene_dir, tmp_path, capsys, monkeypatch):
    """--trace where the Rerun SDK does not import: a one-line error naming it, before any solver set-up; a
    missing package the trace needs besides is named as itself, not as the Rerun SDK."""
    import rerun

    import wbp.localize

    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    monkeypatch.delitem(sys.modules, "wbp.viz", raising=False)
    monkeypatch.setattr(wbp.localize, "Solver", lambda *a, **k: pytest.fail("the solver was set up"))
    args = ["localize", str(scene_dir), "--out", str(tmp_path / "o"), "--device", "cpu", "--trace"]
    assert main([*args, "--particles", "10", "--iterations", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "a trace needs the Rerun SDK (pip install rerun-sdk)" in err, err
    monkeypatch.setitem(sys.modules, "rerun", rerun)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # the trace's colours: another package, named
    assert main([*args, "--particles", "10", "--iterations", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "a trace needs matplotlib: import of matplotlib halted" in err, err


def test_heat_scale_follows_depth_focal_length_and_mesh_size(scene_dir):
    """heat_scale is linear in the depth, inverse in the focal length and in the model's size (exactly: a
    median and a percentile extent scale with them), and about 1 on the scene as synthesised."""
    import dataclasses

    from wbp.checks import heat_scale
    from wbp.io import load_scene_models

    scene = read_scene(scene_dir)
    models = load_scene_models(scene)
    frame = scene.frame
    far = dataclasses.replace(scene, frame=dataclasses.replace(frame, depth=frame.depth * 3.0))
    K = frame.K.copy()
    K[:2, :2] *= 2.0
    long_lens = dataclasses.replace(scene, frame=dataclasses.replace(frame, K=K))
    for name, model in models.items():
        base = heat_scale(scene, model, name, 0.5)
        assert 0.4 < base < 3.0, name
        parts = [dataclasses.replace(p, points=p.points * 4.0) for p in model.parts]
        joints = []
        for j in model.joints:  # every length x4: offsets, and the limits of a prismatic joint
            j = dataclasses.replace(j, origin=j.origin.copy(), child_offset=j.child_offset.copy())
            j.origin[:3, 3] *= 4.0
            j.child_offset[:3, 3] *= 4.0
            if j.type == JointType.PRISMATIC:
                j.lower, j.upper = 4.0 * j.lower, 4.0 * j.upper
            joints.append(j)
        big = dataclasses.replace(model, parts=parts, joints=joints)
        assert heat_scale(far, model, name, 0.5) == pytest.approx(3.0 * base, rel=1e-5)
        assert heat_scale(long_lens, model, name, 0.5) == pytest.approx(base / 2.0, rel=1e-5)
        assert heat_scale(scene, big, name, 0.5) == pytest.approx(base / 4.0, rel=1e-5)


def test_joint_notes_name_the_worst_broken_joint():
    """An estimate whose parts break a joint by more than 3 cm gets one note naming the joint broken most; one
    within 3 cm gets none, however turned (a round part's roll breaks the rotation and looks the same)."""
    from wbp.checks import joint_notes
    from wbp.solver import Estimate

    def est(residuals):
        return Estimate(parts={}, joints={}, score=0.0, joint_residuals=residuals)

    notes = joint_notes(
        {
            "ok": est({"a": (0.029, 3.1), "b": (0.0, 0.0)}),
            "moved": est({"a": (0.01, 0.1), "b": (0.05, 0.2), "c": (0.04, 0.45)}),
            "none": est({}),
        }
    )
    assert notes == [
        "estimate of moved: its parts lie 5.0 cm from where joint b puts them: at least one part is likely "
        "wrong (joint_residuals in estimate.json)"
    ]


def test_localize_from_python_checks_its_arguments_before_the_set_up(scene_dir, tmp_path, monkeypatch):
    """wbp.localize.localize: a model missing for an object, an unknown device or a trace path that cannot
    be written is one SceneError / OSError before any solver is built; config None takes the defaults;
    --profile with the flips off times min(20, iterations) iterations, not an object-flip period."""
    import dataclasses

    import wbp.localize
    from wbp.io import load_scene_models
    from wbp.localize import localize
    from wbp.types import SceneError

    scene = read_scene(scene_dir)
    models = load_scene_models(scene)
    built = []
    solver_cls = wbp.localize.Solver
    monkeypatch.setattr(wbp.localize, "Solver", lambda *a, **k: built.append(1) or solver_cls(*a, **k))
    first = scene.objects[0].name
    afile = tmp_path / "afile"
    afile.write_text("")
    tiny = Config(n_particles=8, n_iterations=2, max_rays=4)
    shape = scene.frame.depth.shape

    def with_heat(heatmaps):
        return dataclasses.replace(scene, frame=dataclasses.replace(scene.frame, heatmaps=heatmaps))

    for kwargs, error, message in [
        ({"models": {k: v for k, v in models.items() if k != first}}, SceneError, f"object {first!r}"),
        ({"device": "cuda:7"}, SceneError, "device 'cuda:7' is not available"),
        ({"trace": afile / "t.rrd"}, OSError, str(afile)),
        ({"trace": tmp_path / "t.txt"}, ConfigError, "give a name ending in .rrd"),
        ({"trace": tmp_path / "t.rrd", "trace_every": 0}, ConfigError, "trace_every must be an integer >= 1"),
        ({"trace": tmp_path / "t.rrd", "trace_points": 2.5}, ConfigError, "trace_points must be an integer"),
        # Heatmaps as one (P, H, W) array, or per object: the frame's own check says what they must be (they
        # were an AttributeError and a ValueError of numpy).
        (
            {"scene": with_heat(np.zeros((2, *shape), np.float32))},
            SceneError,
            "Frame.heatmaps must be a dict",
        ),
        ({"scene": with_heat({first: np.zeros((2, *shape))})}, SceneError, "Frame.heatmaps must be a dict"),
    ]:
        args = {"scene": scene, "models": models, "config": tiny, "device": "cpu", **kwargs}
        with pytest.raises(error, match=re.escape(message)):
            localize(**args)
    assert not built and not (tmp_path / "t.txt").exists() and not (tmp_path / "t.rrd").exists()
    steps = []
    row = {s: 1.0 for s in (*STAGES, "total")}
    monkeypatch.setattr(solver_cls, "step_profiled", lambda self: steps.append(1) or row)
    no_flips = dataclasses.replace(tiny, use_messages=False, object_flip_every=400)
    result = localize(scene, models, no_flips, "cpu", profile=True)
    assert len(steps) == 2 and result.profile["total"] == 1.0

    class Built(Exception):
        pass

    def capture(models, frame, config, device, object_names):
        raise Built(config)

    monkeypatch.setattr(wbp.localize, "Solver", capture)
    with pytest.raises(Built) as e:
        localize(scene, models, None, "cpu")
    assert e.value.args[0] == Config()  # None: the defaults


def test_localize_from_python_warns_what_the_cli_notes(scene_dir):
    """localize() issues wbp.checks' notes as SceneWarning and keeps them in its result (a depth in the
    wrong unit, an object without heatmaps); warn=False keeps them without warning; the scene as synthesised
    has no note on its input."""
    import dataclasses
    import warnings

    from wbp import SceneWarning
    from wbp.io import load_scene_models
    from wbp.localize import localize

    scene = read_scene(scene_dir)
    models = load_scene_models(scene)
    tiny = Config(n_particles=8, n_iterations=1, max_rays=4)
    notes = localize(scene, models, tiny, "cpu", warn=False).notes
    assert [
        n for n in notes if not n.startswith("estimate of ")
    ] == []  # a 1-iteration estimate may break joints
    f = scene.frame
    first = scene.objects[0].name
    heat = {k: v for k, v in f.heatmaps.items() if k != first}
    bad = dataclasses.replace(scene, frame=dataclasses.replace(f, depth=f.depth * 1000.0, heatmaps=heat))
    with pytest.warns(SceneWarning) as caught:
        result = localize(bad, models, tiny, "cpu")
    said = [str(w.message) for w in caught]
    assert said == result.notes[: len(said)]
    assert any(n.startswith("depth.png: median depth ") for n in said), said
    assert any(
        n.startswith(f"heatmaps/{first}: none: its particles start around the image centre") for n in said
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)
        assert localize(bad, models, tiny, "cpu", warn=False).notes == result.notes


def test_model_notes_name_joint_limits_in_degrees_or_millimetres():
    """A revolute joint whose limits span more than a turn (degrees) and a prismatic one sliding more than
    five times its tool (millimetres) each get a note with the limits converted; the bundled tools get none;
    `wbp localize` prints them (input_notes)."""
    import dataclasses
    import math
    from types import SimpleNamespace

    from wbp.assets import tool_urdf
    from wbp.checks import model_notes, model_size
    from wbp.io.urdf import load_object

    tools = ["clamp", "longnose_pliers", "hammer"]
    models = {t: load_object(tool_urdf(t), n_points=64) for t in tools}
    scene = SimpleNamespace(objects=[SimpleNamespace(name=t) for t in tools])
    assert model_notes(scene, models) == []

    def with_limits(model, lower, upper):
        (k,) = [i for i, j in enumerate(model.joints) if j.type != JointType.FIXED]
        joints = list(model.joints)
        joints[k] = dataclasses.replace(joints[k], lower=lower, upper=upper)
        return dataclasses.replace(model, joints=joints), joints[k].name

    pliers, pj = with_limits(models["longnose_pliers"], -90.0, 90.0)
    clamp, cj = with_limits(models["clamp"], 0.0, 200.0)
    turn, _ = with_limits(models["longnose_pliers"], -math.pi, math.pi)  # one turn exactly: no note
    bad = {**models, "longnose_pliers": pliers, "clamp": clamp}
    notes = model_notes(scene, bad)
    ratio = 200 / model_size(clamp)
    assert 500 < ratio < 800
    assert notes == [
        f"objects.json: clamp's URDF: joint {cj} slides 200 (limits [0, 200]), {ratio:.0f} times the size of "
        "its model; URDF limits are metres (read as millimetres: [0, 0.2])",
        f"objects.json: longnose_pliers's URDF: joint {pj} has limits [-90, 90], more than a turn; URDF "
        "limits are radians (read as degrees they would be [-1.571, 1.571])",
    ]
    assert model_notes(scene, {**models, "longnose_pliers": turn}) == []


def test_localize_notes_joint_limits_in_degrees(scene_dir, tmp_path, capsys):
    """`wbp localize` on a scene whose URDF has a revolute joint limited in degrees notes it and runs on
    (the boxcutter's fixed blade joint made revolute, [-45, 45])."""
    scene = read_scene(scene_dir)
    (k,) = [i for i, o in enumerate(scene.objects) if o.name == "boxcutter"]
    src = Path(scene.objects[k].urdf)
    tool = tmp_path / "tool"
    shutil.copytree(src.parent, tool)
    urdf = tool / src.name
    fixed = '<joint name="boxcutter_blade_joint" type="fixed">'
    assert fixed in urdf.read_text()
    revolute = fixed.replace("fixed", "revolute") + '<axis xyz="0 0 1"/><limit lower="-45" upper="45"/>'
    urdf.write_text(urdf.read_text().replace(fixed, revolute))

    def use_it(d):
        objects = json.loads((d / "objects.json").read_text())
        objects[k]["urdf"] = str(urdf)
        (d / "objects.json").write_text(json.dumps(objects))

    bad = _broken(scene_dir, tmp_path, use_it)
    args = ["--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "10", "--iterations", "1"]
    capsys.readouterr()
    assert main(["localize", str(bad), *args]) == 0
    err = capsys.readouterr().err
    note = (
        "objects.json: boxcutter's URDF: joint boxcutter_blade_joint has limits [-45, 45], more than a turn"
    )
    assert f"note: {bad / note}" in err, err
    assert main(["localize", str(scene_dir), *args]) == 0
    assert "URDF" not in capsys.readouterr().err


def test_model_notes_a_locked_joint_and_gt_notes_read_the_geometry():
    """A moving joint of range 0 (a <limit> without lower and upper) gets a note; gt_notes measures each
    part's posed centre, not its frame's origin (a valid URDF may put the link frame far from its mesh: the
    note fired on a correct gt.json), and without models the origin."""
    import dataclasses
    from types import SimpleNamespace

    from wbp.assets import tool_urdf
    from wbp.checks import gt_notes, model_notes
    from wbp.io.urdf import load_object

    pliers = load_object(tool_urdf("longnose_pliers"), n_points=32)
    (k,) = [i for i, j in enumerate(pliers.joints) if j.type != JointType.FIXED]
    joints = list(pliers.joints)
    joints[k] = dataclasses.replace(joints[k], lower=0.0, upper=0.0)
    locked = dataclasses.replace(pliers, joints=joints)
    scene = SimpleNamespace(objects=[SimpleNamespace(name="p")])
    (note,) = model_notes(scene, {"p": locked})
    assert f"joint {joints[k].name} has limits [0, 0]: it cannot move" in note

    part = pliers.parts[0]
    centre = np.asarray(part.center, dtype=np.float64)
    T = np.eye(4)
    T[:3, 3] = np.array([0.0, 0.0, 0.8]) - centre  # the part's geometry at 0.8 m, its frame's origin not
    offset = dataclasses.replace(part, center=centre + np.array([0.0, 0.0, 0.7]))
    far = dataclasses.replace(pliers, parts=[offset, *pliers.parts[1:]])
    T_far = T.copy()
    T_far[2, 3] -= 0.7  # the same geometry at 0.8 m, the frame's origin at 0.1 - c_z
    frame = SimpleNamespace(depth=np.full((8, 8), 0.8, dtype=np.float32))
    gt = SimpleNamespace(gt={"p": {part.name: T_far}}, frame=frame)
    assert gt_notes(gt, {"p": far}) == []
    (note,) = gt_notes(gt)  # without the models: the origin, 7x nearer than the depth
    assert note.startswith("gt.json: its parts lie at median z ")


def test_localize_says_when_kernels_compiled_during_the_run(scene_dir, tmp_path, capsys, monkeypatch):
    """Modules that appear in Warp's kernel cache during the iterations (a fresh install's first run, 8 s of
    the demo on the CPU) are reported beside the per-iteration time they inflate; none, no line."""
    import warp as wp

    import wbp.localize

    # One kernel of its own compiled into a fresh cache is one module (not its .cpp, .o and .meta files).
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path / "kernels"))
    (tmp_path / "kernels").mkdir()
    before = wbp.localize._cached_modules()

    @wp.kernel(module="unique")
    def fill(a: wp.array(dtype=float), value: float):
        a[wp.tid()] = value

    a = wp.zeros(4, dtype=float, device="cpu")
    wp.launch(fill, dim=4, inputs=[a, 1.0], device="cpu")
    new = wbp.localize._cached_modules() - before
    assert len(new) == 1 and next(iter(new)).startswith("wp_"), new
    monkeypatch.undo()

    args = ["localize", str(scene_dir), "--out", str(tmp_path / "o"), "--device", "cpu", "--particles", "20"]
    args += ["--iterations", "3"]
    states = iter([{"a"}, {"a", "b", "c"}, {"a"}, {"a"}])
    monkeypatch.setattr(wbp.localize, "_cached_modules", lambda: next(states))
    assert main(args) == 0
    assert "of which compiling 2 Warp kernel module(s) on their first use" in capsys.readouterr().out
    assert main(args) == 0
    assert "compiling" not in capsys.readouterr().out


def test_a_stopped_run_leaves_its_trace_as_partial(scene_dir, tmp_path, capsys, monkeypatch):
    """Ctrl-C in the third iteration of a traced run: exit 130, no trace.rrd (a complete run's name) but
    trace.partial.rrd with the iterations recorded, named on stderr; the next complete run removes it."""
    rr = pytest.importorskip("rerun")
    from wbp.solver import Solver

    out = tmp_path / "out"
    args = ["localize", str(scene_dir), "--out", str(out), "--device", "cpu", "--trace"]
    args += ["--particles", "20", "--iterations", "5", "--trace-every", "1"]
    step = Solver.step
    calls = []

    def stopping(self):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        step(self)

    with monkeypatch.context() as m:
        m.setattr(Solver, "step", stopping)
        assert main(args) == 130
    assert f"the trace up to the stop: {out / 'trace.partial.rrd'}" in capsys.readouterr().err
    assert not (out / "trace.rrd").exists() and not (out / "estimate.json").exists()
    recorded = set()  # the iterations the partial trace holds: the two run before the stop
    for chunk in rr.chunk.RrdReader(out / "trace.partial.rrd").store().stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path.lstrip("/") == "metrics/iteration_ms" and "iteration" in rb.schema.names:
            recorded |= set(rb.column("iteration").to_pylist())
    assert recorded == {0, 1}, recorded
    assert main(args) == 0
    assert (out / "trace.rrd").is_file() and not (out / "trace.partial.rrd").exists()
