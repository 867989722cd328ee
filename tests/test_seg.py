"""Tests of the learned part heatmaps (wbp.seg): network shapes, the soft Jaccard loss, training, weights."""

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from wbp.assets import TOOLS
from wbp.seg import (
    OUTPUT_STRIDE,
    WEIGHTS_PATH,
    DRNSeg,
    augment,
    iou_counts,
    learned_heatmaps,
    make_scenes,
    normalize_rgb,
    one_cycle_lr,
    save_weights,
    scene_targets,
    seg_classes,
    seg_loss,
    segment,
    soft_jaccard_loss,
)
from wbp.synth import tool_model

torch.set_num_threads(2)

SHIPPED_MIN_MEAN_IOU = 0.50
"""Mean IoU (threshold 0.5, parts of 20 px or more) the shipped weights must reach on the fixed test scene.
The shipped CPU-trained weights give 0.55 there (0.41 over 40 held-out scenes, benchmarks/results/seg_iou.md;
0.47 and 0.31 before the network padded frames to multiples of its stride); an untrained network gives about
0."""


@pytest.mark.parametrize("size", [(120, 160), (75, 97)])
def test_forward_full_resolution(size):
    """The network returns one logit map per class at the input resolution (even and odd sizes)."""
    torch.manual_seed(0)
    model = DRNSeg(19, width_mult=0.125).eval()
    with torch.no_grad():
        out = model(torch.randn(2, 3, *size))
    assert out.shape == (2, 19, *size)
    assert torch.isfinite(out).all()


def test_output_stride_and_dilations():
    """Stages 5 and 6 keep output stride 8 with dilations 2 and 4 (DRN-D), features at 1/8 resolution."""
    model = DRNSeg(19, width_mult=0.125).eval()
    dil = [blk.conv1.dilation[0] for blk in model.stages[4]] + [
        blk.conv1.dilation[0] for blk in model.stages[5]
    ]
    assert dil == [2, 2, 4, 4]
    y = model.stem(torch.zeros(1, 3, 64, 96))
    for stage in model.stages:
        y = stage(y)
    assert y.shape[-2:] == (8, 12)


class _Subsample(torch.nn.Module):
    """Feature j = input pixel 8 j: the stride geometry of DRNSeg's stages, with nothing else."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., ::OUTPUT_STRIDE, ::OUTPUT_STRIDE]


@pytest.mark.parametrize("rows", [176, 180, 183])
def test_features_lie_at_the_same_pixels_at_every_size(rows):
    """With the stages reduced to their stride (feature j is pixel 8 j) and an identity head, a ramp image
    i comes back as i - 3.5 (bilinear upsampling by 8 puts feature j at pixel 8 j + 3.5) at every interior
    row, for a height that is a multiple of 8 or not: the mapping training learned (sides of multiples of
    8) holds at any frame size. Upsampled straight to 180 rows, 23 feature rows drifted by up to 4 px."""
    model = DRNSeg(3, width_mult=0.125).eval()
    model.stem = _Subsample()
    model.stages = torch.nn.ModuleList()
    model.head = torch.nn.Conv2d(3, 3, 1, bias=False)
    with torch.no_grad():
        model.head.weight.copy_(torch.eye(3)[:, :, None, None])
        ramp = torch.arange(rows, dtype=torch.float32)[None, None, :, None].expand(1, 3, rows, 40)
        out = model(ramp.contiguous())
    assert out.shape == (1, 3, rows, 40)
    interior = slice(OUTPUT_STRIDE, rows - 2 * OUTPUT_STRIDE)  # away from the clamped top and bottom
    offset = (out - ramp)[0, 0, interior, 0].numpy().astype(np.float64)
    np.testing.assert_allclose(offset, -3.5, atol=1e-4)


def test_soft_jaccard_hand_computed():
    """The soft Jaccard loss equals the hand-computed value and ignores an absent class."""
    p = torch.tensor([[[0.5, 1.0], [0.0, 0.25]], [[0.3, 0.3], [0.3, 0.3]]])[None]
    y = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])[None]
    # Class 0: sum(p*y) = 1.5, sum(p + y - p*y) = 1.75 + 2 - 1.5 = 2.25 -> 1 - 1.5/2.25 = 1/3; class 1 absent.
    loss = soft_jaccard_loss(p, y, eps=0.0)
    np.testing.assert_allclose(float(loss), 1.0 / 3.0, rtol=1e-6)
    # A perfect prediction has zero loss, the complement has loss one.
    np.testing.assert_allclose(float(soft_jaccard_loss(y, y, eps=0.0)), 0.0, atol=1e-7)
    np.testing.assert_allclose(float(soft_jaccard_loss(1 - y, y, eps=0.0)), 1.0, atol=1e-7)


def test_seg_loss_skips_background_in_jaccard(rng):
    """seg_loss without BCE is the soft Jaccard of the sigmoid over channels 1.. only."""
    logits = torch.from_numpy(rng.normal(size=(2, 4, 5, 6))).float()
    target = torch.from_numpy(rng.random((2, 4, 5, 6)) > 0.7).float()
    expected = soft_jaccard_loss(torch.sigmoid(logits[:, 1:]), target[:, 1:])
    np.testing.assert_allclose(float(seg_loss(logits, target)), float(expected), rtol=1e-6)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
    np.testing.assert_allclose(float(seg_loss(logits, target, 0.5)), float(expected + 0.5 * bce), rtol=1e-6)


def test_optimizer_step_lowers_loss():
    """A few Adam steps on a fixed batch lower the training loss."""
    torch.manual_seed(0)
    model = DRNSeg(19, width_mult=0.125)
    x = torch.randn(2, 3, 48, 64)
    y = torch.zeros(2, 19, 48, 64)
    y[:, 3, 10:30, 10:40] = 1
    y[:, 7, 30:45, 40:60] = 1
    y[:, 0] = (y[:, 1:].amax(1) == 0).float()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    with torch.no_grad():
        before = float(seg_loss(model(x), y, 1.0))
    for _ in range(3):
        loss = seg_loss(model(x), y, 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(seg_loss(model(x), y, 1.0))
    assert after < before - 1e-3, (before, after)


def test_class_list_matches_tool_parts():
    """The classes are every tool's URDF parts, in TOOLS order (18 parts), each named <tool>_<part>."""
    expected = [(t, p.name) for t in TOOLS for p in tool_model(t).parts]
    assert seg_classes() == expected
    assert len(expected) == 18
    assert all(part.startswith(tool + "_") for tool, part in expected)


