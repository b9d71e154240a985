"""Training and evaluation data for the association network, from simulated fruitlet seasons.

A simulated capture (:class:`~smallcrop_pipelines.sim.season.SeasonCapture`) becomes what the
fruitlet pipeline would hand an associator — a
:class:`~smallcrop_pipelines.fruitlets.association.CaptureObservation` — plus the truth of each
detection (its fruit id and whether it belongs to the target cluster):

* detections are the truth instance masks of the visible fruitlets with the faults of a real
  detector (:class:`DetectionNoise`: small fruit missed, masks a pixel too big or small, a few
  cluster / non-cluster labels wrong, scores spread; or one model per capture, :class:`NoiseMix`);
* the disparity is what the pipeline computes: the project's SGBM on the rendered stereo pair
  (:func:`sgbm_disparity_of`; or, with ``disparity="depth"``, the rendered depth through
  :func:`~smallcrop_pipelines.stereo.reproject.disparity_from_depth` with sub-pixel noise, holes
  at depth edges, random blotches and a few outliers, :func:`noisy_disparity`);
* the tag is found by :func:`~smallcrop_pipelines.fruitlets.tags.detect_tags` on the left image
  and posed by :func:`~smallcrop_pipelines.fruitlets.tags.tag_pose_from_stereo`; fruit centres
  in the tag frame are computed as the pipeline's sizing does (:func:`centres_in_tag_frame`).

For training a capture is kept as a :class:`CaptureRecord`: the arrays cropped around its
nodes (so a season's set stays small) and cached on disk, one ``.npz`` per season.
Pairs are two captures of the same tag on different days (:func:`training_pairs`).

The simulator's wind (per-fruit and per-plant motion), falls (abscission) and occlusion (extra
leaves) of a season are a :class:`~smallcrop_pipelines.sim.season.SeasonLevels`
(:data:`LEVELS`: the simulator's default, :data:`MEDIUM_LEVELS`, the benchmark's
:data:`HARD_LEVELS`), passed to the simulator.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from smallcrop_pipelines.association.features import NODE_WINDOW_MARGIN, node_arrays, node_window
from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.association import CaptureObservation
from smallcrop_pipelines.fruitlets.centres import depth_supports, fruit_centres_tag
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection, detect_tags, tag_pose_from_stereo
from smallcrop_pipelines.sim.season import SeasonLevels
from smallcrop_pipelines.stereo.disparity import (
    FRUITLET_DEPTH_TOLERANCE,
    FRUITLET_WORKING_DISTANCE_M,
    auto_downscale,
    matching_half_window_px,
)

#: Bumped whenever what a record holds or how it is made changes (invalidates caches; 6: the
#: depth support of slivers, :func:`~smallcrop_pipelines.fruitlets.centres.depth_support`).
DATASET_VERSION = 6
#: Simulator sources whose content is part of a cached season's key (a changed simulator never
#: reuses a season simulated by an older one).
_SIM_SOURCES = (
    "season.py",
    "generate.py",
    "render.py",
    "scene.py",
    "apriltag.py",
    "texture.py",
    "shapes.py",
    "geometry.py",
)


def simulator_fingerprint() -> str:
    """sha256 (12 hex) of the simulator's source files."""
    from smallcrop_pipelines import sim

    h = hashlib.sha256()
    folder = Path(sim.__file__).parent
    for name in _SIM_SOURCES:
        path = folder / name
        h.update(name.encode())
        h.update(path.read_bytes() if path.is_file() else b"-")
    return h.hexdigest()[:12]


# --------------------------------------------------------------------------- simulator levels

#: The simulator's defaults.
DEFAULT_LEVELS = SeasonLevels()
#: The benchmark's harder setting: 5× the per-fruit wind, 3× the plant's, every slow grower
#: falls and more of them, 3–6 occluding leaves.
HARD_LEVELS = SeasonLevels(
    fruit_move_std_m=0.0025,
    plant_move_std_m=0.0045,
    p_abscise=1.0,
    slow_fraction=(0.35, 0.5),
    occluding_leaves=(3, 6),
)


# --------------------------------------------------------------------------- detector / stereo faults


