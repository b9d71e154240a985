"""A torchvision Mask R-CNN for fruitlets: architecture, training, prediction, weight files.

Nothing is downloaded: every network starts from random weights (``weights=None``,
``weights_backbone=None``). Two architectures (:class:`MaskRCNNArch` ``backbone``):

* ``"small"`` (default) — a light convolutional backbone (GroupNorm, strides 4/8/16) with a
  feature pyramid of ``fpn_channels`` channels, one anchor size per level matched to fruitlets
  of about 15–60 px, slim box and mask heads and reduced RPN / ROI sample counts, so that it
  trains on 2 CPU cores in minutes on images of a few hundred pixels.
* ``"resnet50_fpn"`` — torchvision's ``maskrcnn_resnet50_fpn`` (the thesis' family), untrained;
  for users who train on a GPU.

Three classes: 0 background, 1 ``fruitlet_cluster`` (of the tagged cluster), 2
``fruitlet_other`` (:mod:`~smallcrop_pipelines.segmentation.coco`).

:func:`predict` turns the network's output into
:class:`~smallcrop_pipelines.fruitlets.detections.FruitletDetection` (class 1 -> ``in_cluster``):
masks thresholded at 0.5, then made disjoint, best score first (:func:`resolve_overlaps`).

Weight files (:func:`save_weights` / :func:`load_weights`) are one ``torch.save`` of plain data:
``{"format", "version", "arch" (JSON text), "state_dict", "sha256", "extra" (JSON text)}``,
loaded with ``torch.load(..., weights_only=True)`` (no code is unpickled). ``sha256`` is the
checksum of the architecture and every tensor's name, dtype, shape and bytes; a file whose
content does not match it, or that is missing, truncated or not such a file, is an
:class:`~smallcrop_pipelines.errors.InputError` naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.segmentation.coco import CLUSTER, CocoDataset

FORMAT = "smallcrop-maskrcnn"
FORMAT_VERSION = 1
NUM_CLASSES = 3  # background, fruitlet_cluster, fruitlet_other
BACKBONES = ("small", "resnet50_fpn")


# --------------------------------------------------------------------------- architecture


@dataclass(frozen=True)
class MaskRCNNArch:
    """Everything needed to rebuild the network (JSON-able; stored in every weight file).

    Attributes:
        backbone: ``"small"`` or ``"resnet50_fpn"``.
        min_size, max_size: the network's resize (torchvision ``GeneralizedRCNNTransform``): the
            short side is scaled to ``min_size`` unless the long side would exceed ``max_size``.
            Anchor sizes are in px of the resized image.
        channels: ``small`` only: channels of the stem (stride 2) and of the three stages
            (strides 4, 8, 16; the pyramid levels).
        fpn_channels: ``small`` only: channels of the pyramid and of the heads' input.
        anchor_sizes: one anchor size (px) per pyramid level (``small``: 3 levels,
            ``resnet50_fpn``: 5).
        aspect_ratios: anchor aspect ratios (height / width), the same at every level.
        box_representation: ``small`` only: width of the box head's two fully connected layers.
        mask_layers: ``small`` only: channels of the mask head's 3x3 convolutions.
        rpn_*, box_*: torchvision's MaskRCNN arguments of the same names.
    """

    backbone: str = "small"
    min_size: int = 480
    max_size: int = 640
    channels: tuple[int, ...] = (16, 32, 64, 96)
    fpn_channels: int = 64
    anchor_sizes: tuple[int, ...] = (16, 32, 64)
    aspect_ratios: tuple[float, ...] = (0.8, 1.0, 1.25)
    box_representation: int = 256
    mask_layers: tuple[int, ...] = (64, 64)
    rpn_pre_nms_top_n_train: int = 600
    rpn_post_nms_top_n_train: int = 300
    rpn_pre_nms_top_n_test: int = 300
    rpn_post_nms_top_n_test: int = 100
    rpn_batch_size_per_image: int = 128
    box_batch_size_per_image: int = 64
    box_detections_per_img: int = 100
    box_nms_thresh: float = 0.5
    box_score_thresh: float = 0.05

    def __post_init__(self) -> None:
        for name in ("channels", "anchor_sizes", "aspect_ratios", "mask_layers"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {', '.join(BACKBONES)} (got {self.backbone!r})")
        levels = 3 if self.backbone == "small" else 5
        if len(self.anchor_sizes) != levels:
            raise ValueError(
                f"anchor_sizes needs one size per pyramid level: {levels} for {self.backbone} "
                f"(got {list(self.anchor_sizes)})"
            )
        if self.backbone == "small" and len(self.channels) != 4:
            raise ValueError(f"channels must be 4 numbers: stem and 3 stages (got {list(self.channels)})")
        if not 0 < self.min_size <= self.max_size:
            raise ValueError(f"need 0 < min_size <= max_size (got {self.min_size}, {self.max_size})")
        if not self.mask_layers:
            raise ValueError("mask_layers must not be empty")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MaskRCNNArch:
        """The architecture of a mapping (unknown keys are an error: a newer file format)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown architecture keys {unknown}")
        return cls(**data)


