"""Learned part heatmaps: a DRN-D-22-style dilated residual network, trained on synthetic scenes.

The network (``DRNSeg``) follows DRN-D-22 (Yu, Koltun and Funkhouser, "Dilated Residual Networks"): a
7x7 stem and plain convolutions in the first stages (no max-pooling), residual basic blocks in stages 3-6,
output stride 8 with dilations 2 and 4 in stages 5 and 6 instead of further striding, and two plain
dilated convolutions (dilations 2, 1) at the end that remove gridding artefacts. A 1x1 convolution gives
one logit per class and bilinear upsampling brings them to the input resolution. ``width_mult`` scales every
channel count, so that a small model trains on a CPU. Classes are ``background`` followed by every part of
every tool in ``wbp.assets.TOOLS`` (``seg_classes()``); each channel goes through its own sigmoid, so every
part gets a heatmap in [0, 1] (the parts are not forced to compete).

Training data is generated on the fly with ``wbp.synth`` (half the scenes cluttered), targets are the
visible masks, and augmentation (crop / zoom, rotation, flips, colour jitter) runs as batched torch ops.
The loss is the soft Jaccard loss over the part channels plus a binary cross-entropy term that is strong
for the first epochs (warm-up) and weak afterwards, so the per-epoch loss of the record (``history``, which
holds each epoch's ``bce_weight``) drops where the warm-up ends without the network having learnt anything:
compare epochs on the same side of it. ``segment`` runs a trained model on an RGB image.

The training scenes draw their seeds from a stream of their own (``train_scene_seed``), apart from the
scenes of ``wbp synth`` (``wbp.synth.scene_seed``), so that a ``wbp synth`` data set does not hold training
images; the training record names the stream (``scene_stream``). Weights trained before (their record has
no ``scene_stream``, like the shipped ones) used ``wbp synth``'s: scene i of ``wbp train-seg --seed S`` was
scene i of ``wbp synth --seed S`` where their clutter and tool counts agree (``training_seeds`` reads
either).
"""

from __future__ import annotations

import dataclasses
import datetime
import errno
import functools
import json
import math
import multiprocessing
import numbers
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from .assets import TOOLS
from .io import output_file, write_text_atomic
from .model import ObjectModel
from .types import ConfigError, WbpError

DRN_D_22_CHANNELS = (16, 32, 64, 128, 256, 512, 512, 512)
"""Output channels of the eight DRN-D-22 stages at ``width_mult = 1``."""

DRN_D_22_LAYERS = (1, 1, 2, 2, 2, 2, 1, 1)
"""Convolutions (stages 1, 2, 7, 8) or basic blocks (stages 3-6) per DRN-D-22 stage."""

BACKGROUND = "background"
"""Name of class 0."""

WEIGHTS_PATH = Path(__file__).resolve().parent / "assets" / "seg_weights.pt"
"""The shipped weights (a small CPU-trained model); its training record lies next to it (``.json``)."""

TRAIN_SCENE_STREAM = "train-seg"
"""``scene_stream`` of the records ``train_seg`` writes: scene i of base seed S has seed
``train_scene_seed(S, i)``."""
SYNTH_SCENE_STREAM = "synth"
"""``scene_stream`` of a record without one (weights trained before the streams were separated, such as the
shipped ones): scene i of base seed S had ``wbp.synth.scene_seed(S, i)``, that of ``wbp synth``'s scene i."""
_TRAIN_STREAM_TAG = 0x7365_6731
"""Third SeedSequence word of the training scenes' seeds (non-zero: SeedSequence pads a short entropy with
zeros, so ``[seed, index, 0]`` would be ``wbp synth``'s ``[seed, index]``)."""

_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


@functools.cache
def _class_tuple() -> tuple[tuple[str, str], ...]:
    from .synth import tool_model

    return tuple((tool, part.name) for tool in TOOLS for part in tool_model(tool).parts)


def seg_classes() -> list[tuple[str, str]]:
    """The network's part classes in channel order 1..P: ``(tool, part)`` for every tool in ``TOOLS`` order
    and its parts in URDF order (channel 0 is ``BACKGROUND``)."""
    return list(_class_tuple())


# ---------------------------------------------------------------------------------------------------------
# Network
# ---------------------------------------------------------------------------------------------------------


def _conv_bn_relu(c_in: int, c_out: int, k: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """Residual basic block (two 3x3 convolutions); a 1x1 projection where the shape changes."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block to ``x`` (N, C_in, H, W)."""
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)), inplace=True)


OUTPUT_STRIDE = 8
"""Input pixels per feature cell of ``DRNSeg`` (strides 2 in stages 2, 3 and 4)."""


class WeightsError(WbpError, ValueError):
    """A segmentation weights file is not a usable wbp checkpoint; the message names the file."""