def test_scene_targets_background_complements_parts(rng):
    """Targets put each mask on its class channel; background is exactly where no part is."""
    classes = seg_classes()
    masks = {}
    truth = np.zeros((len(classes), 6, 7), bool)
    for k in rng.choice(len(classes), 4, replace=False):
        obj, part = classes[k]
        truth[k] = rng.random((6, 7)) > 0.6
        masks.setdefault(obj, {})[part] = truth[k]
    t = scene_targets(masks, (6, 7))
    np.testing.assert_array_equal(t[1:], truth)
    np.testing.assert_array_equal(t[0], ~truth.any(0))


def test_augment_identity_and_shapes():
    """With zoom 1, no rotation and no jitter, a crop of the frame's size is the frame or its mirror image."""
    g = torch.Generator().manual_seed(3)
    rgb = torch.rand(4, 3, 12, 16)
    tgt = torch.zeros(4, 3, 12, 16)
    tgt[:, 1, 2:6, 3:9] = 1
    tgt[:, 0] = 1 - tgt[:, 1]
    out_rgb, out_t = augment(rgb, tgt, (12, 16), g, zoom=(1.0, 1.0), max_angle=0.0, jitter=0.0)
    assert out_rgb.shape == (4, 3, 12, 16) and out_t.shape == (4, 3, 12, 16)
    for i in range(4):
        matches = [torch.allclose(out_rgb[i], rgb[i].flip(d), atol=1e-5) for d in ([], [-1], [-2], [-2, -1])]
        assert any(matches)
        np.testing.assert_array_equal(out_t[i, 0].numpy(), 1 - out_t[i, 1:].amax(0).numpy())
    small_rgb, small_t = augment(rgb, tgt, (8, 10), g)
    assert small_rgb.shape == (4, 3, 8, 10) and small_t.shape == (4, 3, 8, 10)
    assert 0.0 <= float(small_rgb.min()) and float(small_rgb.max()) <= 1.0


def test_iou_counts_known():
    """Thresholded intersection / union counts match a hand-made case."""
    p = torch.tensor([[[[0.9, 0.9, 0.1, 0.1]]]])
    y = torch.tensor([[[[1.0, 0.0, 1.0, 0.0]]]])
    inter, union = iou_counts(p, y)
    assert inter.tolist() == [1] and union.tolist() == [3]