def _gn(channels: int) -> Any:
    import torch.nn as nn

    return nn.GroupNorm(min(8, channels), channels)


class _SmallBackbone:
    """Factory of the ``small`` backbone (a torch module built lazily so importing stays cheap)."""

    @staticmethod
    def build(channels: Sequence[int], fpn_channels: int) -> Any:
        from collections import OrderedDict

        import torch.nn as nn
        from torchvision.ops import FeaturePyramidNetwork

        def block(cin: int, cout: int, stride: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                _gn(cout),
                nn.ReLU(inplace=True),
                nn.Conv2d(cout, cout, 3, padding=1, bias=False),
                _gn(cout),
                nn.ReLU(inplace=True),
            )

        class SmallFPNBackbone(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                c = list(channels)
                self.stem = nn.Sequential(
                    nn.Conv2d(3, c[0], 3, stride=2, padding=1, bias=False), _gn(c[0]), nn.ReLU(inplace=True)
                )
                self.stages = nn.ModuleList([block(c[i], c[i + 1], 2) for i in range(3)])
                self.fpn = FeaturePyramidNetwork(c[1:], fpn_channels)
                self.out_channels = fpn_channels

            def forward(self, x):  # noqa: ANN001, ANN202 - torch module
                feats = OrderedDict()
                x = self.stem(x)
                for i, stage in enumerate(self.stages):
                    x = stage(x)
                    feats[str(i)] = x
                return self.fpn(feats)

        return SmallFPNBackbone()


def build_model(arch: MaskRCNNArch | None = None) -> Any:
    """An untrained ``torchvision.models.detection.MaskRCNN`` of ``arch`` (nothing is downloaded)."""
    from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops import MultiScaleRoIAlign

    arch = arch or MaskRCNNArch()
    anchors = AnchorGenerator(
        sizes=tuple((int(s),) for s in arch.anchor_sizes),
        aspect_ratios=(tuple(float(a) for a in arch.aspect_ratios),) * len(arch.anchor_sizes),
    )
    common = dict(
        min_size=arch.min_size,
        max_size=arch.max_size,
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=arch.rpn_pre_nms_top_n_train,
        rpn_post_nms_top_n_train=arch.rpn_post_nms_top_n_train,
        rpn_pre_nms_top_n_test=arch.rpn_pre_nms_top_n_test,
        rpn_post_nms_top_n_test=arch.rpn_post_nms_top_n_test,
        rpn_batch_size_per_image=arch.rpn_batch_size_per_image,
        box_batch_size_per_image=arch.box_batch_size_per_image,
        box_detections_per_img=arch.box_detections_per_img,
        box_nms_thresh=arch.box_nms_thresh,
        box_score_thresh=arch.box_score_thresh,
    )
    if arch.backbone == "resnet50_fpn":
        from torchvision.models.detection.rpn import RPNHead

        return maskrcnn_resnet50_fpn(
            weights=None,
            weights_backbone=None,
            num_classes=NUM_CLASSES,
            rpn_head=RPNHead(256, anchors.num_anchors_per_location()[0]),
            **common,
        )
    backbone = _SmallBackbone.build(arch.channels, arch.fpn_channels)
    names = [str(i) for i in range(3)]
    c = arch.fpn_channels
    return MaskRCNN(
        backbone,
        num_classes=None,
        box_roi_pool=MultiScaleRoIAlign(featmap_names=names, output_size=7, sampling_ratio=2),
        box_head=TwoMLPHead(c * 7 * 7, arch.box_representation),
        box_predictor=FastRCNNPredictor(arch.box_representation, NUM_CLASSES),
        mask_roi_pool=MultiScaleRoIAlign(featmap_names=names, output_size=14, sampling_ratio=2),
        mask_head=MaskRCNNHeads(c, list(arch.mask_layers), 1),
        mask_predictor=MaskRCNNPredictor(arch.mask_layers[-1], arch.mask_layers[-1], NUM_CLASSES),
        **common,
    )


def resolve_device(device: str = "auto") -> str:
    """``"auto"`` -> ``"cuda"`` when a GPU is available, else ``"cpu"``; anything else unchanged."""
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class Sample:
    """One training image: (H, W, 3) uint8 RGB, (N, H, W) bool masks, (N,) int64 labels 1/2."""

    image: np.ndarray
    masks: np.ndarray
    labels: np.ndarray


class CocoSamples(Sequence[Sample]):
    """The images of a :class:`~smallcrop_pipelines.segmentation.coco.CocoDataset` as samples
    (read and decoded on access, so a large set never sits in memory)."""

    def __init__(self, dataset: CocoDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset.images)

    def __getitem__(self, index):  # noqa: ANN001, ANN204 - Sequence protocol
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        image = self.dataset.images[index]
        masks, labels = self.dataset.instances(image)
        return Sample(self.dataset.read_image(image), masks, labels)


def boxes_of(masks: np.ndarray) -> np.ndarray:
    """(N, 4) float32 ``x0, y0, x1, y1`` (x1, y1 exclusive) of (N, H, W) masks."""
    out = np.zeros((len(masks), 4), dtype=np.float32)
    for k, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if xs.size:
            out[k] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return out


def network_scale(arch: MaskRCNNArch, height: int, width: int) -> float:
    """The factor torchvision's transform resizes an image of this size by (as in its ``resize``)."""
    return min(arch.min_size / min(height, width), arch.max_size / max(height, width))


def crop_sample(
    sample: Sample,
    arch: MaskRCNNArch,
    crop_px: int,
    rng: np.random.Generator,
    *,
    p_centred: float = 0.8,
    min_kept_fraction: float = 0.2,
) -> Sample:
    """A random ``crop_px`` square (at most) of a sample at the network's own scale.

    The image and masks are first resized by :func:`network_scale` (so that the crop, fed to
    the network at scale 1, looks exactly as the whole image will at inference), then cut to
    ``min(crop_px, side)`` per side. With probability ``p_centred`` the window contains the
    centre of a random instance. Instances that keep less than ``min_kept_fraction`` of their
    (resized) pixels are dropped.
    """
    import cv2

    h, w = sample.image.shape[:2]
    s = network_scale(arch, h, w)
    image, masks = sample.image, np.asarray(sample.masks, dtype=bool)
    if abs(s - 1.0) > 1e-9:
        size = (max(1, int(h * s)), max(1, int(w * s)))  # torchvision floors the scaled size
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        image = cv2.resize(image, (size[1], size[0]), interpolation=interp)
        masks = (
            np.stack(
                [
                    cv2.resize(m.astype(np.uint8), (size[1], size[0]), interpolation=cv2.INTER_NEAREST) > 0
                    for m in masks
                ]
            )
            if len(masks)
            else np.zeros((0, *size), dtype=bool)
        )
    H, W = image.shape[:2]
    ch, cw = min(crop_px, H), min(crop_px, W)
    areas = masks.reshape(len(masks), -1).sum(axis=1) if len(masks) else np.zeros(0)
    present = np.flatnonzero(areas > 0)
    if present.size and rng.random() < p_centred:
        ys, xs = np.nonzero(masks[int(rng.choice(present))])
        cy, cx = int(ys.mean()), int(xs.mean())
        y0 = int(np.clip(cy - rng.integers(0, ch), 0, H - ch))
        x0 = int(np.clip(cx - rng.integers(0, cw), 0, W - cw))
    else:
        y0, x0 = int(rng.integers(0, H - ch + 1)), int(rng.integers(0, W - cw + 1))
    image = image[y0 : y0 + ch, x0 : x0 + cw]
    masks = masks[:, y0 : y0 + ch, x0 : x0 + cw]
    kept = masks.reshape(len(masks), -1).sum(axis=1) if len(masks) else np.zeros(0)
    keep = (kept > 0) & (kept >= min_kept_fraction * np.maximum(areas, 1))
    return Sample(np.ascontiguousarray(image), masks[keep], np.asarray(sample.labels, dtype=np.int64)[keep])


def _to_tensors(
    sample: Sample, flip: bool, device: str, pad_to: tuple[int, int] | None = None
) -> tuple[Any, dict[str, Any]]:
    import torch

    image, masks = sample.image, np.asarray(sample.masks, dtype=bool)
    keep = masks.reshape(len(masks), -1).any(axis=1) if len(masks) else np.zeros(0, dtype=bool)
    masks, labels = masks[keep], np.asarray(sample.labels, dtype=np.int64)[keep]
    if flip:
        image, masks = image[:, ::-1], masks[:, :, ::-1]
    if pad_to is not None and image.shape[:2] != pad_to:
        ph, pw = pad_to[0] - image.shape[0], pad_to[1] - image.shape[1]
        image = np.pad(image, ((0, ph), (0, pw), (0, 0)))
        masks = np.pad(masks, ((0, 0), (0, ph), (0, pw)))
    h, w = image.shape[:2]
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).to(torch.float32) / 255.0
    target = {
        "boxes": torch.from_numpy(boxes_of(masks)).reshape(-1, 4),
        "labels": torch.from_numpy(labels),
        "masks": torch.from_numpy(np.ascontiguousarray(masks, dtype=np.uint8)).reshape(-1, h, w),
    }
    return t.to(device), {k: v.to(device) for k, v in target.items()}


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings of :func:`train`.

    Attributes:
        steps: optimiser steps (each on ``batch_size`` images).
        batch_size: images per step.
        learning_rate: AdamW peak learning rate (linear warm-up over ``warmup_steps``, then
            cosine decay to 5 % of it).
        weight_decay: AdamW weight decay.
        warmup_steps: steps of linear warm-up (capped at a tenth of ``steps``).
        hflip: flip each image horizontally with probability 0.5.
        crop_px: train on random crops of at most this many px a side, taken at the network's
            scale (:func:`crop_sample`; mostly around a fruitlet), instead of whole images
            (0). Much faster on large images; prediction still sees whole images.
        grad_clip: clip the gradients' global norm to this (0: off).
        seed: seeds the weights, the image order and the flips.
        log_every: call ``log`` every this many steps (and at the last).
    """

    steps: int = 300
    batch_size: int = 2
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    hflip: bool = True
    crop_px: int = 0
    grad_clip: float = 10.0
    seed: int = 0
    log_every: int = 10

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1 (got {self.steps}, {self.batch_size})")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0 (got {self.learning_rate})")
        if self.crop_px < 0 or 0 < self.crop_px < 32:
            raise ValueError(f"crop_px must be 0 (off) or >= 32 (got {self.crop_px})")


@dataclass(eq=False)
class TrainResult:
    """A trained network and how it got there.

    Attributes:
        model: the network (in eval mode, on ``device``).
        arch: its architecture.
        losses: total loss of every step (the sum of the five Mask R-CNN losses).
        components: per step, each loss (``loss_classifier``, ``loss_box_reg``, ``loss_mask``,
            ``loss_objectness``, ``loss_rpn_box_reg``).
        seconds: wall time of the training loop.
        device: where it trained.
        n_images, n_instances: the training set.
    """

    model: Any
    arch: MaskRCNNArch
    losses: list[float]
    components: list[dict[str, float]]
    seconds: float
    device: str
    n_images: int
    n_instances: int
    settings: TrainSettings = field(default_factory=TrainSettings)


def _lr_factor(step: int, settings: TrainSettings) -> float:
    warm = min(settings.warmup_steps, max(1, settings.steps // 10))
    if step < warm:
        return (step + 1) / warm
    t = (step - warm) / max(1, settings.steps - warm)
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t))


def train(
    samples: Sequence[Sample],
    *,
    arch: MaskRCNNArch | None = None,
    settings: TrainSettings | None = None,
    device: str = "auto",
    model: Any = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train a Mask R-CNN on ``samples`` (a :class:`CocoSamples` or any sequence of :class:`Sample`).

    Args:
        samples: training images; images without fruitlets are used as negatives.
        arch: the architecture (default :class:`MaskRCNNArch`); ignored when ``model`` is given
            with its own (pass the matching ``arch`` then).
        settings: optimisation settings (default :class:`TrainSettings`).
        device: torch device, ``"auto"``: CUDA when available.
        model: continue training this network instead of a fresh one.
        log: called with a progress line every ``settings.log_every`` steps.

    Returns:
        The trained network (eval mode) and the per-step loss history.
    """
    import torch

    arch = arch or MaskRCNNArch()
    settings = settings or TrainSettings()
    device = resolve_device(device)
    if len(samples) == 0:
        raise ValueError("no training images")
    torch.manual_seed(settings.seed)
    if model is None:
        model = build_model(arch)
    model.to(device).train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=settings.learning_rate, weight_decay=settings.weight_decay)
    rng = np.random.default_rng(settings.seed)
    losses: list[float] = []
    components: list[dict[str, float]] = []
    n_instances = 0
    start = time.perf_counter()
    transform_sizes = (model.transform.min_size, model.transform.max_size)
    try:
        _train_steps(
            model, samples, arch, settings, device, optimiser, params, rng, losses, components, log, start
        )
    finally:
        model.transform.min_size, model.transform.max_size = transform_sizes
    seconds = time.perf_counter() - start
    model.eval()
    if isinstance(samples, CocoSamples):
        n_instances = samples.dataset.n_instances
    else:
        n_instances = int(sum(len(s.labels) for s in samples))
    return TrainResult(model, arch, losses, components, seconds, device, len(samples), n_instances, settings)