class DRNSeg(nn.Module):
    """DRN-D-22 segmentation network: logits (N, n_classes, H, W) at the input resolution."""

    def __init__(self, n_classes: int, width_mult: float = 1.0) -> None:
        """Build the network.

        Args:
            n_classes: Output channels (background + parts).
            width_mult: Multiplier of every DRN-D-22 channel count (at least 4 channels per stage).
        """
        super().__init__()
        self.n_classes = n_classes
        self.width_mult = float(width_mult)
        c = [max(4, int(round(ch * width_mult))) for ch in DRN_D_22_CHANNELS]
        n = DRN_D_22_LAYERS
        # Stages 1-2: plain convolutions; stage 2 strides to 1/2.
        self.stem = _conv_bn_relu(3, c[0], 7)
        stages: list[nn.Module] = [
            nn.Sequential(*[_conv_bn_relu(c[0], c[0], 3) for _ in range(n[0])]),
            nn.Sequential(
                *[_conv_bn_relu(c[0] if i == 0 else c[1], c[1], 3, 2 if i == 0 else 1) for i in range(n[1])]
            ),
        ]
        # Stages 3-6: residual blocks; strides to 1/4 and 1/8, then dilations 2 and 4 keep stride 8.
        c_prev = c[1]
        for s, (stride, dil) in zip(range(2, 6), ((2, 1), (2, 1), (1, 2), (1, 4)), strict=True):
            blocks = [BasicBlock(c_prev, c[s], stride, dil)] + [
                BasicBlock(c[s], c[s], 1, dil) for _ in range(n[s] - 1)
            ]
            stages.append(nn.Sequential(*blocks))
            c_prev = c[s]
        # Stages 7-8: plain dilated convolutions (2, then 1) without residuals, to undo gridding.
        stages.append(
            nn.Sequential(*[_conv_bn_relu(c_prev if i == 0 else c[6], c[6], 3, 1, 2) for i in range(n[6])])
        )
        stages.append(
            nn.Sequential(*[_conv_bn_relu(c[6] if i == 0 else c[7], c[7], 3, 1, 1) for i in range(n[7])])
        )
        self.stages = nn.ModuleList(stages)
        self.head = nn.Conv2d(c[7], n_classes, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d) and m is not self.head:
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Start from "almost nothing is a part", as the data says, so the first steps do not flood the image.
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.constant_(self.head.bias, -3.0)
        with torch.no_grad():
            self.head.bias[0] = 3.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (N, n_classes, H, W) of a normalised image batch ``x`` (N, 3, H, W).

        An input whose sides are not multiples of the output stride (8) is padded at the bottom and right
        (edge pixels repeated) and the logits cropped back: upsampled by exactly 8, feature j lies at the
        same pixels at every input size, as in training (sides of multiples of 8). Upsampled straight to a
        size such as 180 rows (23 feature rows stretched over 180), the rows drifted by up to 4 px, 2 px on
        average, from where training put them.
        """
        h, w = x.shape[-2:]
        ph, pw = -h % OUTPUT_STRIDE, -w % OUTPUT_STRIDE
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        y = self.stem(x)
        for stage in self.stages:
            y = stage(y)
        logits = F.interpolate(self.head(y), size=(h + ph, w + pw), mode="bilinear", align_corners=False)
        return logits[..., :h, :w]


def normalize_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """Network input from RGB in [0, 1] (N, 3, H, W): subtract the ImageNet mean and divide by its std."""
    mean = torch.tensor(_MEAN, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    std = torch.tensor(_STD, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    return (rgb - mean) / std


# ---------------------------------------------------------------------------------------------------------
# Loss and metric
# ---------------------------------------------------------------------------------------------------------


def soft_jaccard_loss(probs: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Soft Jaccard (IoU) loss, averaged over the classes present in the batch.

    Per class c, over the batch and all pixels: ``1 - sum(p*y) / (sum(p + y - p*y) + eps)``.

    Args:
        probs: Probabilities (N, C, H, W) in [0, 1].
        target: Binary targets (N, C, H, W).
        eps: Keeps the ratio finite.

    Returns:
        The mean loss over the classes with any target pixel (a scalar); 0 if no class is present.
    """
    dims = (0, 2, 3)
    inter = (probs * target).sum(dims)
    union = (probs + target - probs * target).sum(dims)
    loss = 1.0 - inter / (union + eps)
    present = target.sum(dims) > 0
    if not bool(present.any()):
        return probs.sum() * 0.0
    return loss[present].mean()


def seg_loss(logits: torch.Tensor, target: torch.Tensor, bce_weight: float = 0.0) -> torch.Tensor:
    """Training loss: soft Jaccard over the part channels (1..) plus ``bce_weight`` x BCE over all channels.

    Args:
        logits: Network output (N, C, H, W); channel 0 is the background.
        target: Binary targets (N, C, H, W).
        bce_weight: Weight of the binary cross-entropy term (0 turns it off).

    Returns:
        The scalar loss.
    """
    loss = soft_jaccard_loss(torch.sigmoid(logits[:, 1:]), target[:, 1:])
    if bce_weight > 0:
        loss = loss + bce_weight * F.binary_cross_entropy_with_logits(logits, target)
    return loss