@dataclass(frozen=True)
class DetectionNoise:
    """Faults of a real detector and block matcher added to the simulator's truth.

    Pixel quantities are at 1440 px width and scale with the capture's width.

    Attributes:
        min_visible_px: fruit with fewer visible pixels are not detected.
        p_miss: probability that a detectable fruit is missed anyway.
        p_mask_morph: probability that a mask is eroded or dilated by one pixel.
        p_class_flip: probability that the cluster / non-cluster class is wrong.
        score_mean, score_std: detector confidence of the predicted class (clipped to [0.3, 1]).
        disparity_noise_px: range of the disparity noise std (drawn per capture).
        edge_hole_px: range of the half-width of the invalid band at depth edges.
        blotch_fraction: range of the share of pixels in random invalid blotches.
        outlier_fraction: share of pixels with a wrong disparity (mismatches: off by a normal
            error of ``outlier_px`` std).
        outlier_px: std of the mismatches' error.

    The faults below model what a detector of another kind than the truth masks does (the
    classical segmenter; a learned one early in training). They are off by default (then the
    random draws are exactly those of the light model above, so evaluation sets stay the same);
    ranges are drawn once per capture, so a training set holds clean and messy captures alike.

    Attributes:
        extra_miss: range of a further per-capture probability that a detectable fruit is missed.
        false_positives: range of the mean number of false-positive blobs per capture (Poisson):
            fruit-sized ellipses on leaves, stems or the background near the cluster.
        p_split: probability that a fruit's mask is cut in two by a line near its centre; the
            smaller part becomes a detection of its own (a second detection of one fruit).
        p_part_flip: probability per capture that a spatial part of the target cluster is
            classified out of the cluster (a detector that groups the cluster in pieces; now and then all of it).
        part_flip_share: range of the share of the target fruit in that part.
        fp_in_cluster: range of the per-capture probability that a false positive is
            classified in the cluster.
        score_mean_range: when set, the per-capture mean detection score is drawn from this
            range (instead of ``score_mean``) and a wrong class does not lower the score (the
            score is the outline's quality, not the class's confidence).
        fp_score_drop: false positives score this much lower on average.
        morph_px: range of the radius (px at 1440 px width) of the erosion / dilation of masks.
        p_dilate: share of the morphed masks that are dilated (the rest eroded).
        p_hull: probability that a mask is replaced by its convex hull (polygon outlines).
    """

    min_visible_px: float = 60.0
    p_miss: float = 0.03
    p_mask_morph: float = 0.3
    p_class_flip: float = 0.03
    score_mean: float = 0.85
    score_std: float = 0.1
    disparity_noise_px: tuple[float, float] = (0.1, 0.4)
    edge_hole_px: tuple[float, float] = (1.0, 4.0)
    blotch_fraction: tuple[float, float] = (0.0, 0.15)
    outlier_fraction: float = 0.002
    outlier_px: float = 12.0
    extra_miss: tuple[float, float] = (0.0, 0.0)
    false_positives: tuple[float, float] = (0.0, 0.0)
    p_split: float = 0.0
    p_part_flip: float = 0.0
    part_flip_share: tuple[float, float] = (0.2, 1.0)
    fp_in_cluster: tuple[float, float] = (0.0, 0.0)
    score_mean_range: tuple[float, float] | None = None
    fp_score_drop: float = 0.15
    morph_px: tuple[float, float] = (1.0, 1.0)
    p_dilate: float = 0.5
    p_hull: float = 0.0

    @property
    def realistic(self) -> bool:
        """Whether any of the faults beyond the light model is on."""
        return (
            max(self.extra_miss) > 0
            or max(self.false_positives) > 0
            or self.p_split > 0
            or self.p_part_flip > 0
            or max(self.fp_in_cluster) > 0
            or self.score_mean_range is not None
            or self.morph_px != (1.0, 1.0)
            or self.p_dilate != 0.5
            or self.p_hull > 0
        )


#: The realistic training faults (half of the shipped weights' captures, :data:`MIXED_NOISE`; all
#: of the previous weights'): the light model plus those of another detector
#: (false positives near the cluster, split masks, part of the cluster classified out of it,
#: lower and per-capture scores, coarser masks), ranges starting at none. Calibrated on the
#: classical segmenter's detections of seasons 300–301 (never training, validation or
#: evaluation seeds); see ``assets/association/MODEL_CARD.md``.
REALISTIC_NOISE = DetectionNoise(
    extra_miss=(0.0, 0.2),
    false_positives=(0.0, 3.5),
    p_split=0.05,
    p_part_flip=0.3,
    fp_in_cluster=(0.0, 0.75),
    score_mean_range=(0.45, 0.8),
    score_std=0.15,
    morph_px=(1.0, 3.0),
    p_mask_morph=0.5,
    p_dilate=0.6,
    p_hull=0.3,
)


@dataclass(frozen=True)
class NoiseMix:
    """Detector faults chosen per capture among several models (seeded by the season).

    Each capture of a season takes ``models[k]`` with probability ``weights[k]`` (equal when
    None), drawn from a generator of its own (``[seed, 78]``), so the faults' own random draws
    come from the season's generator as for a single model.
    """

    models: tuple[DetectionNoise, ...]
    weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("NoiseMix needs at least one model")
        if self.weights is not None and (
            len(self.weights) != len(self.models) or min(self.weights) < 0 or sum(self.weights) <= 0
        ):
            raise ValueError("NoiseMix weights must be one non-negative number per model, not all zero")

    def pick(self, rng: np.random.Generator) -> DetectionNoise:
        """One capture's model."""
        if self.weights is None:
            return self.models[int(rng.integers(len(self.models)))]
        w = np.asarray(self.weights, dtype=np.float64)
        return self.models[int(rng.choice(len(self.models), p=w / w.sum()))]