def _train_steps(
    model, samples, arch, settings, device, optimiser, params, rng, losses, components, log, start
) -> None:
    """The optimisation loop of :func:`train` (appends to ``losses`` and ``components``)."""
    import torch

    order: list[int] = []
    for step in range(settings.steps):
        batch = []
        for _ in range(settings.batch_size):
            if not order:
                order = rng.permutation(len(samples)).tolist()
            sample = samples[order.pop()]
            if settings.crop_px:
                sample = crop_sample(sample, arch, settings.crop_px, rng)
            batch.append(sample)
        pad_to = None
        if settings.crop_px:
            # crops are already at the network's scale: pad them to one size and let the
            # transform resize by exactly 1
            pad_to = (max(b.image.shape[0] for b in batch), max(b.image.shape[1] for b in batch))
            model.transform.min_size, model.transform.max_size = (min(pad_to),), max(pad_to)
        batch_images, batch_targets = [], []
        for sample in batch:
            image, target = _to_tensors(sample, bool(settings.hflip and rng.random() < 0.5), device, pad_to)
            batch_images.append(image)
            batch_targets.append(target)
        for group in optimiser.param_groups:
            group["lr"] = settings.learning_rate * _lr_factor(step, settings)
        loss_dict = model(batch_images, batch_targets)
        loss = sum(loss_dict.values())
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"step {step}: loss is {float(loss)} ({ {k: float(v) for k, v in loss_dict.items()} }); "
                "lower learning_rate"
            )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if settings.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
        optimiser.step()
        losses.append(float(loss.detach()))
        components.append({k: float(v.detach()) for k, v in loss_dict.items()})
        if log is not None and ((step + 1) % max(1, settings.log_every) == 0 or step + 1 == settings.steps):
            recent = losses[-max(1, settings.log_every) :]
            log(
                f"step {step + 1}/{settings.steps}: loss {np.mean(recent):.4f} "
                f"(mean of the last {len(recent)}), {time.perf_counter() - start:.1f} s"
            )