def iou_counts(
    probs: torch.Tensor, target: torch.Tensor, threshold: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Per-class intersection and union pixel counts of thresholded predictions, summed over the batch.

    Args:
        probs: Probabilities (N, C, H, W).
        target: Binary targets (N, C, H, W).
        threshold: A pixel belongs to a class where its probability is above this.

    Returns:
        ``(intersection, union)``, each (C,) int64; accumulate them over a data set, then divide.
    """
    pred = probs > threshold
    gt = target > 0.5
    inter = (pred & gt).sum((0, 2, 3)).cpu().numpy().astype(np.int64)
    union = (pred | gt).sum((0, 2, 3)).cpu().numpy().astype(np.int64)
    return inter, union


# ---------------------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SegData:
    """Synthetic frames and targets held in memory (uint8 to keep it small)."""

    rgb: torch.Tensor
    """Images (N, 3, H, W) uint8."""
    target: torch.Tensor
    """Targets (N, C, H, W) uint8 in {0, 1}: channel 0 background, then ``seg_classes()``."""
    seeds: list[int]
    """Scene seed of each frame."""

    def subset(self, seeds: set[int]) -> SegData:
        """The frames whose seed is in ``seeds``, in this order."""
        idx = [i for i, s in enumerate(self.seeds) if s in seeds]
        return SegData(self.rgb[idx], self.target[idx], [self.seeds[i] for i in idx])


def scene_targets(visible_masks: dict[str, dict[str, np.ndarray]], shape: tuple[int, int]) -> np.ndarray:
    """Target stack (C, H, W) uint8 of a synthetic scene's visible masks: background, then every class.

    Args:
        visible_masks: ``SynthResult.visible_masks`` (object -> part -> (H, W) bool).
        shape: (H, W) of the frame.

    Returns:
        Channel 0 is 1 where no part is seen; channel 1 + k is class k of ``seg_classes()``.
    """
    classes = seg_classes()
    out = np.zeros((1 + len(classes), *shape), np.uint8)
    for k, (obj, part) in enumerate(classes):
        mask = visible_masks.get(obj, {}).get(part)
        if mask is not None:
            out[1 + k] = mask
    out[0] = out[1:].max(axis=0) == 0
    return out


def scene_clutter(seed: int) -> str:
    """Clutter level ``make_scenes`` gives the scene of ``seed``: "none" for even seeds, "high" for odd."""
    return ("none", "high")[int(seed) % 2]


def scene_tools(seed: int) -> int:
    """Number of tools (2-8) ``make_scenes`` gives the scene of ``seed``."""
    return int(np.random.default_rng([int(seed), 7]).integers(2, 9))


def _scene_sample(args: tuple[int, int, int, str]) -> tuple[int, np.ndarray, np.ndarray] | None:
    """One frame: ``(seed, rgb (3, H, W) uint8, targets (C, H, W) bool)``; None if its layout fails."""
    from .synth import LayoutError, SynthConfig, generate_scene

    s, width, height, synth_device = args
    cfg = SynthConfig(width=width, height=height, clutter=scene_clutter(s), n_tools=scene_tools(s))
    try:
        res = generate_scene(int(s), cfg, synth_device)
    except LayoutError:  # only that: a bad device or setting is no scene to skip
        return None
    return int(s), res.scene.frame.rgb.transpose(2, 0, 1), scene_targets(res.visible_masks, (height, width))


def _init_scene_worker() -> None:
    """Pool initialiser: quiet Warp, one torch thread (the workers render, they do not train)."""
    from . import quiet_warp

    quiet_warp()
    torch.set_num_threads(1)


def make_scenes(
    seeds: list[int],
    width: int,
    height: int,
    synth_device: str = "cpu",
    progress: bool = True,
    workers: int = 0,
) -> SegData:
    """Generate synthetic frames (uncluttered or cluttered by ``scene_clutter``, 2-8 tools) and their targets.

    Args:
        seeds: Scene seeds; seed s draws its clutter level and tool count from s itself.
        width: Frame width [px] (the camera's K scales with it).
        height: Frame height [px].
        synth_device: Warp device to render on.
        progress: Show a tqdm bar.
        workers: Processes generating scenes (spawned, each with its own Warp runtime); 0 or 1 generates
            in this process. The frames do not depend on it.

    Returns:
        The frames, in seed order; a seed whose layout fails is skipped.

    Raises:
        ConfigError: No seed's scene could be laid out at this size.
    """
    jobs = [(int(s), width, height, synth_device) for s in seeds]
    bar = dict(total=len(jobs), desc="seg scenes", unit="scene", disable=not progress, file=sys.stderr)
    if workers > 1 and len(jobs) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_scene_worker) as pool:
            samples = list(tqdm(pool.imap(_scene_sample, jobs, chunksize=8), **bar))
    else:
        samples = [_scene_sample(j) for j in tqdm(jobs, **bar)]
    samples = [x for x in samples if x is not None]
    if not samples:
        raise ConfigError(f"no scene of the {len(jobs)} seeds could be laid out at {width}x{height}")
    return SegData(
        torch.from_numpy(np.stack([x[1] for x in samples])),
        torch.from_numpy(np.stack([x[2] for x in samples])),
        [x[0] for x in samples],
    )


def augment(
    rgb: torch.Tensor,
    target: torch.Tensor,
    out_size: tuple[int, int],
    generator: torch.Generator,
    zoom: tuple[float, float] = (0.75, 1.33),
    max_angle: float = 30.0,
    jitter: float = 0.2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random crop / zoom, rotation and flips (one affine warp per sample) and colour jitter.

    Args:
        rgb: Images (N, 3, H, W) in [0, 1], float.
        target: Targets (N, C, H, W) in {0, 1}, float; channel 0 (background) is rebuilt after the warp.
        out_size: (height, width) of the crops.
        generator: Random source (on the CPU).
        zoom: Range of the input pixels per output pixel (log-uniform).
        max_angle: Largest rotation [deg].
        jitter: Strength of the brightness, contrast, saturation and per-channel gain changes.

    Returns:
        ``(rgb, target)`` of shape (N, 3, h, w) and (N, C, h, w).
    """
    n, _, hi, wi = rgb.shape
    ho, wo = out_size
    dev = rgb.device

    def u(lo: float, hi_: float) -> torch.Tensor:
        return lo + (hi_ - lo) * torch.rand(n, generator=generator)

    z = torch.exp(u(math.log(zoom[0]), math.log(zoom[1])))
    a = torch.deg2rad(u(-max_angle, max_angle))
    fx = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)
    fy = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)
    # Pixel-space map from output offsets (around the crop centre) to input offsets: zoom * rotate * flip.
    m = torch.zeros(n, 2, 2)
    m[:, 0, 0] = z * torch.cos(a) * fx
    m[:, 0, 1] = -z * torch.sin(a) * fy
    m[:, 1, 0] = z * torch.sin(a) * fx
    m[:, 1, 1] = z * torch.cos(a) * fy
    # Crop centre: anywhere that keeps the (unrotated) crop inside the frame where it fits.
    tx = (wi - z * wo).clamp(min=0) / 2 * u(-1.0, 1.0)
    ty = (hi - z * ho).clamp(min=0) / 2 * u(-1.0, 1.0)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, :2] = m[:, 0] * torch.tensor([wo / wi, ho / wi])
    theta[:, 1, :2] = m[:, 1] * torch.tensor([wo / hi, ho / hi])
    theta[:, 0, 2] = tx * 2 / wi
    theta[:, 1, 2] = ty * 2 / hi
    grid = F.affine_grid(theta.to(dev), [n, 3, ho, wo], align_corners=False)
    rgb_out = F.grid_sample(rgb, grid, mode="bilinear", padding_mode="border", align_corners=False)
    tgt = F.grid_sample(target[:, 1:], grid, mode="nearest", padding_mode="zeros", align_corners=False)
    bg = (tgt.amax(1, keepdim=True) < 0.5).to(tgt.dtype)
    tgt = torch.cat([bg, tgt], 1)

    # Colour jitter: brightness, contrast, saturation, per-channel gain (white balance).
    def v(shape: tuple[int, ...]) -> torch.Tensor:
        return (1.0 + jitter * (2 * torch.rand(shape, generator=generator) - 1)).to(dev)

    rgb_out = rgb_out * v((n, 1, 1, 1)) * v((n, 3, 1, 1))
    mean = rgb_out.mean((1, 2, 3), keepdim=True)
    rgb_out = (rgb_out - mean) * v((n, 1, 1, 1)) + mean
    grey = rgb_out.mean(1, keepdim=True)
    rgb_out = (rgb_out - grey) * v((n, 1, 1, 1)) + grey
    return rgb_out.clamp(0.0, 1.0), tgt