@pytest.mark.skipif(not WEIGHTS_PATH.is_file(), reason="no shipped segmentation weights")
def test_shipped_weights_segment_scene():
    """The shipped weights load and segment a fixed held-out synthetic scene above a stated mean IoU."""
    from wbp.synth import SynthConfig, generate_scene

    record = json.loads(WEIGHTS_PATH.with_suffix(".json").read_text())
    w, h = record["frame_res"]
    res = generate_scene(987654, SynthConfig(width=w, height=h, n_tools=4, clutter="none"), "cpu")
    heat = segment(res.scene.frame.rgb)
    assert set(heat) == set(TOOLS)
    ious = []
    for obj, parts in res.visible_masks.items():
        for part, mask in parts.items():
            hm = heat[obj][part]
            assert hm.shape == (h, w) and hm.dtype == np.float32
            assert 0.0 <= hm.min() and hm.max() <= 1.0
            if mask.sum() >= 20:
                pred = hm > 0.5
                ious.append((pred & mask).sum() / (pred | mask).sum())
    assert np.mean(ious) > SHIPPED_MIN_MEAN_IOU, ious
    # Full input resolution out at another size too.
    big = segment(np.ascontiguousarray(np.repeat(np.repeat(res.scene.frame.rgb, 2, 0), 2, 1)))
    assert big["hammer"]["hammer_head"].shape == (2 * h, 2 * w)