# --------------------------------------------------------------------------- prediction


def resolve_overlaps(
    masks: np.ndarray,
    scores: np.ndarray,
    *,
    exclude: np.ndarray | None = None,
    min_kept_fraction: float = 0.5,
) -> list[tuple[int, np.ndarray]]:
    """Make instance masks disjoint: the higher score wins every contested pixel.

    Args:
        masks: (N, H, W) bool.
        scores: (N,) scores.
        exclude: optional (H, W) bool pixels no mask may keep (for example the cluster tag).
        min_kept_fraction: a mask that keeps less than this fraction of its pixels (after
            removing pixels taken by better masks and ``exclude``) is dropped as a duplicate.

    Returns:
        ``(index, disjoint mask)`` of the kept masks, best score first (ties: lower index first).
    """
    masks = np.asarray(masks, dtype=bool)
    order = np.lexsort((np.arange(len(scores)), -np.asarray(scores, dtype=np.float64)))
    taken = (
        np.zeros(masks.shape[1:], dtype=bool) if exclude is None else np.asarray(exclude, dtype=bool).copy()
    )
    out: list[tuple[int, np.ndarray]] = []
    for i in order.tolist():
        area = int(masks[i].sum())
        if area == 0:
            continue
        kept = masks[i] & ~taken
        n = int(kept.sum())
        if n == 0 or n < min_kept_fraction * area:
            continue
        taken |= kept
        out.append((i, kept))
    return out