# ---------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainConfig:
    """Settings of ``train_seg``."""

    scenes: int = 300
    """Synthetic scenes generated (90 % train, 10 % validation, split by seed)."""
    epochs: int = 10
    """Passes over the training scenes (each with fresh augmentation)."""
    res: tuple[int, int] = (160, 120)
    """(width, height) [px] of the training crops."""
    frame_scale: float = 1.5
    """Frames are rendered at ``frame_scale * res``; segment() resizes images to that size too."""
    width_mult: float = 0.25
    """Channel multiplier of DRN-D-22."""
    batch: int = 8
    """Crops per optimiser step."""
    lr: float = 3e-3
    """Peak Adam learning rate (cosine decay to 1 % of it)."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    bce_weight: float = 1.0
    """BCE weight during the warm-up epochs."""
    bce_after: float = 0.1
    """BCE weight after the warm-up (keeps the background channel trained)."""
    warmup_epochs: int = 2
    """Epochs with the strong BCE term (the loss drops where they end: a change of weight, not of fit)."""
    seed: int = 0
    """Base seed: scene i has seed ``train_scene_seed(seed, i)`` (no ``wbp synth`` scene's); also seeds init
    and augmentation."""
    device: str = "cpu"
    """Torch device of the network."""
    synth_device: str = "cpu"
    """Warp device the scenes are rendered on."""
    threads: int = 2
    """torch.set_num_threads on the CPU."""
    workers: int = 0
    """Processes generating the scenes (0: this process)."""
    max_minutes: float = 0.0
    """Wall-clock budget [min] for the whole run (0: none): after every epoch the epoch count shrinks so that
    the run ends within it (no epoch starts that would end past it at the recent epochs' pace)."""

    def check(self, option=lambda field: field) -> None:
        """Refuse settings the run would fail on only after generating its scenes, or silently ignore.

        Args:
            option: Names a field in the messages (``wbp train-seg`` gives its options, ``--lr``).

        Raises:
            ConfigError: A count, rate or size is out of range (the first one found), or ``device`` is not
                a torch device here (``check_torch_device``).
            SceneError: ``synth_device`` is not a Warp device here (``wbp.synth.render_device``).
        """

        def bad(field: str, what: str) -> ConfigError:
            return ConfigError(f"{option(field)} must be {what}, got {getattr(self, field)!r}")

        def integer(v) -> bool:
            return isinstance(v, numbers.Integral) and not isinstance(v, bool)

        def real(v) -> bool:
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        if not integer(self.scenes) or self.scenes < 10:
            raise bad("scenes", "an integer >= 10 (one in ten validates)")
        for field, low in (("epochs", 1), ("batch", 1), ("seed", 0), ("threads", 0), ("workers", 0)):
            if not integer(getattr(self, field)) or getattr(self, field) < low:
                raise bad(field, f"an integer >= {low}")
        if not integer(self.warmup_epochs) or self.warmup_epochs < 0:
            raise bad("warmup_epochs", "an integer >= 0")
        for field in ("lr", "width_mult"):
            if not real(getattr(self, field)) or getattr(self, field) <= 0:
                raise bad(field, "a finite number > 0")
        for field in ("weight_decay", "bce_weight", "bce_after", "max_minutes"):
            if not real(getattr(self, field)) or getattr(self, field) < 0:
                raise bad(field, "a finite number >= 0")
        if not real(self.frame_scale) or self.frame_scale < 1.0:
            raise bad("frame_scale", "a finite number >= 1")
        res = tuple(self.res)
        if len(res) != 2 or not all(integer(v) and v >= 16 for v in res):
            raise bad("res", "(width, height), integers >= 16")
        from .synth import MAX_IMAGE_SIDE

        frame = _frame_size(res, self.frame_scale)
        if max(frame) > MAX_IMAGE_SIDE:
            raise ConfigError(
                f"{option('res')} x {option('frame_scale')}: frames of {frame[0]}x{frame[1]} px exceed the "
                f"{MAX_IMAGE_SIDE} px a side that scenes are rendered at"
            )
        check_torch_device(self.device, option("device"))
        from .synth import render_device

        render_device(self.synth_device, option("synth_device"))


def check_torch_device(name: str, option: str = "device") -> str:
    """``name`` as torch names the device, where torch has it here (cpu, cuda[:i], mps).

    Raises:
        ConfigError: Torch does not know the name, or has no such device here (no silent fall-back).
    """
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(f"{option} {name!r}: not a torch device (cpu, cuda, cuda:0, mps)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{option} {name}: torch sees no CUDA device")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{option} {name}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise ConfigError(f"{option} {name}: torch sees no MPS device")
    elif dev.type != "cpu" or (dev.index or 0) > 0:
        raise ConfigError(f"{option} {name}: wbp trains on cpu, cuda[:i] or mps")
    return str(dev)


def train_scene_seed(seed: int, index: int, stream: str = TRAIN_SCENE_STREAM) -> int:
    """Seed of training scene ``index`` of base seed ``seed`` in ``stream``.

    Args:
        seed: Base seed (``TrainConfig.seed``).
        index: Scene index.
        stream: ``TRAIN_SCENE_STREAM`` (what ``train_seg`` uses) or ``SYNTH_SCENE_STREAM`` (records without
            a ``scene_stream``: ``wbp.synth.scene_seed``, the seeds of ``wbp synth``'s scenes).

    Raises:
        ValueError: An unknown stream.
    """
    if stream == SYNTH_SCENE_STREAM:
        from .synth import scene_seed

        return scene_seed(seed, index)
    if stream != TRAIN_SCENE_STREAM:
        raise ValueError(
            f"unknown scene stream {stream!r} (known: {TRAIN_SCENE_STREAM}, {SYNTH_SCENE_STREAM})"
        )
    return int(np.random.SeedSequence([int(seed), int(index), _TRAIN_STREAM_TAG]).generate_state(1)[0])


def split_seeds(n_scenes: int, seed: int, stream: str = TRAIN_SCENE_STREAM) -> tuple[list[int], list[int]]:
    """Train and validation scene seeds: scene i with i % 10 == 9 validates, the others train.

    Args:
        n_scenes: Scenes generated.
        seed: Base seed.
        stream: The record's ``scene_stream`` (``record_scene_stream``); see ``train_scene_seed``.
    """
    seeds = [train_scene_seed(seed, i, stream) for i in range(n_scenes)]
    return [s for i, s in enumerate(seeds) if i % 10 != 9], [s for i, s in enumerate(seeds) if i % 10 == 9]


def record_scene_stream(record: Mapping) -> str:
    """The seed stream a training record's scenes came from: its ``scene_stream``, ``SYNTH_SCENE_STREAM``
    for a record written before there was one (the shipped weights')."""
    return str(record.get("scene_stream", SYNTH_SCENE_STREAM))


def training_seeds(weights: str | Path | None = None) -> frozenset[int] | None:
    """The seeds of the scenes the weights were trained and validated on, from their training record.

    Args:
        weights: Weights file; None takes ``WEIGHTS_PATH``. The record lies next to it (suffix ``.json``).

    Returns:
        The train and validation seeds; None when there is no readable record to tell.
    """
    record = Path(weights) if weights is not None else WEIGHTS_PATH
    record = record.with_suffix(".json")
    try:
        st = record.stat()
    except OSError:
        return None
    return _training_seeds(str(record), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _training_seeds(record: str, mtime_ns: int, size: int) -> frozenset[int] | None:
    try:
        data = json.loads(Path(record).read_text())
        n, seed = int(data["scenes"]["generated"]), int(data["seed"])
        train, val = split_seeds(n, seed, record_scene_stream(data))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return frozenset(train) | frozenset(val)


def _frame_size(res: tuple[int, int], frame_scale: float) -> tuple[int, int]:
    return int(round(res[0] * frame_scale)), int(round(res[1] * frame_scale))


@torch.no_grad()
def evaluate(model: DRNSeg, data: SegData, device: str, batch: int = 8) -> dict:
    """Per-class and mean IoU (threshold 0.5) of the model on whole frames.

    Args:
        model: The network.
        data: Frames and targets.
        device: Torch device of the model.
        batch: Frames per forward pass.

    Returns:
        ``{"per_class": {"tool/part": iou}, "mean_iou": float, "background_iou": float}``; the mean runs
        over the part classes present in ``data`` (a class never seen is left out).
    """
    model.eval()
    inter = np.zeros(model.n_classes, np.int64)
    union = np.zeros(model.n_classes, np.int64)
    present = np.zeros(model.n_classes, bool)
    for i in range(0, len(data.seeds), batch):
        x = normalize_rgb(data.rgb[i : i + batch].to(device).float() / 255.0)
        y = data.target[i : i + batch].to(device).float()
        a, b = iou_counts(torch.sigmoid(model(x)), y)
        inter += a
        union += b
        present |= (y.sum((0, 2, 3)) > 0).cpu().numpy()
    iou = inter / np.maximum(union, 1)
    names = [f"{o}/{p}" for o, p in seg_classes()]
    per_class = {n: float(iou[1 + k]) for k, n in enumerate(names) if present[1 + k]}
    mean = float(np.mean(list(per_class.values()))) if per_class else 0.0
    return {"per_class": per_class, "mean_iou": mean, "background_iou": float(iou[0])}


def train_seg(cfg: TrainConfig, out: str | Path, command: str = "", progress: bool = True) -> dict:
    """Generate scenes, train the network, save weights (fp16 state dict) and a JSON training record.

    The weights and record are saved after every epoch, so a run cut short keeps its last finished epoch
    (the record's ``epochs``; ``epochs_planned`` is what the run was heading for).

    Args:
        cfg: Training settings.
        out: Weights file to write (``.pt``); the record goes next to it with suffix ``.json``.
        command: The command line, stored in the record.
        progress: Show tqdm bars and per-epoch lines on stderr.

    Returns:
        The training record (also written as JSON).

    Raises:
        ConfigError: A setting is out of range or names a device that is not here (``TrainConfig.check``),
            ``out`` does not end in ``.pt``, or no validation scene could be laid out.
        OSError: ``out`` or its record cannot be written (checked before the scenes are made).
        KeyboardInterrupt: Passed on, after saying on stderr which epoch's weights ``out`` holds.
    """
    cfg.check()
    if Path(out).suffix.lower() != ".pt":  # a .json one would be replaced by its own record
        raise ConfigError(
            f"{out}: the weights are written as a .pt file, their record to the .json beside it; give a name "
            "ending in .pt"
        )
    out = output_file(out, "the weights")
    replaced = out.exists()
    record_path = output_file(out.with_suffix(".json"), "the training record")
    if torch.device(cfg.device).type == "cpu":
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        # Denormal floats appear as the weights settle and slow CPU steps down several times over.
        torch.set_flush_denormal(True)
    if replaced:
        print(f"wbp train-seg: {out} exists: the first epoch replaces it", file=sys.stderr)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    start = time.perf_counter()
    fw, fh = _frame_size(cfg.res, cfg.frame_scale)
    train_seeds, val_seeds = split_seeds(cfg.scenes, cfg.seed)
    frames = make_scenes(train_seeds + val_seeds, fw, fh, cfg.synth_device, progress, cfg.workers)
    train, val = frames.subset(set(train_seeds)), frames.subset(set(val_seeds))
    skipped = cfg.scenes - len(frames.seeds)
    if skipped:
        print(
            f"wbp train-seg: {skipped} of {cfg.scenes} scenes could not be laid out at {fw}x{fh} and are "
            f"left out: training on {len(train.seeds)}, validating on {len(val.seeds)}",
            file=sys.stderr,
        )
    if not val.seeds or not train.seeds:
        raise ConfigError(
            f"no {'validation' if not val.seeds else 'training'} scene of the {cfg.scenes} could be laid out "
            f"at {fw}x{fh}: give a larger res"
        )
    synth_s = time.perf_counter() - start
    n_classes = 1 + len(seg_classes())
    model = DRNSeg(n_classes, cfg.width_mult).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, len(train.seeds) // cfg.batch)
    epochs = cfg.epochs
    budget_s = 60.0 * cfg.max_minutes
    history: list[dict] = []
    record: dict = {}
    step_count = 0
    epoch = 0
    saved = 0
    try:
        while epoch < epochs:
            epoch_start = time.perf_counter()
            model.train()
            bce = cfg.bce_weight if epoch < cfg.warmup_epochs else cfg.bce_after
            perm = torch.randperm(len(train.seeds), generator=gen)
            bar = tqdm(
                range(steps_per_epoch),
                desc=f"epoch {epoch + 1}/{epochs}",
                disable=not progress,
                file=sys.stderr,
            )
            losses = []
            for step in bar:
                for group in opt.param_groups:
                    group["lr"] = one_cycle_lr(cfg.lr, step_count / (steps_per_epoch * epochs))
                idx = perm[step * cfg.batch : (step + 1) * cfg.batch]
                rgb = train.rgb[idx].to(cfg.device).float() / 255.0
                tgt = train.target[idx].to(cfg.device).float()
                rgb, tgt = augment(rgb, tgt, (cfg.res[1], cfg.res[0]), gen)
                loss = seg_loss(model(normalize_rgb(rgb)), tgt, bce)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step_count += 1
                losses.append(float(loss.detach()))
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            metrics = evaluate(model, val, cfg.device)
            epoch += 1
            seconds = time.perf_counter() - epoch_start
            history.append(
                {
                    "epoch": epoch,
                    "loss": float(np.mean(losses)),
                    "bce_weight": bce,  # the loss holds bce_weight x BCE: it drops where the warm-up ends
                    "val_mean_iou": metrics["mean_iou"],
                    "seconds": seconds,
                }
            )
            if progress:
                print(
                    f"epoch {epoch}/{epochs}: loss {np.mean(losses):.4f} (BCE weight {bce:g})  "
                    f"val mean IoU {metrics['mean_iou']:.3f}  ({seconds:.0f} s)",
                    file=sys.stderr,
                )
            if budget_s > 0:
                # Fit the run to the budget from the epochs' cost so far (the slowest of the last three, as
                # the host may be shared); the learning-rate schedule follows the new length.
                slowest = max(h["seconds"] for h in history[-3:])
                fit = epoch + int(max(0.0, budget_s - (time.perf_counter() - start)) // slowest)
                if fit < epochs:
                    print(
                        f"wbp train-seg: {epochs} epochs do not fit {cfg.max_minutes:g} min: running {fit}",
                        file=sys.stderr,
                    )
                    epochs = max(fit, epoch)
            record = {
                "command": command,
                "seed": cfg.seed,
                "scene_stream": TRAIN_SCENE_STREAM,
                "scenes": {
                    "generated": cfg.scenes,
                    "train": len(train.seeds),
                    "val": len(val.seeds),
                    "skipped": skipped,
                },
                "train_res": list(cfg.res),
                "frame_res": [fw, fh],
                "width_mult": cfg.width_mult,
                "epochs": epoch,  # the epochs these weights had: fewer than planned when the run is cut short
                "epochs_planned": epochs,
                "epochs_asked": cfg.epochs,
                "device": cfg.device,
                "device_name": (
                    torch.cuda.get_device_name(cfg.device)
                    if torch.device(cfg.device).type == "cuda"
                    else torch.device(cfg.device).type
                ),
                "synth_s": synth_s,
                "train_s": time.perf_counter() - start - synth_s,
                "classes": [BACKGROUND] + [f"{o}/{p}" for o, p in seg_classes()],
                "val_per_class_iou": metrics["per_class"],
                "val_mean_iou": metrics["mean_iou"],
                "val_background_iou": metrics["background_iou"],
                "history": history,
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "config": {
                    k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()
                },
            }
            save_weights(model, out, record)  # after every epoch: a run cut short keeps its last epoch
            saved = epoch
    except KeyboardInterrupt:
        kept = (
            f"{out} holds epoch {saved}'s weights ({record_path.name} says so)"
            if saved
            else f"no epoch finished, {out} is {'as it was' if replaced else 'not written'}"
        )
        print(f"wbp train-seg: interrupted: {kept}", file=sys.stderr)
        raise
    return record


def one_cycle_lr(peak: float, progress: float, warmup: float = 0.1, final_div: float = 100.0) -> float:
    """Learning rate at ``progress`` in [0, 1]: linear warm-up to ``peak``, cosine decay to peak/final_div.

    Args:
        peak: Peak learning rate.
        progress: Fraction of the run's optimiser steps already taken.
        warmup: Fraction of the run spent warming up (from peak/25).
        final_div: The last rate is ``peak / final_div``.

    Returns:
        The learning rate.
    """
    progress = min(max(progress, 0.0), 1.0)
    if progress < warmup:
        return peak * (0.04 + 0.96 * progress / warmup)
    t = (progress - warmup) / (1.0 - warmup)
    low = peak / final_div
    return low + 0.5 * (peak - low) * (1.0 + math.cos(math.pi * t))


def save_weights(model: DRNSeg, path: str | Path, record: dict) -> None:
    """Write the fp16 state dict with the class list and architecture (``path``) and ``record`` (``.json``).

    Args:
        model: The trained network.
        path: Weights file (not a ``.json`` one: the record would replace it).
        record: Training record; needs ``frame_res`` (the image size ``segment`` resizes to).

    Raises:
        ValueError: ``path`` ends in ``.json``.
        OSError: A file cannot be written; the error holds its path.
    """
    path = Path(path)
    record_file = path.with_suffix(".json")
    if record_file == path:
        raise ValueError(
            f"{path}: the weights cannot be a .json file, their record {record_file.name} is one"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    payload = {
        "arch": "drn_d_22",
        "width_mult": model.width_mult,
        "classes": [BACKGROUND] + [f"{o}/{p}" for o, p in seg_classes()],
        "frame_res": list(record["frame_res"]),
        "state_dict": {k: v.cpu() for k, v in state.items()},
    }
    # Each file replaced whole: a run killed mid-save keeps the previous epoch's weights and record.
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(payload, tmp)
    except RuntimeError as e:  # torch's writer raises RuntimeError, not OSError, on a full or read-only disk
        tmp.unlink(missing_ok=True)
        raise OSError(errno.EIO, f"cannot write the weights ({str(e).splitlines()[0]})", str(path)) from e
    os.replace(tmp, path)
    write_text_atomic(record_file, json.dumps(record, indent=1))


# ---------------------------------------------------------------------------------------------------------
# Inference
# ---------------------------------------------------------------------------------------------------------


def load_weights(
    path: str | Path | None = None, device: str = "cpu"
) -> tuple[DRNSeg, list[tuple[str, str]], tuple[int, int]]:
    """Load a saved network (cached per path, device and the file's modification time and size, so that a
    file replaced by a new training run is read again).

    Args:
        path: Weights file; None takes the shipped ``WEIGHTS_PATH``.
        device: Torch device.

    Returns:
        ``(model in eval mode, part classes (tool, part) of channels 1.., frame (width, height))``.

    Raises:
        FileNotFoundError: No weights file.
        WeightsError: The file is not a wbp segmentation checkpoint, or its tensors do not fit its header
            (a ``ValueError``).
    """
    path = Path(path) if path is not None else WEIGHTS_PATH
    if not path.is_file():
        raise FileNotFoundError(f"no segmentation weights at {path} (train them with `wbp train-seg`)")
    st = path.stat()
    return _load_weights(str(path), st.st_mtime_ns, st.st_size, device)


@functools.lru_cache(maxsize=4)
def _load_weights(
    path: str, mtime_ns: int, size: int, device: str
) -> tuple[DRNSeg, list[tuple[str, str]], tuple[int, int]]:
    """``load_weights`` of one version of a file (the cache key holds its modification time and size)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises pickle, zip and runtime errors for a file that is no checkpoint
        raise WeightsError(f"{path} is not a wbp DRN-D-22 checkpoint ({type(e).__name__})") from e
    if not isinstance(payload, dict) or payload.get("arch") != "drn_d_22":
        raise WeightsError(f"{path} is not a wbp DRN-D-22 checkpoint")
    names, width_mult, frame = payload.get("classes"), payload.get("width_mult"), payload.get("frame_res")
    state = payload.get("state_dict")
    if (
        not isinstance(names, list)
        or len(names) < 2
        or names[0] != BACKGROUND
        or not all(isinstance(c, str) and c.count("/") == 1 for c in names[1:])
    ):
        raise WeightsError(f"{path}: a wbp checkpoint's classes are {BACKGROUND!r}, then 'tool/part' names")
    if isinstance(width_mult, bool) or not isinstance(width_mult, numbers.Real) or not width_mult > 0:
        raise WeightsError(f"{path}: width_mult must be a number > 0, got {width_mult!r}")
    if (
        not isinstance(frame, list | tuple)
        or len(frame) != 2
        or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 8 for v in frame)
    ):
        raise WeightsError(f"{path}: frame_res must be [width, height] in pixels (>= 8), got {frame!r}")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{path}: state_dict must map names to tensors")
    classes = [tuple(c.split("/", 1)) for c in names[1:]]
    model = DRNSeg(1 + len(classes), float(width_mult))
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except RuntimeError as e:  # missing or unexpected keys, or shapes another width or class count gives
        lines = str(e).splitlines()
        detail = (lines[1:2] or lines[:1] or ["load_state_dict failed"])[0].strip()
        detail = detail if len(detail) <= 160 else detail[:157] + "..."
        raise WeightsError(
            f"{path}: its tensors do not fit its header ({len(classes)} part classes, width_mult "
            f"{width_mult:g}): {detail}"
        ) from None
    model.to(device).eval()
    w, h = frame
    return model, classes, (int(w), int(h))


load_weights.cache_clear = _load_weights.cache_clear  # type: ignore[attr-defined]


@torch.no_grad()
def segment(
    rgb: np.ndarray,
    weights: str | Path | None = None,
    device: str = "cpu",
    size: tuple[int, int] | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """Part heatmaps of an RGB image.

    The image is resized to the frame size the network was trained at (objects then appear at the pixel
    scale it learnt; the tools' apparent size follows the camera's focal length and distance), and the
    heatmaps are resized back to the input resolution.

    Args:
        rgb: Image (H, W, 3) uint8.
        weights: Weights file; None takes the shipped weights.
        device: Torch device.
        size: (width, height) to run the network at; None takes the training frame size.

    Returns:
        ``heatmaps[object][part]``: (H, W) float32 in [0, 1] for every part of every tool the network knows.

    Raises:
        ValueError: ``rgb`` is not an (H, W, 3) uint8 image.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    model, classes, frame = load_weights(weights, device)
    h, w = rgb.shape[:2]
    run_w, run_h = size or frame
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].to(device).float() / 255.0
    if (run_h, run_w) != (h, w):
        x = F.interpolate(x, size=(run_h, run_w), mode="bilinear", align_corners=False, antialias=True)
    probs = torch.sigmoid(model(normalize_rgb(x)))
    if (run_h, run_w) != (h, w):
        probs = F.interpolate(probs, size=(h, w), mode="bilinear", align_corners=False)
    probs = probs[0].cpu().numpy().astype(np.float32)
    out: dict[str, dict[str, np.ndarray]] = {}
    for k, (obj, part) in enumerate(classes):
        out.setdefault(obj, {})[part] = probs[1 + k]
    return out


def torch_device(warp_device: str) -> str:
    """The torch device to segment on next to a Warp device: ``cuda:i`` where torch sees it, else ``cpu``."""
    if str(warp_device).startswith("cuda") and torch.cuda.is_available():
        return str(warp_device) if ":" in str(warp_device) else "cuda:0"
    return "cpu"


def learned_heatmaps(
    rgb: np.ndarray,
    models: Mapping[str, ObjectModel],
    weights: str | Path | None = None,
    device: str = "cpu",
) -> dict[str, dict[str, np.ndarray]]:
    """Part heatmaps of the scene's objects from the network, keyed like ``Frame.heatmaps``.

    Every instance of a tool gets its class's heatmaps: the network labels parts, not instances (the
    solver's pairwise terms keep instances apart).

    Args:
        rgb: Image (H, W, 3) uint8.
        models: Object instance name -> its model (the URDF robot name is the tool class).
        weights: Weights file; None takes the shipped ``WEIGHTS_PATH``.
        device: Torch device.

    Returns:
        ``heatmaps[object][part]``: (H, W) float32 in [0, 1] for every part of every given object.

    Raises:
        FileNotFoundError: No weights file.
        WeightsError: The weights file is not a usable checkpoint (a ``ValueError``).
        ValueError: An object is not one of the tools the network was trained on, or ``rgb`` is malformed.
    """
    _, classes, _ = load_weights(weights, device)
    known = set(classes)
    for name, model in models.items():
        lacking = [p.name for p in model.parts if (model.name, p.name) not in known]
        if lacking:
            tools = sorted({t for t, _ in classes})
            raise ValueError(
                f"object {name!r} (URDF robot {model.name!r}): the segmentation network has no class for "
                f"part(s) {', '.join(lacking)}; it knows the tools {', '.join(tools)}"
            )
    heat = segment(rgb, weights, device) if models else {}
    return {name: {p.name: heat[model.name][p.name] for p in model.parts} for name, model in models.items()}


__all__ = [
    "BACKGROUND",
    "DRNSeg",
    "SYNTH_SCENE_STREAM",
    "SegData",
    "TRAIN_SCENE_STREAM",
    "TrainConfig",
    "WEIGHTS_PATH",
    "WeightsError",
    "augment",
    "check_torch_device",
    "evaluate",
    "iou_counts",
    "learned_heatmaps",
    "load_weights",
    "make_scenes",
    "normalize_rgb",
    "one_cycle_lr",
    "record_scene_stream",
    "save_weights",
    "scene_clutter",
    "scene_targets",
    "scene_tools",
    "seg_classes",
    "seg_loss",
    "segment",
    "soft_jaccard_loss",
    "split_seeds",
    "torch_device",
    "train_scene_seed",
    "train_seg",
    "training_seeds",
]
