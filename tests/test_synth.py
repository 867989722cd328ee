"""Tests of the synthetic-scene generator (wbp.synth, wbp.synth_sensor) and the ``wbp synth`` command."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh
from reference import raycast_reference

from wbp.apps.cli import main as cli_main
from wbp.io import load_object, read_scene, write_scene
from wbp.render import Renderer
from wbp.synth import LayoutError, SynthConfig, generate_scene, scene_seed
from wbp.synth_sensor import simulate_depth, simulate_heatmaps

W, H = 160, 120
SMALL = SynthConfig(width=W, height=H, n_tools=4)


def world_vertices(result, obj: str) -> np.ndarray:
    """Every vertex of a tool's parts in the world frame (z up, table at z = 0), from the scene's gt poses."""
    world_from_camera = np.linalg.inv(result.camera_from_world)
    model = load_object(next(o.urdf for o in result.scene.objects if o.name == obj))
    pts = []
    for part in model.parts:
        T = world_from_camera @ result.scene.gt[obj][part.name]
        pts.append(np.asarray(part.mesh.vertices) @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sum(a & b) / max(1, np.sum(a | b)))


def test_gt_poses_reproduce_label_image(rng):
    """Meshes loaded from the scene's URDFs, ray cast in float64 at its gt poses, give its label and depth."""
    seed = int(rng.integers(2**31))
    result = generate_scene(seed, dataclasses.replace(SMALL, n_tools=2))
    scene = result.scene
    meshes, poses, legend_index = [result.meshes[0]], [result.mesh_poses[0]], [0]  # the table
    for obj in scene.objects:
        for part in load_object(obj.urdf).parts:
            meshes.append(part.mesh)
            poses.append(scene.gt[obj.name][part.name])
            legend_index.append(result.legend.index((obj.name, part.name)))
    depth, label = raycast_reference(meshes, poses, scene.frame.K, W, H)
    label = np.where(label >= 0, np.asarray(legend_index)[label], -1)
    on_part = (result.label > 0) | (label > 0)
    assert on_part.sum() > 50
    agree = label == result.label
    assert agree[on_part].mean() > 0.995
    np.testing.assert_allclose(result.depth_clean[agree], depth[agree], atol=1e-4)


def test_tools_lie_on_the_table_uncluttered():
    """Without clutter, every tool's lowest point lies on the table plane (within 3 mm)."""
    for seed in range(3):
        result = generate_scene(seed, SMALL)
        for obj in result.scene.gt:
            assert abs(world_vertices(result, obj)[:, 2].min()) < 3e-3


def test_piled_tools_rest_on_the_table_or_on_each_other():
    """In a pile no tool sinks below the table, some lie on it and some are stacked on others."""
    lowest = []
    for seed in range(3):
        result = generate_scene(seed, dataclasses.replace(SMALL, clutter="high", n_tools=8))
        lowest += [world_vertices(result, obj)[:, 2].min() for obj in result.scene.gt]
        # Distractors too: their lowest vertex is on or above the table.
        world_from_camera = np.linalg.inv(result.camera_from_world)
        for k, what in enumerate(result.legend):
            if what == "distractor":
                T = world_from_camera @ result.mesh_poses[k]
                assert (np.asarray(result.meshes[k].vertices) @ T[:3, :3].T + T[:3, 3])[:, 2].min() > -1e-6
    lowest = np.asarray(lowest)
    assert lowest.min() > -1e-6
    assert np.sum(lowest < 3e-3) >= 3
    assert np.sum(lowest > 5e-3) >= 1


def world_bodies(result) -> dict[str, trimesh.Trimesh]:
    """Each tool (its parts merged) and each distractor as one world-frame mesh."""
    world_from_camera = np.linalg.inv(result.camera_from_world)
    bodies: dict[str, list[trimesh.Trimesh]] = {}
    for k, what in enumerate(result.legend):
        if what != "table":
            mesh = result.meshes[k].copy()
            mesh.apply_transform(world_from_camera @ result.mesh_poses[k])
            bodies.setdefault(what[0] if isinstance(what, tuple) else f"distractor_{k}", []).append(mesh)
    return {name: trimesh.util.concatenate(meshes) for name, meshes in bodies.items()}