def predict(
    model: Any,
    image: np.ndarray,
    *,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
    exclude: np.ndarray | None = None,
    min_kept_fraction: float = 0.5,
    device: str | None = None,
) -> list[FruitletDetection]:
    """Fruitlet detections of one (H, W, 3) uint8 RGB image, best score first, masks disjoint.

    Class 1 (``fruitlet_cluster``) -> ``in_cluster=True``, class 2 -> False. The soft masks
    torchvision pastes into the image are thresholded at ``mask_threshold``; detections scored
    below ``score_threshold`` are dropped; then :func:`resolve_overlaps` (which also removes
    ``exclude`` pixels, for example the tag's).
    """
    import torch

    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB (got {image.dtype} {image.shape})")
    if device is None:
        device = next(model.parameters()).device
    model.eval()
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).to(torch.float32) / 255.0
    with torch.inference_mode():
        out = model([t.to(device)])[0]
    scores = out["scores"].detach().cpu().numpy().astype(np.float64)
    labels = out["labels"].detach().cpu().numpy()
    keep = scores >= score_threshold
    if not keep.any():
        return []
    masks = (out["masks"][torch.from_numpy(keep).to(out["masks"].device), 0] >= mask_threshold).cpu().numpy()
    scores, labels = scores[keep], labels[keep]
    detections = []
    for i, mask in resolve_overlaps(masks, scores, exclude=exclude, min_kept_fraction=min_kept_fraction):
        detections.append(
            FruitletDetection.from_full_mask(
                mask, float(np.clip(scores[i], 0.0, 1.0)), bool(int(labels[i]) == CLUSTER)
            )
        )
    return detections