def test_normalize_rgb():
    """Normalisation subtracts the ImageNet mean and divides by its std per channel."""
    x = torch.full((1, 3, 2, 2), 0.5)
    out = normalize_rgb(x)
    expected = (0.5 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(out[0, :, 0, 0].numpy(), expected, rtol=1e-6)


def test_make_scenes_workers_match_serial():
    """Frames generated by spawned workers equal those of one process, in seed order; a subset keeps order."""
    seeds = [3, 11, 4]
    serial = make_scenes(seeds, 96, 72, progress=False)
    pooled = make_scenes(seeds, 96, 72, progress=False, workers=2)
    assert serial.seeds == pooled.seeds == seeds
    assert torch.equal(serial.rgb, pooled.rgb) and torch.equal(serial.target, pooled.target)
    sub = serial.subset({4, 3})
    assert sub.seeds == [3, 4] and torch.equal(sub.rgb[1], serial.rgb[2])


def test_one_cycle_lr_shape():
    """Warm-up from peak/25 to the peak, then a cosine down to peak/final_div, monotone on each side."""
    lr = [one_cycle_lr(1.0, p) for p in np.linspace(0.0, 1.0, 101)]
    assert lr[0] == pytest.approx(0.04) and max(lr) == pytest.approx(1.0) and lr[-1] == pytest.approx(0.01)
    peak = int(np.argmax(lr))
    assert peak == 10
    assert np.all(np.diff(lr[: peak + 1]) >= 0)
    assert np.all(np.diff(lr[peak:]) <= 0)


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """An untrained narrow network as a checkpoint (frame 64x48), its head random so that channels differ."""
    torch.manual_seed(0)
    model = DRNSeg(1 + len(seg_classes()), 0.125)
    with torch.no_grad():
        model.head.weight.normal_(0.0, 0.5)
        model.head.bias.normal_(0.0, 1.0)
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    save_weights(model.eval(), path, {"frame_res": [64, 48]})
    return path


def test_learned_heatmaps_map_instances_to_classes(tiny_weights, rng):
    """Each object instance gets the network's channel of (its URDF robot name, part), in class order."""
    from wbp.seg import load_weights

    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    clamp, hammer = tool_model("clamp"), tool_model("hammer")
    heat = learned_heatmaps(rgb, {"left": clamp, "right": clamp, "h": hammer}, tiny_weights)
    assert set(heat) == {"left", "right", "h"}
    assert set(heat["h"]) == {p.name for p in hammer.parts}
    model, _, _ = load_weights(tiny_weights)
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        probs = torch.sigmoid(model(normalize_rgb(x)))[0].numpy()
    index = {c: k for k, c in enumerate(seg_classes())}
    for obj, m in (("left", clamp), ("right", clamp), ("h", hammer)):
        for part in m.parts:
            np.testing.assert_allclose(heat[obj][part.name], probs[1 + index[(m.name, part.name)]], atol=1e-6)
    channels = [heat["left"][p.name] for p in clamp.parts]
    assert not np.allclose(channels[0], channels[1])  # the mapping is not one channel for all


def test_learned_heatmaps_unknown_tool(tiny_weights):
    """An object the network has no classes for is refused with a message naming it and the known tools."""
    from wbp.io import load_object

    model = load_object(Path(__file__).parent / "data" / "articulated.urdf")
    with pytest.raises(
        ValueError,
        match=r"object 'thing' \(URDF robot 'fixture_tool'\).*no class for part.*tools boxcutter, clamp",
    ):
        learned_heatmaps(np.zeros((48, 64, 3), np.uint8), {"thing": model}, tiny_weights)


@pytest.fixture(scope="module")
def scene_without_heatmaps(tmp_path_factory):
    """A small synthetic scene folder (two tools, 160x120) with its heatmaps folder removed."""
    from wbp.apps.cli import main

    out = tmp_path_factory.mktemp("noheat")
    args = ["synth", "--out", str(out), "--scenes", "1", "--clutter", "none", "--tools", "2", "--seed", "3"]
    assert main([*args, "--width", "160", "--height", "120", "--device", "cpu"]) == 0
    folder = next(p for p in out.iterdir() if (p / "camera.json").exists())
    shutil.rmtree(folder / "heatmaps")
    return folder


def test_localize_uses_network_without_heatmaps(scene_without_heatmaps, tiny_weights, tmp_path, capsys):
    """`wbp localize` without heatmaps segments the RGB image; with no weights it stops with exit 2."""
    from wbp.apps.cli import main

    run = [
        "localize",
        str(scene_without_heatmaps),
        "--device",
        "cpu",
        "--particles",
        "20",
        "--iterations",
        "2",
    ]
    assert main([*run, "--out", str(tmp_path / "a"), "--seg-weights", str(tiny_weights)]) == 0
    err = capsys.readouterr().err
    assert "from the segmentation network (tiny.pt, cpu)" in err
    from wbp.io import read_scene

    names = {o.name for o in read_scene(scene_without_heatmaps).objects}
    assert set(json.loads((tmp_path / "a" / "estimate.json").read_text())) == names
    missing = tmp_path / "missing.pt"
    assert main([*run, "--out", str(tmp_path / "b"), "--seg-weights", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "no heatmaps for" in err and f"no segmentation weights at {missing}" in err


def test_fill_heatmaps_modes(scene_without_heatmaps, tiny_weights):
    """auto keeps an object's own heatmaps and fills the others; learned replaces every object's."""
    from wbp.apps.localize_cmd import fill_heatmaps
    from wbp.io import load_scene_models, read_scene

    scene = read_scene(scene_without_heatmaps)
    models = load_scene_models(scene)
    first, second = (o.name for o in scene.objects)
    own = {p.name: np.full((120, 160), 0.25, np.float32) for p in models[first].parts}
    scene.frame.heatmaps = {first: own}
    net = learned_heatmaps(scene.frame.rgb, models, tiny_weights)
    auto = fill_heatmaps(scene, models, "f", "auto", str(tiny_weights), "cpu", quiet=True).frame.heatmaps
    assert auto[first] is own
    for part, h in net[second].items():
        np.testing.assert_array_equal(auto[second][part], h)
    learned = fill_heatmaps(
        scene, models, "f", "learned", str(tiny_weights), "cpu", quiet=True
    ).frame.heatmaps
    for obj in (first, second):
        for part, h in net[obj].items():
            np.testing.assert_array_equal(learned[obj][part], h)
    assert scene.frame.heatmaps == {first: own}  # the input scene is not changed
    # A file that is no checkpoint (text, JSON, a torch file of something else): a SceneError naming it,
    # which `wbp localize` prints as one line (it was a pickle traceback).
    from wbp.types import SceneError

    bad = tiny_weights.parent / "camera.json"
    bad.write_text('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}')
    other = tiny_weights.parent / "other.pt"
    torch.save({"arch": "resnet"}, other)
    for path in (bad, other):
        with pytest.raises(SceneError, match=f"{path} is not a wbp DRN-D-22 checkpoint"):
            fill_heatmaps(scene, models, "f", "learned", str(path), "cpu", quiet=True)


def test_train_seg_budget_and_record(tmp_path):
    """A run whose budget one epoch exceeds stops after that epoch; its weights and record are saved."""
    from wbp.seg import TrainConfig, load_weights, train_seg

    cfg = TrainConfig(scenes=10, epochs=4, res=(64, 48), width_mult=0.125, batch=4, max_minutes=1e-4)
    record = train_seg(cfg, tmp_path / "w.pt", command="test", progress=False)
    assert record["epochs"] == 1 and record["epochs_asked"] == 4 and len(record["history"]) == 1
    assert record["scenes"]["train"] + record["scenes"]["val"] <= 10 and record["frame_res"] == [96, 72]
    assert record["scene_stream"] == "train-seg" and record["history"][0]["bce_weight"] == cfg.bce_weight
    saved = json.loads((tmp_path / "w.json").read_text())
    assert saved["history"] == record["history"] and saved["command"] == "test"
    model, classes, frame = load_weights(tmp_path / "w.pt")
    assert frame == (96, 72) and len(classes) == len(seg_classes()) and model.width_mult == 0.125


def test_train_seg_needs_validation_scenes(tmp_path):
    """Fewer than 10 scenes leave none to validate on: train_seg refuses, before generating any, rather
    than record a validation IoU it never measured."""
    from wbp.seg import TrainConfig, train_seg

    with pytest.raises(ValueError, match=r"scenes must be an integer >= 10 \(one in ten validates\)"):
        train_seg(TrainConfig(scenes=9), tmp_path / "w.pt", progress=False)
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------------------
# Review findings: seeds, output paths, devices, arguments, checkpoints, interrupts
# ---------------------------------------------------------------------------------------------------------


def test_training_scenes_are_none_of_wbp_synths():
    """train-seg's scene seeds come from a stream of their own: none is the seed of a `wbp synth` scene of
    the same (or a nearby) base seed, so that `wbp synth --seed 0` holds no training image of `wbp train-seg
    --seed 0`. The old stream (records without scene_stream, the shipped weights) is still what it was."""
    from wbp.seg import split_seeds, train_scene_seed
    from wbp.synth import scene_seed

    train, val = split_seeds(300, 0)
    synth = {scene_seed(base, i) for base in range(3) for i in range(300)}
    assert not synth & (set(train) | set(val))
    assert len(set(train) | set(val)) == 300
    old_train, old_val = split_seeds(20, 0, "synth")
    assert old_train + old_val == [scene_seed(0, i) for i in range(20) if i % 10 != 9] + [
        scene_seed(0, 9),
        scene_seed(0, 19),
    ]
    assert train_scene_seed(0, 3) != scene_seed(0, 3)
    with pytest.raises(ValueError, match="unknown scene stream"):
        train_scene_seed(0, 1, "other")


def test_training_seeds_follow_the_record(tmp_path):
    """training_seeds reads the stream a record names, and the old one from a record without (the shipped
    weights': their seeds are `wbp synth --seed 0`'s scenes)."""
    from wbp.seg import split_seeds, training_seeds
    from wbp.synth import scene_seed

    weights = tmp_path / "w.pt"
    record = {"seed": 4, "scenes": {"generated": 20}}
    weights.with_suffix(".json").write_text(json.dumps(record))
    assert training_seeds(weights) == {scene_seed(4, i) for i in range(20)}
    weights.with_suffix(".json").write_text(json.dumps({**record, "scene_stream": "train-seg"}))
    os.utime(weights.with_suffix(".json"), ns=(1, 1))  # a rewrite the cache must see
    assert training_seeds(weights) == set(sum(split_seeds(20, 4), []))
    assert training_seeds(tmp_path / "none.pt") is None
    if WEIGHTS_PATH.with_suffix(".json").is_file():
        assert scene_seed(0, 3) in training_seeds()  # README: the shipped weights saw wbp synth --seed 0's


def test_localize_notes_a_training_scene(scene_without_heatmaps, tiny_weights, tmp_path, capsys):
    """`wbp localize --heatmaps learned` notes a scene whose synth.json seed is one the weights trained on
    (read from their record, old stream), and not once the record's stream is train-seg's."""
    from wbp.apps.cli import main

    weights = tmp_path / "old.pt"
    shutil.copy(tiny_weights, weights)
    # The fixture is scene 0 of `wbp synth --seed 3`: scene 0 of an old-stream `train-seg --seed 3`.
    weights.with_suffix(".json").write_text(json.dumps({"seed": 3, "scenes": {"generated": 10}}))
    run = [
        "localize",
        str(scene_without_heatmaps),
        "--device",
        "cpu",
        "--particles",
        "20",
        "--iterations",
        "1",
    ]
    run += ["--heatmaps", "learned", "--seg-weights", str(weights)]
    assert main([*run, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    meta = json.loads((scene_without_heatmaps / "synth.json").read_text())
    assert f"synth.json: seed {meta['seed']}" in err and "trained or validated on" in err
    record = {"seed": 3, "scenes": {"generated": 10}, "scene_stream": "train-seg"}
    weights.with_suffix(".json").write_text(json.dumps(record))
    os.utime(weights.with_suffix(".json"), ns=(2, 2))
    assert main([*run, "--out", str(tmp_path / "b")]) == 0
    assert "trained or validated on" not in capsys.readouterr().err


def test_learned_heat_notes_name_the_network_not_the_folder():
    """Notes on learned heatmaps name the network's weights, not the scene's heatmaps/ files (unused);
    an object with its own heatmaps keeps its file names, and a name that only starts alike is not taken."""
    from wbp.apps.localize_cmd import learned_heat_notes

    lines = [
        "heatmaps/hammer: no pixel above init_heat_threshold 0.5 (peak 0.2); its particles start around",
        "heatmaps/hammer/hammer_head.png: above init_heat_threshold 0.5 on 80 % of the image",
        "heatmaps/hammer2: no pixel above init_heat_threshold 0.5 (peak 0.1); its particles start around",
        "camera.json: principal point outside",
    ]
    out = learned_heat_notes(lines, ["hammer"], "w/mid.pt")
    assert out[0] == (
        "learned heatmaps of hammer (mid.pt): no pixel above init_heat_threshold 0.5 (peak 0.2); its "
        "particles start around"
    )
    assert out[1].startswith("learned heatmaps of hammer/hammer_head (mid.pt): above init_heat_threshold")
    assert out[2:] == lines[2:]
    assert "seg_weights.pt" in learned_heat_notes(lines, ["hammer"], None)[0]


def test_train_seg_refuses_a_json_out_and_the_shipped_weights(tmp_path, capsys):
    """--out a.json would be replaced by its own record (a.json): refused with one line, before any scene;
    so is --out on the shipped weights. save_weights refuses a .json path too."""
    from wbp.apps.cli import main

    base = ["train-seg", "--scenes", "10", "--epochs", "1", "--res", "32x24"]
    for out in (tmp_path / "a.json", tmp_path / "m.pt.json", WEIGHTS_PATH):
        assert main([*base, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(out) in err, err
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="cannot be a .json file"):
        save_weights(DRNSeg(19, 0.125), tmp_path / "w.json", {"frame_res": [64, 48]})


@pytest.fixture
def no_scenes(monkeypatch):
    """make_scenes fails the test if called: what is checked up front must fail before any scene."""

    def fail(*args, **kwargs):
        raise AssertionError("scenes were generated before the check")

    monkeypatch.setattr("wbp.seg.make_scenes", fail)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--device", "mps"], "--device mps: torch sees no MPS device"),
        (["--device", "gpu"], "--device 'gpu': not a torch device"),
        (["--device", "CUDA"], "--device 'CUDA': not a torch device"),
        (["--device", "meta"], "--device meta: wbp trains on cpu"),
        (["--synth-device", "bogus"], "--synth-device 'bogus' is not available"),
        (["--lr", "-1"], "--lr must be a finite number > 0, got -1.0"),
        (["--lr", "0"], "--lr must be a finite number > 0"),
        (["--frame-scale", "nan"], "--frame-scale must be a finite number >= 1"),
        (["--width-mult", "nan"], "--width-mult must be a finite number > 0"),
        (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
        (["--threads", "-3"], "--threads must be an integer >= 0"),
        (["--workers", "-2"], "--workers must be an integer >= 0"),
        (["--max-minutes", "-1"], "--max-minutes must be a finite number >= 0"),
        (["--res", "4000x3000"], "frames of 6000x4500 px exceed the 4096 px"),
    ],
)
def test_train_seg_checks_arguments_before_any_scene(extra, message, no_scenes, tmp_path, capsys):
    """Bad devices and arguments stop train-seg with one line (exit 2) before it generates any scene, instead
    of a traceback after them or a silent fall-back."""
    from wbp.apps.cli import main

    args = ["train-seg", "--scenes", "10", "--epochs", "1", "--res", "32x24", "--out", str(tmp_path / "w.pt")]
    assert main([*args, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not list(tmp_path.iterdir())


def test_train_seg_without_a_gpu_says_so(no_scenes, tmp_path, capsys):
    """--synth-device cuda on a machine without one says that Warp sees no CUDA device (it was a Warp
    traceback after the scenes)."""
    import warp as wp

    from wbp.apps.cli import main

    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA device")
    args = ["train-seg", "--scenes", "10", "--out", str(tmp_path / "w.pt"), "--synth-device", "cuda"]
    assert main(args) == 2
    assert "Warp sees no CUDA device" in capsys.readouterr().err


def test_train_seg_sets_threads_on_any_cpu_name(tmp_path, monkeypatch):
    """--device cpu:0 is the CPU too: the thread count is set (it was skipped for any name but "cpu")."""
    import wbp.seg
    from wbp.seg import TrainConfig, train_seg

    threads = []

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(wbp.seg.torch, "set_num_threads", threads.append)
    monkeypatch.setattr(wbp.seg, "make_scenes", stop)
    with pytest.raises(Stop):
        train_seg(TrainConfig(scenes=10, device="cpu:0", threads=1), tmp_path / "w.pt", progress=False)
    assert threads == [1]


def test_make_scenes_skips_only_layout_failures():
    """A scene that fails for another reason than its layout (an unknown Warp device) raises that error; it
    was taken for a failed layout ("no scene of the 1 seeds could be laid out")."""
    with pytest.raises(ValueError, match="Invalid device identifier"):
        make_scenes([3], 64, 48, "bogus", progress=False)


def test_train_seg_checks_out_before_any_scene(no_scenes, tmp_path):
    """An --out that cannot be written fails before the scenes are made, naming the path."""
    from wbp.seg import TrainConfig, train_seg

    (tmp_path / "file").write_text("")
    with pytest.raises(OSError) as e:
        train_seg(TrainConfig(scenes=10), tmp_path / "file" / "w.pt", progress=False)
    assert "file" in str(e.value.filename)


def test_save_weights_write_error_is_an_oserror(tmp_path, monkeypatch):
    """torch.save's RuntimeError on a full or read-only disk becomes an OSError naming the weights file (the
    CLI prints it as one line), and no temporary file stays."""
    import wbp.seg

    def full(obj, f, *args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64 vs 0")

    monkeypatch.setattr(wbp.seg.torch, "save", full)
    with pytest.raises(OSError, match="cannot write the weights") as e:
        save_weights(DRNSeg(19, 0.125), tmp_path / "w.pt", {"frame_res": [64, 48]})
    assert e.value.filename == str(tmp_path / "w.pt")
    assert not list(tmp_path.iterdir())


def test_train_seg_says_which_scenes_it_left_out(tmp_path, monkeypatch, capsys):
    """Scenes whose layout fails are left out with a line on stderr and a count in the record."""
    import wbp.seg
    from wbp.seg import TrainConfig, split_seeds, train_seg

    train_seeds, _ = split_seeds(10, 0)
    real = wbp.seg._scene_sample
    monkeypatch.setattr(wbp.seg, "_scene_sample", lambda a: None if a[0] in train_seeds[:3] else real(a))
    cfg = TrainConfig(scenes=10, epochs=1, res=(32, 24), width_mult=0.125, batch=4)
    record = train_seg(cfg, tmp_path / "w.pt", progress=False)
    assert "3 of 10 scenes could not be laid out at 48x36" in capsys.readouterr().err
    assert record["scenes"] == {"generated": 10, "train": 6, "val": 1, "skipped": 3}


def test_interrupted_train_seg_records_the_epoch_it_kept(tmp_path, monkeypatch, capsys):
    """Ctrl-C in epoch 2 of 3 keeps epoch 1's weights, and the record says 1 epoch (it said 3), and so does
    the message."""
    import wbp.seg
    from wbp.seg import TrainConfig, train_seg

    calls = []
    real = wbp.seg.evaluate

    def evaluate(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(wbp.seg, "evaluate", evaluate)
    cfg = TrainConfig(scenes=10, epochs=3, res=(32, 24), width_mult=0.125, batch=4)
    with pytest.raises(KeyboardInterrupt):
        train_seg(cfg, tmp_path / "w.pt", progress=False)
    record = json.loads((tmp_path / "w.json").read_text())
    assert record["epochs"] == 1 and record["epochs_planned"] == 3 and len(record["history"]) == 1
    assert f"{tmp_path / 'w.pt'} holds epoch 1's weights" in capsys.readouterr().err


def _edited_checkpoint(src: Path, dst: Path, edit) -> Path:
    payload = torch.load(src, weights_only=True)
    edit(payload)
    torch.save(payload, dst)
    return dst


@pytest.mark.parametrize(
    "name, edit, message",
    [
        ("wrongwidth", lambda p: p.update(width_mult=0.25), "its tensors do not fit its header"),
        ("fewclasses", lambda p: p.update(classes=p["classes"][:-2]), "its tensors do not fit its header"),
        ("nores", lambda p: p.pop("frame_res"), "frame_res must be"),
        ("zerores", lambda p: p.update(frame_res=[0, 0]), "frame_res must be"),
        ("nokey", lambda p: p["state_dict"].pop("head.bias"), "its tensors do not fit its header"),
        ("badclasses", lambda p: p.update(classes=["background", "hammer"]), "classes are 'background'"),
    ],
)
def test_checkpoint_not_matching_its_header(tiny_weights, tmp_path, name, edit, message):
    """A checkpoint whose tensors or fields do not match its header gives a one-line SceneError naming the
    file in localize's fill_heatmaps (it was a RuntimeError, KeyError or interpolate error traceback)."""
    from wbp.apps.localize_cmd import fill_heatmaps
    from wbp.seg import WeightsError, load_weights
    from wbp.types import Frame, Scene, SceneError, SceneObject, WbpError

    path = _edited_checkpoint(tiny_weights, tmp_path / f"{name}.pt", edit)
    with pytest.raises(WeightsError, match=re.escape(str(path)) + ".*" + re.escape(message)) as e:
        load_weights(path)
    assert isinstance(e.value, WbpError) and isinstance(e.value, ValueError)
    assert "\n" not in str(e.value)
    hammer = tool_model("hammer")
    frame = Frame(rgb=np.zeros((48, 64, 3), np.uint8), depth=np.ones((48, 64), np.float32), K=np.eye(3))
    scene = Scene(frame=frame, objects=[SceneObject("hammer", "x.urdf")])
    with pytest.raises(SceneError, match=re.escape(str(path))):
        fill_heatmaps(scene, {"hammer": hammer}, "f", "learned", str(path), "cpu", quiet=True)


def test_load_weights_reads_a_replaced_file_again(tmp_path):
    """The cache is keyed on the file's modification time and size too: weights replaced in place (a new
    training run) are read again, not served from the cache."""
    from wbp.seg import load_weights

    path = tmp_path / "w.pt"
    torch.manual_seed(1)
    save_weights(DRNSeg(19, 0.125).eval(), path, {"frame_res": [64, 48]})
    os.utime(path, ns=(10**9, 10**9))
    first = load_weights(path)[0].head.weight.detach().clone()
    assert load_weights(path)[0].head.weight.data_ptr() == load_weights(path)[0].head.weight.data_ptr()
    model = DRNSeg(19, 0.125).eval()
    with torch.no_grad():
        model.head.weight.fill_(0.5)
    save_weights(model, path, {"frame_res": [64, 48]})
    os.utime(path, ns=(2 * 10**9, 2 * 10**9))
    again = load_weights(path)[0].head.weight
    assert not torch.equal(first, again) and float(again.detach().abs().max() - 0.5) < 1e-3


def test_bench_seg_checks_overlap_in_the_records_stream(tiny_weights, tmp_path, monkeypatch):
    """bench_seg refuses test seeds the weights trained on, in the stream their record names: an old record
    (no scene_stream) of base seed 1000 holds bench_seg's default test seeds; a train-seg one does not."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "wbp_test_bench_seg", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_seg.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    weights = tmp_path / "w.pt"
    shutil.copy(tiny_weights, weights)
    weights.with_suffix(".json").write_text(json.dumps({"seed": 1000, "scenes": {"generated": 20}}))
    with pytest.raises(SystemExit, match="test seeds were training or validation scenes"):
        bench.main(["--weights", str(weights), "--scenes", "2", "--out", str(tmp_path / "r")])
    record = {"seed": 1000, "scenes": {"generated": 20}, "scene_stream": "train-seg"}
    weights.with_suffix(".json").write_text(json.dumps(record))
    os.utime(weights.with_suffix(".json"), ns=(3, 3))

    def stop(*args, **kwargs):
        raise SystemExit("past the overlap check")

    monkeypatch.setattr(bench, "make_scenes", stop)
    with pytest.raises(SystemExit, match="past the overlap check"):
        bench.main(["--weights", str(weights), "--scenes", "2", "--out", str(tmp_path / "r")])