def test_piled_bodies_touch_without_interpenetrating():
    """In a pile no body reaches into another (0.5 mm), and every lifted body rests within 5 mm of another."""
    lifted = 0
    for seed in range(2):
        bodies = world_bodies(generate_scene(seed, dataclasses.replace(SMALL, clutter="high", n_tools=8)))
        for name, mesh in bodies.items():
            points = trimesh.sample.sample_surface_even(mesh, 2000, seed=0)[0]
            closest = -np.inf  # largest signed distance (positive inside) of a point to another body
            for other, m in bodies.items():
                near = np.all((points > m.bounds[0] - 5e-3) & (points < m.bounds[1] + 5e-3), axis=1)
                if other != name and near.any():
                    closest = max(closest, trimesh.proximity.signed_distance(m, points[near]).max())
            assert closest < 5e-4, name
            if mesh.bounds[0, 2] > 1e-4:
                lifted += 1
                assert closest > -5e-3, name
    assert lifted >= 2


def test_uncluttered_tools_do_not_overlap_in_the_image():
    """Without clutter, tools rendered one at a time cover disjoint pixels, each wholly inside the image."""
    for seed in range(3):
        result = generate_scene(seed, SMALL)
        masks = []
        for obj in result.scene.objects:
            parts = load_object(obj.urdf).parts
            renderer = Renderer([p.mesh for p in parts])
            poses = np.stack([result.scene.gt[obj.name][p.name] for p in parts])
            mask = renderer.render(poses, result.scene.frame.K, W, H).label >= 0
            assert mask.any()
            assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
            masks.append(mask)
        total = np.sum(masks, axis=0)
        assert total.max() == 1


def test_visible_fraction_matches_parts_rendered_alone():
    """A part's visible fraction is its visible pixels over the pixels it covers when rendered alone."""
    result = generate_scene(4, dataclasses.replace(SMALL, clutter="high", n_tools=6))
    K = result.scene.frame.K
    checked = 0
    for k, what in enumerate(result.legend):
        if not isinstance(what, tuple):
            continue
        obj, part = what
        alone = Renderer([result.meshes[k]]).render(result.mesh_poses[k : k + 1], K, W, H).label == 0
        visible = result.visible_masks[obj][part]
        assert np.array_equal(visible, result.label == k)
        assert not np.any(visible & ~alone)
        expected = visible.sum() / alone.sum() if visible.any() else 0.0
        assert result.visible_fraction[obj][part] == pytest.approx(expected, abs=0.02)
        checked += 1
    assert checked >= 12
    fractions = [f for parts in result.visible_fraction.values() for f in parts.values()]
    assert min(fractions) < 0.5  # a pile occludes


def test_occluded_parts_get_no_heat():
    """A part with no visible pixel gets an all-zero heatmap, even at quality 0 with confusers around."""
    mask = np.zeros((H, W), bool)
    mask[40:80, 30:120] = True
    masks = {"a": {"a_left": mask, "a_right": np.zeros((H, W), bool)}, "b": {"b_left": np.roll(mask, 10, 0)}}
    similar = {("a", "a_right"): [("a", "a_left"), ("b", "b_left")]}
    heat = simulate_heatmaps(masks, 0.0, np.random.default_rng(0), similar)
    assert not heat["a"]["a_right"].any()
    assert heat["a"]["a_left"].max() > 0.5
    found = 0
    for seed in range(4):
        result = generate_scene(seed, dataclasses.replace(SMALL, clutter="high", n_tools=8, quality=0.2))
        for obj, parts in result.visible_fraction.items():
            for part, f in parts.items():
                if f == 0.0:
                    found += 1
                    assert not result.scene.frame.heatmaps[obj][part].any()
    assert found >= 1


def test_heatmaps_follow_the_visible_mask_and_degrade_with_quality():
    """At quality 1 the thresholded heatmap is the visible mask (IoU > 0.8); lower quality lowers the IoU."""
    mean_iou = {}
    for quality in (1.0, 0.5, 0.0):
        ious = []
        for seed in range(3):
            result = generate_scene(
                seed, dataclasses.replace(SMALL, clutter="high", n_tools=6, quality=quality)
            )
            for obj, parts in result.visible_masks.items():
                for part, mask in parts.items():
                    heat = result.scene.frame.heatmaps[obj][part]
                    assert heat.dtype == np.float32 and heat.min() >= 0.0 and heat.max() <= 1.0
                    if mask.sum() >= 40:
                        ious.append(iou(heat > 0.5, mask))
        if quality == 1.0:
            assert min(ious) > 0.8
        mean_iou[quality] = float(np.mean(ious))
    assert mean_iou[1.0] > mean_iou[0.5] + 0.02 > mean_iou[0.0] + 0.04