# --------------------------------------------------------------------------- weight files


def content_sha256(arch: MaskRCNNArch | dict[str, Any], state_dict: dict[str, Any]) -> str:
    """Checksum of an architecture and a state dict (tensor names, dtypes, shapes and bytes)."""
    import torch

    arch_dict = arch.to_dict() if isinstance(arch, MaskRCNNArch) else arch
    h = hashlib.sha256()
    h.update(FORMAT.encode())
    h.update(json.dumps(arch_dict, sort_keys=True).encode())
    for name in sorted(state_dict):
        value = state_dict[name]
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"state_dict[{name!r}] is a {type(value).__name__}, not a tensor")
        t = value.detach().to("cpu").contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def weights_payload(model: Any, arch: MaskRCNNArch, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The plain-data mapping :func:`save_weights` writes."""
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "arch": json.dumps(arch.to_dict(), sort_keys=True),
        "state_dict": state,
        "sha256": content_sha256(arch, state),
        "extra": json.dumps(extra or {}, sort_keys=True),
    }


def save_weights(
    model: Any, arch: MaskRCNNArch, path: str | os.PathLike[str], *, extra: dict[str, Any] | None = None
) -> str:
    """Write a weight file atomically (see the module docstring); returns the file's sha256.

    Args:
        model: the network (any device).
        arch: its architecture.
        path: the file (parent folders are created).
        extra: JSON-able notes kept in the file (training settings, dataset...).
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(weights_payload(model, arch, extra), buf)
    data = buf.getvalue()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return hashlib.sha256(data).hexdigest()


@dataclass(eq=False)
class LoadedWeights:
    """A network read back from a weight file.

    Attributes:
        model: the network, eval mode, on the requested device.
        arch: its architecture.
        path: the file.
        file_sha256: sha256 of the file's bytes (what ``sha256sum`` prints).
        content_sha256: the recorded (and verified) checksum of the architecture and tensors.
        extra: the notes saved with it.
    """

    model: Any
    arch: MaskRCNNArch
    path: Path
    file_sha256: str
    content_sha256: str
    extra: dict[str, Any]


def load_weights(path: str | os.PathLike[str], *, device: str = "cpu") -> LoadedWeights:
    """Read a weight file written by :func:`save_weights` (``torch.load(weights_only=True)``).

    Raises:
        InputError: naming the file — missing; not loadable (truncated, corrupt, not a torch
            file, or one that needs unpickling code); not this format (field ``format``); of an
            unknown version (``version``); a bad architecture (``arch``); content that does not
            match its recorded checksum (``sha256``); tensors that do not fit the architecture
            (``state_dict``).
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "Mask R-CNN weights file not found")
    data = path.read_bytes()
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file
        text = str(err).strip()
        first = text.splitlines()[0][:200] if text else type(err).__name__
        raise InputError(
            path, None, f"not a loadable weights file (truncated or corrupt?): {first}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise InputError(path, "format", f"not a smallcrop Mask R-CNN weights file (format {got!r})")
    if payload.get("version") != FORMAT_VERSION:
        raise InputError(
            path, "version", f"format version {payload.get('version')!r}; this code reads {FORMAT_VERSION}"
        )
    try:
        arch_dict = json.loads(payload["arch"])
        arch = MaskRCNNArch.from_dict(arch_dict)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(path, "arch", f"bad architecture: {err}") from None
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise InputError(path, "state_dict", "missing or not a mapping of tensors")
    try:
        actual = content_sha256(arch_dict, state)
    except TypeError as err:
        raise InputError(path, "state_dict", str(err)) from None
    recorded = payload.get("sha256")
    if actual != recorded:
        raise InputError(
            path,
            "sha256",
            f"checksum mismatch: the file records {recorded!r}, its content hashes to {actual} "
            "(corrupt or altered file)",
        )
    model = build_model(arch)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0][:300]
        raise InputError(path, "state_dict", f"does not fit the architecture: {first}") from None
    try:
        extra = json.loads(payload.get("extra") or "{}")
    except (TypeError, ValueError):
        extra = {}
    model.to(device).eval()
    return LoadedWeights(model, arch, path, hashlib.sha256(data).hexdigest(), actual, extra)