#: Half light, half realistic faults, chosen per capture: the clean captures of the light model
#: keep the network's geometry sharp (the truth-mask settings), the realistic ones teach it a
#: real detector's faults (the classical segmenter's detections).
MIXED_NOISE = NoiseMix((DetectionNoise(), REALISTIC_NOISE))
#: Detector-fault models by name (the ``association_model`` asset's ``detector_faults``).
NOISE_MODELS: dict[str, DetectionNoise | NoiseMix] = {
    "light": DetectionNoise(),
    "realistic": REALISTIC_NOISE,
    "mixed": MIXED_NOISE,
}


def noisy_disparity(
    depth_m: np.ndarray, rig: StereoRig, rng: np.random.Generator, noise: DetectionNoise
) -> np.ndarray:
    """(H, W) float32 disparity px from a rendered depth, with a block matcher's faults."""
    from smallcrop_pipelines.stereo.reproject import disparity_from_depth

    h, w = depth_m.shape
    f = w / 1440.0
    disp = disparity_from_depth(depth_m, rig).astype(np.float32)
    disp += rng.normal(0.0, rng.uniform(*noise.disparity_noise_px) * f, disp.shape).astype(np.float32)
    filled = np.nan_to_num(disp, nan=0.0)
    jump = np.zeros((h, w), dtype=bool)
    jump[:, 1:] |= np.abs(np.diff(filled, axis=1)) > 2.0 * f
    jump[1:, :] |= np.abs(np.diff(filled, axis=0)) > 2.0 * f
    radius = max(1, int(round(rng.uniform(*noise.edge_hole_px) * f)))
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    holes = cv2.dilate(jump.astype(np.uint8), kernel) > 0
    share = rng.uniform(*noise.blotch_fraction)
    if share > 0:
        coarse = rng.random((max(2, h // 24), max(2, w // 24))).astype(np.float32)
        field_ = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        holes |= field_ < np.quantile(field_, share)
    disp[holes] = np.nan
    n_out = int(noise.outlier_fraction * h * w)
    if n_out:
        idx = rng.choice(h * w, size=n_out, replace=False)
        flat = disp.reshape(-1)
        flat[idx] += rng.normal(0.0, noise.outlier_px * f, n_out).astype(np.float32)
    return disp


#: Where the disparity comes from: the project's SGBM backend with its defaults on the rendered
#: stereo pair (what the pipeline computes; the default), or the rendered depth through
#: :func:`~smallcrop_pipelines.stereo.reproject.disparity_from_depth` with the faults of
#: :func:`noisy_disparity`.
DISPARITY_SOURCES = ("sgbm", "depth")
#: The SGBM backend's defaults (``resources.disparity.SgbmDisparity``); matching is at about 720 px
#: width (:func:`~smallcrop_pipelines.stereo.disparity.auto_downscale`).
SGBM_BLOCK_SIZE_PX = 5
#: The depth band (working distance m, relative tolerance) SGBM searches: the pipeline's fruitlet
#: band by default (:data:`~smallcrop_pipelines.stereo.disparity.FRUITLET_WORKING_DISTANCE_M`).
SGBM_BAND = (FRUITLET_WORKING_DISTANCE_M, FRUITLET_DEPTH_TOLERANCE)
#: The band of the data sets made before 2026-12-18 (the shipped weights were trained on it):
#: 0.3 m ± 1/3, 0.2–0.4 m, which misses fruit and tags nearer than 0.2 m (the simulator holds
#: the camera 0.2–0.35 m from the cluster). Keys of seasons with this band stay as they were.
LEGACY_SGBM_BAND = (0.3, 1.0 / 3.0)


def sgbm_disparity_of(
    left: np.ndarray, right: np.ndarray, rig: StereoRig, band: tuple[float, float] = SGBM_BAND
) -> np.ndarray:
    """(H, W) float32 disparity of a rendered pair as the pipeline's default SGBM backend computes
    it, over the depth band ``band`` (working distance m, relative tolerance)."""
    from smallcrop_pipelines.stereo.disparity import MIN_TEXTURE_SNR, sgbm_disparity, working_range_px

    min_d, num_d = working_range_px(rig, *band)
    downscale = auto_downscale(rig)
    return sgbm_disparity(
        left,
        right,
        min_disparity_px=min_d,
        num_disparities=num_d,
        block_size_px=SGBM_BLOCK_SIZE_PX,
        downscale=downscale,
        min_texture_snr=MIN_TEXTURE_SNR,
    ).astype(np.float32)


def centres_in_tag_frame(
    detections: Sequence[FruitletDetection],
    disparity: np.ndarray,
    rig: StereoRig,
    T_camera_tag: np.ndarray | None,
) -> np.ndarray:
    """(N, 3) fruit centres for association in the tag frame: each mask's median 3-D point moved
    to the fruit's centre (:func:`~smallcrop_pipelines.fruitlets.centres.fruit_centre_camera`, as the
    pipeline's ``fruitlet_sizes`` has them).

    NaN rows where the tag pose is unknown or the fruit got too few valid disparities.
    """
    return fruit_centres_tag(detections, disparity, rig, T_camera_tag)


@dataclass
class LabelledCapture:
    """A simulated capture as an associator sees it, with the truth of its detections.

    Attributes:
        obs: the observation (full image, disparity, rig).
        fruit_id: (N,) int64 truth fruit id of each detection.
        target: (N,) bool: the detection's fruit belongs to the target cluster.
    """

    obs: CaptureObservation
    fruit_id: np.ndarray
    target: np.ndarray


#: Where detections come from: the truth masks with a detector's faults (:class:`DetectionNoise`),
#: or the project's classical segmenter (:mod:`smallcrop_pipelines.fruitlets.classical`), each of
#: whose detections is labelled with the fruit it covers most (false positives get fresh ids).
DETECTORS = ("truth", "classical")


def labelled_capture(
    cap: Any,
    rng: np.random.Generator,
    noise: DetectionNoise = DetectionNoise(),
    detector: str = "truth",
    disparity: str = "sgbm",
    sgbm_band: tuple[float, float] = SGBM_BAND,
) -> LabelledCapture | None:
    """The observation and truth of one :class:`~smallcrop_pipelines.sim.season.SeasonCapture`
    (``sgbm_band``: the depth band of :func:`sgbm_disparity_of`).

    Returns None when the tag is not found in the left image (the pipeline would reject the capture).
    """
    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS} (got {detector!r})")
    if disparity not in DISPARITY_SOURCES:
        raise ValueError(f"disparity must be one of {DISPARITY_SOURCES} (got {disparity!r})")
    source = disparity
    import datetime as dt

    view, scene = cap.view, cap.scene
    rig = view.rig
    tag_id = int(scene.tags[0].tag_id)
    tags = [t for t in detect_tags(view.left) if t.tag_id == tag_id]
    if not tags:
        return None
    tag = tags[0]
    if source == "sgbm":
        disparity = sgbm_disparity_of(view.left, view.right, rig, sgbm_band)
        half_window = matching_half_window_px(SGBM_BLOCK_SIZE_PX, auto_downscale(rig))
    else:  # no matching block carries an occluder's disparity over
        disparity = noisy_disparity(view.depth_m, rig, rng, noise)
        half_window = 0.0
    T = tag_pose_from_stereo(tag, disparity, rig)

    f2 = (rig.width / 1440.0) ** 2
    objects = {o.id: o for o in scene.objects}
    fruit_of = {oid: fid for fid, oid in cap.fruit_object_ids.items()}
    dets: list[tuple[FruitletDetection, int, bool]] = []
    if detector == "classical":
        dets = _classical_detections(view, objects, fruit_of, disparity, tag, rng)
    elif noise.realistic:
        dets = _faulty_detections(view, objects, fruit_of, tag, rng, noise)
    kernel = np.ones((3, 3), np.uint8)
    truth_loop = detector == "truth" and not noise.realistic
    for label, oid in sorted(view.label_to_id.items()) if truth_loop else ():
        obj = objects.get(oid)
        if obj is None or obj.kind != "fruitlet" or oid not in fruit_of:
            continue
        mask = view.instance_mask == label
        area = int(mask.sum())
        if area < noise.min_visible_px * f2 or rng.random() < noise.p_miss:
            continue
        if rng.random() < noise.p_mask_morph:
            op = cv2.dilate if rng.random() < 0.5 else cv2.erode
            morphed = op(mask.astype(np.uint8), kernel) > 0
            if morphed.sum() >= 0.5 * area:
                mask = morphed
        target = bool(obj.target)
        flip = rng.random() < noise.p_class_flip
        in_cluster = target != flip
        mean = noise.score_mean - (0.25 if flip else 0.0)
        score = float(np.clip(rng.normal(mean, noise.score_std), 0.3, 1.0))
        dets.append((FruitletDetection.from_full_mask(mask, score, in_cluster), fruit_of[oid], target))
    dets.sort(key=lambda d: -d[0].score)
    detections = [d for d, _, _ in dets]
    centres = centres_in_tag_frame(detections, disparity, rig, T)
    obs = CaptureObservation(
        day=dt.date.fromisoformat(str(cap.day)),
        capture=str(cap.capture),
        tag_id=tag_id,
        detections=detections,
        centres_tag_m=centres,
        tag=tag,
        T_camera_tag=T,
        image=view.left,
        disparity=disparity,
        rig=rig,
        depth_support=depth_supports(detections, disparity, rig, half_window_px=half_window),
    )
    return LabelledCapture(
        obs,
        np.array([fid for _, fid, _ in dets], dtype=np.int64),
        np.array([t for _, _, t in dets], dtype=bool),
    )


def _ellipse_mask(shape, centre, axes, angle_deg) -> np.ndarray:
    m = np.zeros(shape, dtype=np.uint8)
    cv2.ellipse(
        m,
        (int(round(centre[0])), int(round(centre[1]))),
        (max(1, int(round(axes[0]))), max(1, int(round(axes[1])))),
        float(angle_deg),
        0,
        360,
        1,
        -1,
    )
    return m > 0


def _faulty_detections(
    view, objects, fruit_of, tag, rng: np.random.Generator, noise: DetectionNoise
) -> list[tuple[FruitletDetection, int, bool]]:
    """Truth masks with the faults of :class:`DetectionNoise` including the realistic ones: misses,
    split masks, morphed / convex masks, false-positive blobs near the cluster, a part of the
    cluster classified out of it, class flips, a per-capture score level."""
    from smallcrop_pipelines.fruitlets.tags import tag_mask

    shape = view.instance_mask.shape
    f = shape[1] / 1440.0
    f2 = f * f
    p_miss = noise.p_miss + rng.uniform(*noise.extra_miss)
    n_fp = int(rng.poisson(rng.uniform(*noise.false_positives)))
    p_fp_in = rng.uniform(*noise.fp_in_cluster)
    score_mean = noise.score_mean if noise.score_mean_range is None else rng.uniform(*noise.score_mean_range)
    flip_drop = 0.25 if noise.score_mean_range is None else 0.0

    def score(mean: float) -> float:
        return float(np.clip(rng.normal(mean, noise.score_std), 0.35, 1.0))

    # (mask, fruit id, target, is_false_positive)
    items: list[tuple[np.ndarray, int, bool, bool]] = []
    for label, oid in sorted(view.label_to_id.items()):
        obj = objects.get(oid)
        if obj is None or obj.kind != "fruitlet" or oid not in fruit_of:
            continue
        mask = view.instance_mask == label
        area = int(mask.sum())
        if area < noise.min_visible_px * f2 or rng.random() < p_miss:
            continue
        target = bool(obj.target)
        if rng.random() < noise.p_split and area >= 4 * noise.min_visible_px * f2:
            ys, xs = np.nonzero(mask)
            cx, cy = xs.mean(), ys.mean()
            r = np.sqrt(area / np.pi)
            a = rng.uniform(0, np.pi)
            off = rng.uniform(0.1, 0.6) * r
            side = (xs - cx) * np.cos(a) + (ys - cy) * np.sin(a) > off
            if 0 < side.sum() < area:
                part = np.zeros(shape, dtype=bool)
                part[ys[side], xs[side]] = True
                mask = mask & ~part
                if part.sum() >= noise.min_visible_px * f2:
                    items.append((part, -int(rng.integers(1, 2**62)), False, True))
        if rng.random() < noise.p_mask_morph:
            radius = max(1, int(round(rng.uniform(*noise.morph_px) * f)))
            kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
            op = cv2.dilate if rng.random() < noise.p_dilate else cv2.erode
            morphed = op(mask.astype(np.uint8), kernel) > 0
            if morphed.sum() >= 0.5 * mask.sum():
                mask = morphed
        if rng.random() < noise.p_hull:
            pts = cv2.findNonZero(mask.astype(np.uint8))
            if pts is not None and len(pts) >= 3:
                hull = np.zeros(shape, dtype=np.uint8)
                cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
                mask = hull > 0
        items.append((mask, fruit_of[oid], target, False))

    # false positives: fruit-sized ellipses centred on non-fruit surfaces near the cluster
    if n_fp:
        fruit_px = np.isin(view.instance_mask, [k for k, v in view.label_to_id.items() if v in fruit_of])
        radii = [np.sqrt(m.sum() / np.pi) for m, _, _, fp in items if not fp]
        r_ref = float(np.median(radii)) if radii else 15.0 * f
        targets = [m for m, _, t, fp in items if t and not fp]
        anchor = np.any(targets, axis=0) if targets else tag_mask(tag, shape, margin=0.0)
        ys, xs = np.nonzero(anchor)
        pad = 4.0 * r_ref
        x0, x1 = int(max(0, xs.min() - pad)), int(min(shape[1], xs.max() + pad + 1))
        y0, y1 = int(max(0, ys.min() - pad)), int(min(shape[0], ys.max() + pad + 1))
        banned = tag_mask(tag, shape, margin=0.3)
        region = np.zeros(shape, dtype=bool)
        region[y0:y1, x0:x1] = True
        cand_y, cand_x = np.nonzero(region & ~fruit_px & ~banned)
        taken = np.zeros(shape, dtype=bool)
        for m, _, _, _ in items:
            taken |= m
        for _ in range(n_fp if cand_x.size else 0):
            k = int(rng.integers(cand_x.size))
            r = r_ref * rng.uniform(0.6, 1.5)
            axes = (r, r * rng.uniform(0.7, 1.0))
            blob = _ellipse_mask(shape, (cand_x[k], cand_y[k]), axes, rng.uniform(0, 180)) & ~banned & ~taken
            if blob.sum() < noise.min_visible_px * f2:
                continue
            taken |= blob
            items.append((blob, -int(rng.integers(1, 2**62)), False, True))

    # classes: a part of the target cluster out of it, then independent flips
    in_cluster = [t for _, _, t, _ in items]
    target_idx = [k for k, (_, _, t, fp) in enumerate(items) if t and not fp]
    if len(target_idx) >= 2 and rng.random() < noise.p_part_flip:
        a = rng.uniform(0, 2 * np.pi)
        proj = []
        for k in target_idx:
            ys, xs = np.nonzero(items[k][0])
            proj.append(xs.mean() * np.cos(a) + ys.mean() * np.sin(a))
        n_out = int(np.clip(round(rng.uniform(*noise.part_flip_share) * len(target_idx)), 1, len(target_idx)))
        for j in np.argsort(proj)[len(target_idx) - n_out :]:
            in_cluster[target_idx[j]] = False
    out: list[tuple[FruitletDetection, int, bool]] = []
    for k, (mask, fid, target, fp) in enumerate(items):
        if fp:
            cls = bool(rng.random() < p_fp_in)
            sc = score(score_mean - noise.fp_score_drop)
        else:
            flip = rng.random() < noise.p_class_flip
            cls = in_cluster[k] != flip
            sc = score(score_mean - (flip_drop if flip else 0.0))
        if not mask.any():
            continue
        out.append((FruitletDetection.from_full_mask(mask, sc, cls), fid, target))
    return out


def _classical_detections(
    view, objects, fruit_of, disparity, tag, rng
) -> list[tuple[FruitletDetection, int, bool]]:
    """The classical segmenter's detections, each labelled with the fruit whose visible pixels it
    covers most (at least half of the detection; one detection per fruit: the largest overlap)."""
    from smallcrop_pipelines.fruitlets.classical import segment_fruitlets

    found = [f.detection for f in segment_fruitlets(view.left, disparity, view.rig, tag)]
    fruit_labels = {
        label: oid
        for label, oid in view.label_to_id.items()
        if oid in fruit_of and objects.get(oid) is not None and objects[oid].kind == "fruitlet"
    }
    best: dict[int, tuple[int, int]] = {}  # object id -> (overlap, detection index)
    owner: list[int | None] = []
    for k, det in enumerate(found):
        x0, y0 = det.origin
        hh, ww = det.mask.shape
        labels = view.instance_mask[y0 : y0 + hh, x0 : x0 + ww][
            det.mask[: view.instance_mask.shape[0] - y0, : view.instance_mask.shape[1] - x0]
        ]
        values, counts = np.unique(labels[labels > 0], return_counts=True)
        choice = None
        for label, count in sorted(zip(values.tolist(), counts.tolist(), strict=True), key=lambda x: -x[1]):
            if label in fruit_labels and count >= 0.5 * det.area_px:
                choice = fruit_labels[label]
                if count > best.get(choice, (0, -1))[0]:
                    best[choice] = (count, k)
            break
        owner.append(choice)
    out = []
    for k, det in enumerate(found):
        oid = owner[k]
        if oid is not None and best[oid][1] == k:
            out.append((det, fruit_of[oid], bool(objects[oid].target)))
        else:  # a false positive or a second detection of one fruit: a fruit of its own
            out.append((det, -int(rng.integers(1, 2**62)), False))
    return out


# --------------------------------------------------------------------------- compact records


@dataclass
class CaptureRecord:
    """A labelled capture cropped around its nodes (for training sets kept in memory and on disk).

    ``image``, ``disparity`` and ``labels`` (detection index + 1, 0 elsewhere) cover the crop
    whose top-left pixel is ``offset`` in the capture; detections and the tag are in crop pixels.
    """

    day: str
    capture: str
    tag_id: int
    season: str
    image_width: int
    offset: tuple[int, int]
    image: np.ndarray
    disparity: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    in_cluster: np.ndarray
    centres: np.ndarray
    fruit_id: np.ndarray
    target: np.ndarray
    tag_corners: np.ndarray
    tag_center: np.ndarray
    _detections: list[FruitletDetection] | None = field(default=None, repr=False)

    @property
    def tag(self) -> TagDetection:
        return TagDetection(self.tag_id, self.tag_corners, self.tag_center, 0, 100.0)

    @property
    def detections(self) -> list[FruitletDetection]:
        if self._detections is None:
            out = []
            for k in range(len(self.scores)):
                m = self.labels == k + 1
                out.append(
                    FruitletDetection.from_full_mask(m, float(self.scores[k]), bool(self.in_cluster[k]))
                )
            self._detections = out
        return self._detections

    def nodes(self, config: Any, augment: Any = None) -> Any:
        """:func:`~.features.node_arrays` of the record."""
        return node_arrays(
            self.image,
            self.disparity,
            self.detections,
            self.tag,
            self.centres,
            visual_size=config.visual_size,
            positional_size=config.positional_size,
            visual_context=config.visual_context,
            augment=augment,
            image_width=self.image_width,
        )

    @property
    def key(self) -> tuple[str, str]:
        return (self.day, self.capture)


def record_from_labelled(
    lab: LabelledCapture, season: str, *, margin: float = NODE_WINDOW_MARGIN
) -> CaptureRecord:
    """Crop a labelled capture around its tag and detections (:func:`~.features.node_window`)."""
    obs = lab.obs
    h, w = obs.image.shape[:2]
    x0, y0, x1, y1 = node_window(obs.detections, obs.tag, (h, w), margin=margin)
    labels = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    for k, det in enumerate(obs.detections):
        labels[det.full_mask((h, w))[y0:y1, x0:x1]] = k + 1
    shift = np.array([x0, y0], dtype=np.float64)
    return CaptureRecord(
        day=obs.day.isoformat(),
        capture=obs.capture,
        tag_id=obs.tag_id,
        season=season,
        image_width=w,
        offset=(x0, y0),
        image=np.ascontiguousarray(obs.image[y0:y1, x0:x1]),
        disparity=np.ascontiguousarray(obs.disparity[y0:y1, x0:x1], dtype=np.float32),
        labels=labels,
        scores=np.array([d.score for d in obs.detections], dtype=np.float64),
        in_cluster=np.array([d.in_cluster for d in obs.detections], dtype=bool),
        centres=np.asarray(obs.centres_tag_m, dtype=np.float64).reshape(-1, 3),
        fruit_id=lab.fruit_id,
        target=lab.target,
        tag_corners=obs.tag.corners_px - shift,
        tag_center=obs.tag.center_px - shift,
    )


_RECORD_ARRAYS = (
    "image",
    "disparity",
    "labels",
    "scores",
    "in_cluster",
    "centres",
    "fruit_id",
    "target",
    "tag_corners",
    "tag_center",
)


def save_records(path: Path, records: Sequence[CaptureRecord], meta: dict[str, Any]) -> None:
    """One ``.npz`` (compressed, no pickles) of a season's records, written atomically."""
    arrays: dict[str, np.ndarray] = {}
    heads = []
    for k, r in enumerate(records):
        heads.append(
            {
                "day": r.day,
                "capture": r.capture,
                "tag_id": r.tag_id,
                "season": r.season,
                "image_width": r.image_width,
                "offset": list(r.offset),
            }
        )
        for name in _RECORD_ARRAYS:
            arrays[f"{k}/{name}"] = getattr(r, name)
    arrays["header"] = np.frombuffer(json.dumps({"meta": meta, "records": heads}).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)


def load_records(path: Path) -> tuple[list[CaptureRecord], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as data:
        header = json.loads(data["header"].tobytes().decode())
        out = []
        for k, h in enumerate(header["records"]):
            arrs = {name: data[f"{k}/{name}"] for name in _RECORD_ARRAYS}
            out.append(
                CaptureRecord(
                    day=h["day"],
                    capture=h["capture"],
                    tag_id=int(h["tag_id"]),
                    season=h["season"],
                    image_width=int(h["image_width"]),
                    offset=tuple(h["offset"]),
                    **arrs,
                )
            )
    return out, header["meta"]


# --------------------------------------------------------------------------- seasons -> records


@dataclass(frozen=True)
class SeasonSpec:
    """One simulated season of the training set."""

    seed: int
    n_clusters: int
    days: tuple[str, ...]
    width: int
    height: int
    levels: SeasonLevels = DEFAULT_LEVELS
    noise: DetectionNoise | NoiseMix = DetectionNoise()
    detector: str = "truth"
    disparity: str = "sgbm"
    sgbm_band: tuple[float, float] = SGBM_BAND

    def key(self) -> str:
        text = json.dumps(
            {
                "v": DATASET_VERSION,
                "seed": self.seed,
                "n": self.n_clusters,
                "days": list(self.days),
                "size": [self.width, self.height],
                "levels": self.levels.to_dict(),
                "noise": asdict(self.noise),
                "simulator": simulator_fingerprint(),
                **({"detector": self.detector} if self.detector != "truth" else {}),
                "disparity": self.disparity,
                **(
                    {"sgbm_band": list(self.sgbm_band)}
                    if self.disparity == "sgbm" and tuple(self.sgbm_band) != LEGACY_SGBM_BAND
                    else {}
                ),
            },
            sort_keys=True,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def labelled_season(spec: SeasonSpec) -> Iterator[LabelledCapture]:
    """The labelled captures of one simulated season (captures whose tag is not found are left out)."""
    from smallcrop_pipelines.sim.season import iter_fruitlet_season

    rng = np.random.default_rng([spec.seed, 77])
    caps = iter_fruitlet_season(
        n_clusters=spec.n_clusters,
        days=spec.days,
        seed=spec.seed,
        width=spec.width,
        height=spec.height,
        levels=spec.levels,
    )
    mix = np.random.default_rng([spec.seed, 78]) if isinstance(spec.noise, NoiseMix) else None
    for cap in caps:
        noise = spec.noise.pick(mix) if mix is not None else spec.noise
        lab = labelled_capture(cap, rng, noise, spec.detector, spec.disparity, tuple(spec.sgbm_band))
        if lab is not None:
            yield lab


def season_records(spec: SeasonSpec, cache_dir: str | os.PathLike[str] | None = None) -> list[CaptureRecord]:
    """The records of one season, from ``cache_dir`` when cached there (else simulated and cached)."""
    path = None if cache_dir is None else Path(cache_dir) / f"season_{spec.seed}_{spec.key()}.npz"
    if path is not None and path.is_file():
        return load_records(path)[0]
    records = [record_from_labelled(lab, f"{spec.seed}") for lab in labelled_season(spec)]
    if path is not None:
        save_records(path, records, {"seed": spec.seed, "key": spec.key()})
    return records


def training_pairs(records: Sequence[CaptureRecord]) -> list[tuple[int, int]]:
    """Index pairs (earlier, later) of records of the same season and tag on different days."""
    groups: dict[tuple[str, int], list[int]] = {}
    for k, r in enumerate(records):
        groups.setdefault((r.season, r.tag_id), []).append(k)
    pairs = []
    for idx in groups.values():
        idx = sorted(idx, key=lambda k: records[k].key)
        for i, a in enumerate(idx):
            for b in idx[i + 1 :]:
                if records[a].day != records[b].day:
                    pairs.append((a, b))
    return pairs


def truth_partners(
    fruit_a: np.ndarray, target_a: np.ndarray, fruit_b: np.ndarray, target_b: np.ndarray
) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Truth over target-cluster detections: matches (a, b), unmatched of A, unmatched of B.

    Indices are positions in the given arrays; a target detection is matched to the detection of
    the same fruit in the other capture (whatever that one's class), unmatched when its fruit is
    not detected there.
    """
    pos_b = {int(f): j for j, f in enumerate(fruit_b)}
    pos_a = {int(f): i for i, f in enumerate(fruit_a)}
    matches, ua, ub = [], [], []
    for i, f in enumerate(fruit_a):
        if not target_a[i]:
            continue
        j = pos_b.get(int(f))
        if j is None:
            ua.append(i)
        else:
            matches.append((i, j))
    for j, f in enumerate(fruit_b):
        if target_b[j] and int(f) not in pos_a:
            ub.append(j)
    return matches, ua, ub


# --------------------------------------------------------------------------- standard season sets

#: Capture days of the training seasons: the thesis's Day 1, 4, 6 and 8.
SEASON_DAYS = ("2024-05-18", "2024-05-21", "2024-05-23", "2024-05-25")
#: Between the simulator's defaults and :data:`HARD_LEVELS`.
MEDIUM_LEVELS = SeasonLevels(
    fruit_move_std_m=0.0013,
    plant_move_std_m=0.003,
    p_abscise=0.8,
    slow_fraction=(0.25, 0.45),
    occluding_leaves=(1, 5),
)
LEVELS = {"default": DEFAULT_LEVELS, "medium": MEDIUM_LEVELS, "hard": HARD_LEVELS}


def season_specs(
    first_seed: int,
    count: int,
    *,
    n_clusters: int = 4,
    days: Sequence[str] = SEASON_DAYS,
    width: int = 640,
    height: int = 480,
    level_cycle: Sequence[str] = ("default", "default", "medium", "hard"),
    noise: DetectionNoise | NoiseMix = DetectionNoise(),
    detector: str = "truth",
    disparity: str = "sgbm",
    sgbm_band: tuple[float, float] = SGBM_BAND,
) -> list[SeasonSpec]:
    """``count`` seasons with seeds ``first_seed, first_seed + 1, ...``; season ``k`` has the levels
    ``level_cycle[k % len(level_cycle)]`` (names of :data:`LEVELS`)."""
    out = []
    for k in range(count):
        name = level_cycle[k % len(level_cycle)]
        if name not in LEVELS:
            raise ValueError(f"unknown levels {name!r} (known: {', '.join(LEVELS)})")
        out.append(
            SeasonSpec(
                first_seed + k,
                n_clusters,
                tuple(days),
                width,
                height,
                LEVELS[name],
                noise,
                detector,
                disparity,
                tuple(sgbm_band),
            )
        )
    return out


def build_records(
    specs: Sequence[SeasonSpec],
    cache_dir: str | os.PathLike[str] | None,
    log: Any = None,
) -> list[CaptureRecord]:
    """The records of several seasons (each cached in ``cache_dir``), in order."""
    out: list[CaptureRecord] = []
    for k, spec in enumerate(specs):
        recs = season_records(spec, cache_dir)
        out.extend(recs)
        if log is not None:
            log(f"season {k + 1}/{len(specs)} (seed {spec.seed}): {len(recs)} captures")
    return out