def test_depth_noise_grows_with_depth():
    """On fronto-parallel planes the depth error's spread grows like z^2 and matches the sensor model."""
    cfg = dataclasses.replace(SMALL, dropout=0.0)
    K = cfg.K
    normal = np.zeros((200, 200, 3), np.float32)
    normal[..., 2] = -1.0
    rng = np.random.default_rng(0)
    zs = np.array([0.6, 1.0, 1.5, 2.0, 3.0])
    stds = []
    for z in zs:
        out = simulate_depth(np.full((200, 200), z, np.float32), normal, K, rng, cfg)
        valid = out > 0
        assert valid.mean() > 0.95
        err = out[valid].astype(np.float64) - z
        assert abs(err.mean()) < 0.5 * z**2 / (cfg.sensor_focal * cfg.baseline * cfg.subpixel) + 1e-3
        stds.append(err.std())
        # Sensor model: axial noise, disparity rounding (uniform in a step) and 1 mm rounding add up.
        step = z**2 / (cfg.sensor_focal * cfg.baseline * cfg.subpixel)
        model = np.sqrt((cfg.depth_noise * z**2) ** 2 + step**2 / 12 + cfg.depth_scale**2 / 12)
        assert 0.6 * model < err.std() < 1.5 * model
    assert np.all(np.diff(stds) > 0)
    slope = np.polyfit(np.log(zs), np.log(stds), 1)[0]
    assert 1.6 < slope < 2.4


def test_depth_goes_missing_at_edges_and_grazing_angles():
    """Pixels by a depth jump drop out with about edge_drop probability; surfaces seen edge-on drop out."""
    cfg = dataclasses.replace(SMALL, dropout=0.0)
    K = np.array([[150.0, 0.0, 100.0], [0.0, 150.0, 100.0], [0.0, 0.0, 1.0]])
    depth = np.full((200, 200), 1.0, np.float32)
    depth[:, 100:] = 1.3
    normal = np.zeros((200, 200, 3), np.float32)
    normal[..., 2] = -1.0
    # Rows 150 on: a normal perpendicular to each pixel's ray.
    u, v = np.meshgrid(np.arange(200), np.arange(150, 200))
    ray = np.stack([(u - 100.0) / 150.0, (v - 100.0) / 150.0, np.ones_like(u)], axis=-1)
    side = np.cross(ray, [1.0, 0.0, 0.0])
    normal[150:] = side / np.linalg.norm(side, axis=-1, keepdims=True)
    out = simulate_depth(depth, normal, K, np.random.default_rng(1), cfg)
    band = out[:150, 98:102] > 0  # within one pixel of the jump
    assert abs((1.0 - band.mean()) - cfg.edge_drop) < 0.1
    assert not out[150:].any()
    assert (out[:148, :90] > 0).mean() > 0.97


def test_same_seed_same_scene_other_seed_other_scene():
    """A seed fixes the scene; another seed changes it; the heatmap quality changes only the heatmaps."""
    cfg = dataclasses.replace(SMALL, clutter="high")
    a, b, c = generate_scene(7, cfg), generate_scene(7, cfg), generate_scene(8, cfg)
    np.testing.assert_array_equal(a.scene.frame.rgb, b.scene.frame.rgb)
    np.testing.assert_array_equal(a.scene.frame.depth, b.scene.frame.depth)
    for obj in a.scene.gt:
        for part in a.scene.gt[obj]:
            np.testing.assert_array_equal(a.scene.gt[obj][part], b.scene.gt[obj][part])
            np.testing.assert_array_equal(
                a.scene.frame.heatmaps[obj][part], b.scene.frame.heatmaps[obj][part]
            )
    assert not np.array_equal(a.scene.frame.rgb, c.scene.frame.rgb)
    assert not np.allclose(a.camera_from_world, c.camera_from_world)
    d = generate_scene(7, dataclasses.replace(cfg, quality=0.9))
    np.testing.assert_array_equal(a.scene.frame.rgb, d.scene.frame.rgb)
    np.testing.assert_array_equal(a.scene.frame.depth, d.scene.frame.depth)
    assert any(
        not np.array_equal(a.scene.frame.heatmaps[o][p], d.scene.frame.heatmaps[o][p])
        for o in a.scene.gt
        for p in a.scene.gt[o]
    )


def test_scene_folder_round_trip(tmp_path):
    """write_scene then read_scene gives back the generated scene exactly (it is stored quantised)."""
    result = generate_scene(3, dataclasses.replace(SMALL, clutter="high"))
    scene = result.scene
    write_scene(tmp_path / "s", scene)
    back = read_scene(tmp_path / "s")
    np.testing.assert_array_equal(back.frame.rgb, scene.frame.rgb)
    np.testing.assert_array_equal(back.frame.depth, scene.frame.depth)
    np.testing.assert_allclose(back.frame.K, scene.frame.K)
    assert [o.name for o in back.objects] == [o.name for o in scene.objects]
    for obj, parts in scene.gt.items():
        for part, T in parts.items():
            np.testing.assert_allclose(back.gt[obj][part], T, atol=1e-12)
            np.testing.assert_array_equal(back.frame.heatmaps[obj][part], scene.frame.heatmaps[obj][part])


def test_cli_writes_scene_folders(tmp_path):
    """``wbp synth`` writes N scene folders with gt.json and the synthetic extras; bad arguments exit 2."""
    out = tmp_path / "data"
    args = ["synth", "--out", str(out), "--scenes", "2", "--tools", "3", "--clutter", "high", "--seed", "5"]
    args += ["--width", str(W), "--height", str(H), "--device", "cpu"]
    assert cli_main(args) == 0
    folders = sorted(p.name for p in out.iterdir())
    assert folders == ["scene_0000", "scene_0001"]
    for i, name in enumerate(folders):
        scene = read_scene(out / name)
        assert scene.gt is not None and set(scene.gt) == {o.name for o in scene.objects}
        assert len(scene.objects) == 3 and scene.frame.rgb.shape == (H, W, 3)
        meta = json.loads((out / name / "synth.json").read_text())
        assert set(meta["visible_fraction"]) == set(scene.gt)
        assert meta["seed"] == scene_seed(5, i)
        assert meta["dataset"]["seed"] == 5 and meta["dataset"]["index"] == i
        assert meta["dataset"]["config"]["clutter"] == "high" and meta["dataset"]["config"]["n_tools"] == 3
        assert (out / name / "labels.png").is_file()
    assert cli_main(["synth", "--out", str(out), "--scenes", "1", "--quality", "2"]) == 2


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"width": 64.5}, "width must be an integer, got 64.5"),
        ({"n_tools": True}, "n_tools must be an integer"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"n_distractors": (6, 3)}, r"n_distractors must be a range \(low, high\) with 0 <= low <= high"),
        ({"distance": (-0.1, 1.0)}, "distance must be a range"),
    ],
)
def test_synth_config_refuses_what_would_fail_deep_in_numpy(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SynthConfig(**kwargs)


def test_generate_scene_refuses_a_negative_seed():
    with pytest.raises(ValueError, match="seed must be >= 0, got -1"):
        generate_scene(-1)


def _synth_args(out, scenes=3, seed=5):
    return ["synth", "--out", str(out), "--scenes", str(scenes), "--tools", "2", "--seed", str(seed)] + [
        "--width",
        "64",
        "--height",
        "48",
        "--device",
        "cpu",
    ]


def test_interrupted_synth_leaves_complete_scenes_and_resumes(tmp_path, monkeypatch, capsys):
    """Ctrl-C while scene 1's heatmaps are written leaves scene_0000 whole and no scene_0001 (it was a folder
    without heatmaps or gt.json that localize read as valid), says how many are complete; --resume writes
    the rest, the same bytes as an uninterrupted run, and refuses a folder of other settings."""
    import wbp.io.scene

    out, fresh = tmp_path / "part", tmp_path / "fresh"
    real = wbp.io.scene._write_image
    written = []

    def interrupt(file, image):
        if "heatmaps" in str(file) and "scene_0001" in str(file):
            raise KeyboardInterrupt  # as Ctrl-C arriving after objects.json
        written.append(file)
        return real(file, image)

    monkeypatch.setattr(wbp.io.scene, "_write_image", interrupt)
    assert cli_main(_synth_args(out)) == 130
    err = capsys.readouterr().err
    assert "1 of 3 scene folders" in err and "--resume" in err
    assert sorted(p.name for p in out.iterdir()) == ["scene_0000"]  # no half scene, no hidden leftover
    read_scene(out / "scene_0000")
    monkeypatch.setattr(wbp.io.scene, "_write_image", real)
    assert cli_main(_synth_args(out)) == 2  # without --resume: refused, as before
    assert "--resume" in capsys.readouterr().err
    kept = (out / "scene_0000" / "rgb.png").stat().st_mtime_ns
    # What a run killed outright (SIGKILL, power) leaves: a hidden scene folder, and write_scene's own hidden
    # folder inside a partial one, of scenes this run writes and of one it does not.
    for left in (".scene_0001.partial", ".scene_0007.partial", ".scene_0002.partial/..scene_0002.partial-1"):
        (out / left).mkdir(parents=True)
    assert cli_main([*_synth_args(out), "--resume"]) == 0
    assert "wrote 2 scenes (1 kept from before)" in capsys.readouterr().out
    assert (out / "scene_0000" / "rgb.png").stat().st_mtime_ns == kept
    assert sorted(p.name for p in out.iterdir()) == ["scene_0000", "scene_0001", "scene_0002"]
    assert cli_main(_synth_args(fresh)) == 0
    for name in ("scene_0000", "scene_0001", "scene_0002"):
        for f in ("rgb.png", "depth.png", "gt.json", "synth.json"):
            assert (out / name / f).read_bytes() == (fresh / name / f).read_bytes(), (name, f)
    assert cli_main([*_synth_args(out, seed=6), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.endswith(
        "scene_0000/synth.json: made with seed 5 (this run: 6): resume with the options of the run "
        "that made it"
    ), err


def test_failed_layout_names_the_scene_and_what_was_written(tmp_path, monkeypatch, capsys):
    """A scene whose layout fails stops the run with one line naming it, its seed and the complete folders
    before it (it named neither)."""
    import wbp.synth

    real = wbp.synth.generate_scene
    bad = scene_seed(5, 1)

    def layout(seed, cfg, device):
        if seed == bad:
            raise LayoutError(
                f"could not lay out ['a', 'b'] (clutter 'none') in a {cfg.width}x{cfg.height} view"
            )
        return real(seed, cfg, device)

    monkeypatch.setattr(wbp.synth, "generate_scene", layout)
    out = tmp_path / "d"
    assert cli_main(_synth_args(out)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"scene_0001 (seed {bad}): could not lay out" in err and "the 1 scene folder(s) before it" in err
    assert sorted(p.name for p in out.iterdir()) == ["scene_0000"]


def test_layout_failure_is_a_layout_error():
    """generate_scene raises LayoutError (a ValueError) when the tools do not fit, so that callers can tell it
    from a bad device or setting."""
    with pytest.raises(LayoutError, match="could not lay out"):
        generate_scene(0, SynthConfig(width=640, height=8, n_tools=8))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--device", "bogus"], "--device 'bogus' is not available"),
        (["--width", "20000", "--height", "15000"], "--width and --height must lie in [8, 4096]"),
    ],
)
def test_synth_checks_device_and_size_up_front(tmp_path, capsys, extra, message):
    """An unknown Warp device or a huge image stops `wbp synth` with one line before any scene (they were
    Warp tracebacks), and nothing is written."""
    out = tmp_path / "d"
    assert cli_main(["synth", "--out", str(out), "--scenes", "1", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_synth_without_a_gpu_says_so(tmp_path, capsys):
    """--device cuda (or cuda:0) on a machine without one says that Warp sees no CUDA device."""
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA device")
    for device in ("cuda", "cuda:0"):
        assert cli_main(["synth", "--out", str(tmp_path / "d"), "--scenes", "1", "--device", device]) == 2
        assert "Warp sees no CUDA device" in capsys.readouterr().err


def test_synth_config_refuses_huge_images():
    with pytest.raises(ValueError, match="at most 4096 px a side"):
        SynthConfig(width=20000, height=15000)
