"""Simulated fruitlet seasons: persistent clusters that grow, move and drop fruit over days.

:func:`simulate_fruitlet_season` builds on :func:`~smallcrop_pipelines.sim.generate.random_plant_scene`:
one persistent plant per cluster (a target cluster of 2–6 fruitlets from one spur, always a
neighbouring non-target cluster, leaves, a branch, a tag36h11 AprilTag of 2–4 cm with an id
distinct per cluster, flash lighting), then per fruit a stable id, a day-1 equatorial diameter
of ~4.5–6.5 mm and a growth rate (normal 0.3–0.55 mm/day; 20–35 % of each cluster's fruit are
slow growers at 0–0.1 mm/day, and some slow growers abscise: absent from their abscission day
on).

Colours (:func:`_recolour`): apple fruitlets at thinning time are light green, a little yellower
and paler than the leaves, matte, sometimes with a reddish blush. Per cluster a leaf colour is
drawn (dark to light greens) and a fruit colour relative to it (yellower, paler, lighter, at
least :data:`MIN_FRUIT_LEAF_DELTA_E` away); every leaf and fruit varies around them. Across
seeds the fruit and leaf colour ranges overlap, so no fixed colour threshold separates them;
a human tells them apart by shape, sphere shading and a slightly different hue/brightness.
The backdrop is nothing (a flash photo at night), a grey card or a dim foliage-green wall, of
any brightness; the ambient light varies per capture (:data:`AMBIENT`).

Per day each fruitlet mesh is the scene's ellipsoid scaled about its stalk end (so a grown
fruit never leaves the space the scene reserved for it; the equatorial diameter scales with
it and is the truth), the whole plant and tag move by a few mm, each fruit by a little more,
0–4 extra leaves near the spur are allowed to hide fruit, and a hand-held camera pose is
drawn at 0.2–0.35 m (``distance_m``) looking at the cluster with the tag fully in view. Writes
``ROOT/rig.yaml``, ``ROOT/fruitlets/<day>/<capture>/{left.png,right.png,meta.yaml}`` (capture
names ``c000``… are shuffled per day and carry no cluster identity; no ``pose.txt``: the
camera is hand-held) and the truth ``TRUTH/fruitlets.csv`` (CONTRACTS.md §5) plus
``TRUTH/fruitlet_growth.csv`` (per fruit: day-1 diameter, rate, abscission day).

Wind (per-plant and per-fruit daily motion), falls (share of slow growers, abscission
probability) and occlusion (extra leaves) are a :class:`SeasonLevels` passed to
:func:`simulate_fruitlet_season` / :func:`iter_fruitlet_season`; its defaults are the module
constants :data:`FRUIT_MOVE_STD_M`, :data:`PLANT_MOVE_STD_M`, :data:`P_ABSCISE`,
:data:`SLOW_FRACTION` and :data:`OCCLUDING_LEAVES` (the numbers above).

Season length: growth is linear and has no size limit (a 40-day season ends at up to ~28 mm).
The base scene reserves, for every fruit, the largest diameter a fast grower reaches on the
last day (:data:`RESERVE_SPREAD`), so long seasons spread a cluster's fruit further apart, and a
cluster whose drawn fruit do not all fit at that size holds fewer of them: a scene-geometry
limit, measured on 30 clusters: 2–6 fruit per target cluster for a 1-week season, 2–5 for
40 days, 2–3 for 90 days (neighbouring clusters can then be down to one fruit).

``visible_fraction`` = visible pixels of the fruit in the left instance mask / pixels of the
same fruit mesh ray cast alone with the same pixel-centre rays (only over its projected
bounding box), so it is exactly 1 for an unoccluded fruit fully inside the image.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

from smallcrop_pipelines.capture.frames import write_image
from smallcrop_pipelines.capture.rig import encoded_rgb, normalise_encoding, save_rig
from smallcrop_pipelines.sim.apriltag import N_IDS
from smallcrop_pipelines.sim.generate import (
    DEFAULT_BASELINE_M,
    _Builder,
    _cone_direction,
    _leaf,
    _tag_visible,
    default_camera,
    random_plant_scene,
)
from smallcrop_pipelines.sim.geometry import look_at, pose, rotation_matrix
from smallcrop_pipelines.sim.render import RenderedView, Renderer, project_points
from smallcrop_pipelines.sim.scene import Mesh, Scene, SceneObject, TagSpec

#: Columns of ``TRUTH/fruitlets.csv`` (CONTRACTS.md §5).
FRUITLET_TRUTH_COLUMNS = (
    "day",
    "capture",
    "fruit_id",
    "tag_id",
    "in_cluster",
    "u_px",
    "v_px",
    "diameter_mm",
    "visible_fraction",
)
#: Columns of ``TRUTH/fruitlet_growth.csv``: one row per simulated fruit.
GROWTH_TRUTH_COLUMNS = (
    "fruit_id",
    "tag_id",
    "in_cluster",
    "diameter_day1_mm",
    "rate_mm_per_day",
    "slow",
    "abscission_day",
)
DAY1_DIAMETER_MM = (4.5, 6.5)
NORMAL_RATE_MM_PER_DAY = (0.3, 0.55)
SLOW_RATE_MM_PER_DAY = (0.0, 0.1)
SLOW_FRACTION = (0.2, 0.35)
#: Probability that a slow grower abscises (on a random later day) when there is a later day.
P_ABSCISE = 0.6
PLANT_MOVE_STD_M = 0.0015
FRUIT_MOVE_STD_M = 0.0005
#: The hand-held camera's distance to the cluster, m (drawn per capture; the thesis's).
DISTANCE_M = (0.2, 0.35)
#: Distances the simulator accepts for ``distance_m``, m.
DISTANCE_LIMITS_M = (0.05, 3.0)
#: Most captures of one cluster per day the simulator writes (``captures_per_cluster``).
MAX_PER_CLUSTER = 8
#: Room reserved per fruit: its diameter in the base scene is d_max … RESERVE_SPREAD · d_max
#: (d_max: the largest diameter any fruit reaches on the season's last day).
RESERVE_SPREAD = 1.1
#: Black-border width of each cluster's tag, metres (drawn per cluster).
TAG_SIZE_M = (0.02, 0.04)
#: Leaves per cluster placed near the spur where they may hide fruit (inclusive range).
OCCLUDING_LEAVES = (0, 4)
#: Share of the flash's head-on irradiance at the working distance that the ambient light adds
#: (dusk to overcast day), drawn per capture.
AMBIENT = (0.03, 0.2)
#: A cluster's leaf colour (HSV: hue in degrees, saturation, value): apple leaves from dark
#: to light green.
LEAF_HSV = ((85.0, 135.0), (0.5, 0.85), (0.3, 0.6))
#: A cluster's fruit colour relative to its leaves: hue shift towards yellow (degrees),
#: saturation and value factors. Fruitlets at thinning time are light green, a little yellower
#: and paler than the leaves; across seeds the two colour ranges overlap (no fixed threshold
#: separates them), within a cluster the fruit stay a little different.
FRUIT_FROM_LEAF = ((-28.0, -6.0), (0.55, 0.9), (1.1, 1.6))
#: Least CIE76 colour difference between a cluster's fruit and leaf colours (before the
#: per-object jitter): a human tells them apart by a slightly different hue or brightness.
MIN_FRUIT_LEAF_DELTA_E = 10.0
#: Per-object jitter (std) of hue (degrees), saturation and value around the cluster's colour.
LEAF_JITTER = (6.0, 0.06, 0.07)
FRUIT_JITTER = (4.0, 0.05, 0.05)
#: A young leaf: yellower and lighter (hue shift, value added), with this probability.
P_YOUNG_LEAF = 0.25
#: Per cluster, the probability that a fruit has a reddish blush is drawn from this range.
P_BLUSH = (0.0, 0.5)
_BLUSH_RGB = np.array([0.62, 0.24, 0.14])
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SeasonLevels:
    """Wind, falls and occlusion of a simulated season (defaults: the simulator's, the module
    constants of the same names).

    Attributes:
        fruit_move_std_m: per-fruit daily displacement std per axis, on top of the plant's.
        plant_move_std_m: whole-plant daily displacement std per axis (moves the tag too).
        p_abscise: probability that a slow grower abscises (on a random later day).
        slow_fraction: range of the share of slow growers per cluster.
        occluding_leaves: inclusive range of extra leaves near the spur that may hide fruit.
    """

    fruit_move_std_m: float = FRUIT_MOVE_STD_M
    plant_move_std_m: float = PLANT_MOVE_STD_M
    p_abscise: float = P_ABSCISE
    slow_fraction: tuple[float, float] = SLOW_FRACTION
    occluding_leaves: tuple[int, int] = OCCLUDING_LEAVES

    def __post_init__(self) -> None:
        lo, hi = self.slow_fraction
        leaves_lo, leaves_hi = self.occluding_leaves
        if self.fruit_move_std_m < 0 or self.plant_move_std_m < 0:
            raise ValueError("fruit_move_std_m and plant_move_std_m must be >= 0")
        if not 0.0 <= self.p_abscise <= 1.0:
            raise ValueError(f"p_abscise must be in [0, 1] (got {self.p_abscise})")
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"slow_fraction must be 0 <= low <= high <= 1 (got {self.slow_fraction})")
        if not 0 <= leaves_lo <= leaves_hi or int(leaves_lo) != leaves_lo or int(leaves_hi) != leaves_hi:
            raise ValueError(
                f"occluding_leaves must be integers 0 <= low <= high (got {self.occluding_leaves})"
            )

    def to_dict(self) -> dict[str, object]:
        return {
            "fruit_move_std_m": self.fruit_move_std_m,
            "plant_move_std_m": self.plant_move_std_m,
            "p_abscise": self.p_abscise,
            "slow_fraction": list(self.slow_fraction),
            "occluding_leaves": list(self.occluding_leaves),
        }


#: The simulator's default levels.
DEFAULT_LEVELS = SeasonLevels()


@dataclass(frozen=True)
class FruitGrowth:
    """Truth of one simulated fruit over the season."""

    fruit_id: int
    object_id: int  # index of the fruitlet object in its cluster's scene
    in_cluster: bool
    diameter_day1_mm: float
    rate_mm_per_day: float
    slow: bool
    abscission_day: dt.date | None

    def diameter_mm(self, day: dt.date, day1: dt.date) -> float:
        return self.diameter_day1_mm + self.rate_mm_per_day * (day - day1).days

    def present(self, day: dt.date) -> bool:
        return self.abscission_day is None or day < self.abscission_day


def _as_days(days: Sequence[str | dt.date]) -> list[dt.date]:
    out = sorted({d if isinstance(d, dt.date) else dt.date.fromisoformat(str(d)) for d in days})
    if not out:
        raise ValueError("days must not be empty")
    return out


def _growth(
    scene: Scene,
    rng: np.random.Generator,
    days: list[dt.date],
    first_id: int,
    levels: SeasonLevels = DEFAULT_LEVELS,
) -> list[FruitGrowth]:
    """Growth models of the scene's fruitlets (cluster 0 = target, 1 = neighbour)."""
    out: list[FruitGrowth] = []
    fid = first_id
    for cluster in (0, 1):
        fruit = [o for o in scene.fruitlets if o.cluster == cluster]
        n_slow = int(round(rng.uniform(*levels.slow_fraction) * len(fruit)))
        slow = set(rng.choice(len(fruit), size=n_slow, replace=False).tolist()) if n_slow else set()
        for k, obj in enumerate(fruit):
            is_slow = k in slow
            rate = rng.uniform(*(SLOW_RATE_MM_PER_DAY if is_slow else NORMAL_RATE_MM_PER_DAY))
            d1 = rng.uniform(*DAY1_DIAMETER_MM)
            absc = None
            if is_slow and len(days) > 1 and rng.random() < levels.p_abscise:
                absc = days[int(rng.integers(1, len(days)))]
            out.append(FruitGrowth(fid, obj.id, cluster == 0, float(d1), float(rate), is_slow, absc))
            fid += 1
    return out


def _extra_leaves(scene: Scene, rng: np.random.Generator, n: int) -> tuple[SceneObject, ...]:
    """Up to ``n`` leaves near the target cluster that may hide fruit (not the tag: a leaf that
    would hide any of it from the scene's starting camera is not added)."""
    fruit = [o for o in scene.fruitlets if o.cluster == 0]
    spur = np.mean([o.centre_m for o in fruit], axis=0) + _UP * 0.01
    tag = scene.tags[0]
    b = _Builder()
    b.objects = list(scene.objects)
    eye = scene.camera_start[:3, 3]
    for _ in range(10 * n):
        if len(b.objects) - len(scene.objects) >= n:
            break
        before = len(b.objects)
        _leaf(b, rng, spur, eye, [(tag.T_world_tag[:3, 3], tag.total_size_m * 0.75)])
        if len(b.objects) > before and not _tag_visible(
            replace(scene, objects=tuple(b.objects)), scene.camera_start
        ):
            del b.objects[before:]
    return tuple(b.objects[len(scene.objects) :])


def _hsv_rgb(h_deg: float, s: float, v: float) -> np.ndarray:
    import colorsys

    return np.array(
        colorsys.hsv_to_rgb((h_deg % 360.0) / 360.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    )


def _delta_e(rgb_a: np.ndarray, rgb_b: np.ndarray) -> float:
    """CIE76 colour difference of two RGB colours in [0, 1] (sRGB-like, as OpenCV converts)."""
    import cv2

    lab = cv2.cvtColor(np.array([[rgb_a, rgb_b]], dtype=np.float32), cv2.COLOR_RGB2Lab)[0]
    return float(np.linalg.norm(lab[0] - lab[1]))


def _jitter(hsv: tuple[float, float, float], std: tuple[float, float, float], rng) -> tuple[float, ...]:
    return tuple(float(x + rng.normal(0.0, sd)) for x, sd in zip(hsv, std, strict=True))


def _recolour(scene: Scene, rng: np.random.Generator) -> Scene:
    """The scene with fruit, leaf and backdrop colours of an apple cluster at thinning time.

    Per cluster a leaf colour is drawn from :data:`LEAF_HSV` and a fruit colour relative to it
    (:data:`FRUIT_FROM_LEAF`: yellower, paler, lighter); every leaf and fruit then varies
    around them (:data:`LEAF_JITTER`, :data:`FRUIT_JITTER`; some leaves are young, yellower
    ones), some fruit get a reddish blush on one side, and the neighbouring cluster's fruit are
    a little off the target's. The backdrop board (when the scene has one) becomes either a grey
    card or a dim foliage-green wall, of any brightness. Geometry is unchanged.
    """
    leaf_hsv = tuple(float(rng.uniform(*r)) for r in LEAF_HSV)
    for _ in range(100):  # a fruit colour at least MIN_FRUIT_LEAF_DELTA_E from the leaves'
        dh, fs, fv = (float(rng.uniform(*r)) for r in FRUIT_FROM_LEAF)
        fruit = (leaf_hsv[0] + dh, leaf_hsv[1] * fs, min(0.95, leaf_hsv[2] * fv))
        if _delta_e(_hsv_rgb(*fruit), _hsv_rgb(*leaf_hsv)) >= MIN_FRUIT_LEAF_DELTA_E:
            break
    fruit_hsv = {0: fruit}
    fruit_hsv[1] = _jitter(fruit_hsv[0], (3.0, 0.03, 0.03), rng)
    p_blush = float(rng.uniform(*P_BLUSH))
    backdrop = "grey" if rng.random() < 0.5 else "foliage"
    objects = []
    for obj in scene.objects:
        mesh = obj.mesh
        if obj.kind == "leaf":
            h, sat, val = _jitter(leaf_hsv, LEAF_JITTER, rng)
            if rng.random() < P_YOUNG_LEAF:
                h, val = h - rng.uniform(8.0, 20.0), val + rng.uniform(0.05, 0.15)
            colors = np.broadcast_to(_hsv_rgb(h, sat, val), mesh.vertices_m.shape)
        elif obj.kind == "fruitlet":
            rgb = _hsv_rgb(*_jitter(fruit_hsv[obj.cluster or 0], FRUIT_JITTER, rng))
            colors = np.broadcast_to(rgb, mesh.vertices_m.shape).copy()
            blush = rng.random() < p_blush
            strength, direction = rng.uniform(0.2, 0.6), rng.normal(size=3)
            if blush:
                rel = mesh.vertices_m - obj.centre_m
                rel /= np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-12)
                w = (np.clip(rel @ (direction / np.linalg.norm(direction)), 0, 1) ** 2)[:, None] * strength
                colors = colors * (1 - w) + _BLUSH_RGB * w
        elif obj.kind == "other":
            if backdrop == "grey":
                grey = rng.uniform(0.04, 0.7)
                rgb = grey * np.array([rng.uniform(0.85, 1.1), rng.uniform(0.9, 1.1), rng.uniform(0.8, 1.05)])
            else:
                rgb = _hsv_rgb(*_jitter(leaf_hsv, LEAF_JITTER, rng)) * rng.uniform(0.2, 0.9)
            colors = np.broadcast_to(rgb, mesh.vertices_m.shape)
        else:
            objects.append(obj)
            continue
        new = Mesh(mesh.vertices_m, mesh.triangles, np.round(np.clip(colors, 0, 1) * 255).astype(np.uint8))
        objects.append(replace(obj, mesh=new))
    return Scene(scene.camera, scene.camera_start, tuple(objects), scene.tags, scene.T_world_base)


def _day_scene(
    base: Scene,
    growth: list[FruitGrowth],
    day: dt.date,
    day1: dt.date,
    rng: np.random.Generator,
    levels: SeasonLevels = DEFAULT_LEVELS,
) -> tuple[Scene, dict[int, FruitGrowth]]:
    """The cluster's scene on ``day``: grown, moved, abscised fruit (and their pedicels) removed."""
    by_obj = {g.object_id: g for g in growth}
    plant_move = rng.normal(0.0, levels.plant_move_std_m, 3)
    objects: list[SceneObject] = []
    present: dict[int, FruitGrowth] = {}
    drop_stem_of: set[int] = set()
    for k, obj in enumerate(base.objects):
        if obj.kind == "fruitlet":
            g = by_obj[obj.id]
            if not g.present(day):
                drop_stem_of.add(k + 1)  # generate._cluster adds each pedicel right after its fruit
                continue
            v = obj.mesh.vertices_m
            attach = obj.centre_m + 0.9 * (v[0] - obj.centre_m)  # vertex 0: the stalk-end pole
            s = g.diameter_mm(day, day1) / obj.diameter_mm
            move = plant_move + rng.normal(0.0, levels.fruit_move_std_m, 3)
            centre = attach + s * (obj.centre_m - attach) + move
            mesh = Mesh(attach + s * (v - attach) + move, obj.mesh.triangles, obj.mesh.colors)
            objects.append(
                SceneObject(
                    obj.mesh_path,
                    obj.kind,
                    obj.id,
                    mesh,
                    cluster=obj.cluster,
                    target=obj.target,
                    diameter_mm=g.diameter_mm(day, day1),
                    centre_m=centre,
                )
            )
            present[obj.id] = g
        elif k in drop_stem_of and obj.kind == "stem":
            continue
        elif obj.kind == "other":  # the background board stays
            objects.append(obj)
        else:
            objects.append(
                SceneObject(
                    obj.mesh_path,
                    obj.kind,
                    obj.id,
                    obj.mesh.translated(plant_move),
                    cluster=obj.cluster,
                    target=obj.target,
                    centre_m=obj.centre_m + plant_move,
                )
            )
    tag = base.tags[0]
    T_tag = tag.T_world_tag.copy()
    T_tag[:3, 3] += plant_move
    tags = (TagSpec(tag.tag_id, tag.size_m, T_tag, tag.family),)
    return Scene(base.camera, base.camera_start, tuple(objects), tags, base.T_world_base), present


#: Half-angles (degrees) of the cones of viewing directions :func:`_hand_held_pose` tries in turn.
VIEW_CONES_DEG = (20, 35, 50)


def hand_held_distance_m(distance_m: Sequence[float]) -> tuple[float, float]:
    """``distance_m`` checked: two finite numbers ``lo <= hi`` within :data:`DISTANCE_LIMITS_M`.

    Raises:
        ValueError: naming the setting and the accepted range.
    """
    try:
        lo, hi = (float(v) for v in distance_m)
    except (TypeError, ValueError):
        raise ValueError(f"distance_m must be two numbers (near, far) in m (got {distance_m!r})") from None
    a, b = DISTANCE_LIMITS_M
    if not (math.isfinite(lo) and math.isfinite(hi) and a <= lo <= hi <= b):
        raise ValueError(f"distance_m must be near <= far within {a:g}..{b:g} m (got {lo:g}, {hi:g})")
    return lo, hi


def _hand_held_pose(
    scene: Scene,
    base_view: np.ndarray,
    rng: np.random.Generator,
    distance_m: tuple[float, float] = DISTANCE_M,
    max_tries: int = 60,
) -> np.ndarray:
    """A hand-held ``T_world_camera`` at ``distance_m`` (0.2–0.35 m) looking at the cluster with
    the tag in view.

    Viewing directions are drawn within 20° of the plant's ``base_view``; when a day's growth,
    sway or leaves hide the tag from all of ``max_tries`` of them, within 35°, then 50° (as a
    person would step aside to see the tag). The first cone draws exactly what it always did, so
    seasons that never needed a wider one are unchanged.
    """
    cam = scene.camera
    rig = cam.rig
    fruit = [o for o in scene.fruitlets if o.target]
    centres = np.array([o.centre_m for o in fruit]).reshape(-1, 3)
    cluster_centre = centres.mean(axis=0)
    tag = scene.tags[0]
    tag_centre = tag.T_world_tag[:3, 3]
    tag_half = tag.total_size_m / 2
    for cone_deg in VIEW_CONES_DEG:
        for _ in range(max_tries):
            view = _cone_direction(base_view, np.deg2rad(cone_deg), rng)
            aim = 0.5 * (cluster_centre + tag_centre) + rng.normal(0, 0.005, 3)
            axes = look_at(aim - view, aim, _UP)[:3, :3]
            dx, dy, _ = np.abs(axes.T @ (tag_centre - aim)) + tag_half * 1.45 + 0.004
            needed = max((dx + cam.baseline_m / 2) / (cam.width / 2 / cam.fx), dy / (cam.height / 2 / cam.fy))
            distance = float(np.clip(max(rng.uniform(*distance_m), needed), *distance_m))
            T = look_at(aim - view * distance, aim, _UP) @ pose(
                rotation_matrix([0, 0, 1], np.deg2rad(rng.uniform(-15, 15))), np.zeros(3)
            )
            T[:3, 3] -= T[:3, 0] * cam.baseline_m / 2
            uv, z = project_points(cluster_centre[None], T, rig)
            if not (np.all(z > 0) and 0 <= uv[0, 0] < rig.width and 0 <= uv[0, 1] < rig.height):
                continue
            if _tag_visible(scene, T):
                return T
    raise RuntimeError(
        f"no hand-held pose with the tag in view in {max_tries} tries per cone of {VIEW_CONES_DEG} degrees"
    )


def _silhouette_px(renderer_rig, mesh: Mesh, T: np.ndarray) -> int:
    """Pixels of the left image whose centre ray hits ``mesh`` cast alone (bounding box only)."""
    import cv2
    import open3d as o3d

    rig = renderer_rig
    uv, z = project_points(mesh.vertices_m, T, rig)
    if not np.all(z > 0):
        raise ValueError("a fruitlet crosses the camera plane")
    u0 = int(max(0, np.floor(uv[:, 0].min()) - 1))
    u1 = int(min(rig.width - 1, np.ceil(uv[:, 0].max()) + 1))
    v0 = int(max(0, np.floor(uv[:, 1].min()) - 1))
    v1 = int(min(rig.height - 1, np.ceil(uv[:, 1].max()) + 1))
    if u1 < u0 or v1 < v0:
        return 0
    uu, vv = np.meshgrid(
        (np.arange(u0, u1 + 1, dtype=np.float64) - rig.cx) / rig.fx,
        (np.arange(v0, v1 + 1, dtype=np.float64) - rig.cy) / rig.fy,
    )
    d = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 1, 3).astype(np.float32)
    dirs = cv2.transform(d, T[:3, :3]).reshape(-1, 3)  # as Renderer.cast does
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = T[:3, 3].astype(np.float32)
    rays[:, 3:] = dirs
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices_m, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
    )
    t = rc.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
    return int(np.count_nonzero(np.isfinite(t)))


def _rows(
    scene: Scene, view: RenderedView, present: dict[int, FruitGrowth], day: str, capture: str
) -> list[list[object]]:
    id_to_label = {v: k for k, v in view.label_to_id.items()}
    tag_id = scene.tags[0].tag_id
    fruit = scene.fruitlets
    uv, _ = project_points(
        np.array([o.centre_m for o in fruit]).reshape(-1, 3), view.T_world_camera, view.rig
    )
    rows = []
    for k, obj in enumerate(fruit):
        g = present[obj.id]
        visible = int(np.count_nonzero(view.instance_mask == id_to_label[obj.id]))
        alone = _silhouette_px(view.rig, obj.mesh, view.T_world_camera)
        frac = min(1.0, visible / alone) if alone else 0.0
        rows.append(
            [
                day,
                capture,
                g.fruit_id,
                tag_id,
                str(g.in_cluster).lower(),
                f"{uv[k, 0]:.3f}",
                f"{uv[k, 1]:.3f}",
                f"{obj.diameter_mm:.4f}",
                f"{frac:.4f}",
            ]
        )
    return rows


def _plants(
    n_clusters: int,
    days: Sequence[str | dt.date],
    seed: int,
    camera,
    levels: SeasonLevels = DEFAULT_LEVELS,
    distance_m: tuple[float, float] = DISTANCE_M,
) -> tuple[list[dt.date], list[tuple[Scene, list[FruitGrowth], np.ndarray]], np.ndarray]:
    """The season's days, per cluster (base scene, growth models, base view direction), tag ids."""
    if not 1 <= n_clusters <= N_IDS:
        raise ValueError(f"n_clusters must be in 1..{N_IDS} (got {n_clusters})")
    day_list = _as_days(days)
    day1 = day_list[0]
    span = (day_list[-1] - day1).days
    # the scene reserves room for the largest fruit of the season (every fruit is drawn at the
    # largest diameter a fast grower reaches by the last day, up to RESERVE_SPREAD more) and
    # scales each fruit down from it per day; there is no size limit, but long seasons reserve
    # more room per fruit, so a cluster may hold fewer fruit than drawn when they do not fit
    d_max = DAY1_DIAMETER_MM[1] + NORMAL_RATE_MM_PER_DAY[1] * span
    tag_ids = np.random.default_rng([seed, 5]).choice(N_IDS, size=n_clusters, replace=False)

    plants = []  # (base scene, growth, base view direction)
    next_id = 0
    for c in range(n_clusters):
        rng = np.random.default_rng([seed, c])
        vary = np.random.default_rng([seed, c, 8])
        base = random_plant_scene(
            rng,
            camera=camera,
            distance_m=distance_m,
            n_fruitlets=(2, 6),
            diameter_mm=(d_max, RESERVE_SPREAD * d_max),
            diameter_spread=(1.0, 1.0),
            tag_size_m=float(vary.uniform(*TAG_SIZE_M)),
            tag_id=int(tag_ids[c]),
            p_distractor=1.0,
        )
        n_extra = int(vary.integers(levels.occluding_leaves[0], levels.occluding_leaves[1] + 1))
        extra = _extra_leaves(base, np.random.default_rng([seed, c, 6]), n_extra)
        base = Scene(base.camera, base.camera_start, base.objects + extra, base.tags, base.T_world_base)
        base = _recolour(base, np.random.default_rng([seed, c, 7]))
        growth = _growth(base, np.random.default_rng([seed, c, 1]), day_list, next_id, levels)
        next_id += len(growth)
        plants.append((base, growth, base.camera_start[:3, 2].copy()))

    return day_list, plants, tag_ids


@dataclass(frozen=True, eq=False)
class SeasonCapture:
    """One simulated capture (truth and render, before anything is written)."""

    day: str
    capture: str
    scene: Scene
    view: RenderedView
    fruit_object_ids: dict[int, int]  # fruit_id -> object id in ``scene``
    rows: list[list[object]]  # its rows of ``fruitlets.csv``


def _captures(
    plants,
    day_list: list[dt.date],
    seed: int,
    levels: SeasonLevels = DEFAULT_LEVELS,
    distance_m: tuple[float, float] = DISTANCE_M,
    per_cluster: int = 1,
):
    day1 = day_list[0]
    n_clusters = len(plants)
    for di, day in enumerate(day_list):
        # capture k -> slot (cluster, view): slot s is cluster s // per_cluster, its view s % per_cluster
        order = np.random.default_rng([seed, 4, di]).permutation(n_clusters * per_cluster)
        day_text = day.isoformat()
        scenes: dict[int, tuple] = {}
        views_left: dict[int, int] = {}
        for k, slot in enumerate(order.tolist()):
            c, j = divmod(slot, per_cluster)
            base, growth, base_view = plants[c]
            if c not in scenes:  # the cluster's scene of the day, and its first view's pose
                rng = np.random.default_rng([seed, c, 2, di])
                scene, present = _day_scene(base, growth, day, day1, rng, levels)
                scenes[c] = (scene, present, _hand_held_pose(scene, base_view, rng, distance_m))
            scene, present, first = scenes[c]
            views_left[c] = views_left.get(c, per_cluster) - 1
            if not views_left[c]:  # its last view: the scene is not kept for the rest of the day
                del scenes[c]
            # the first view draws what a season of one capture per cluster draws; the others
            # (another step, another angle, minutes later: the same scene) their own streams
            stream = [seed, c] if j == 0 else [seed, c, 10 + j]
            T = (
                first
                if j == 0
                else _hand_held_pose(scene, base_view, np.random.default_rng([*stream, 2, di]), distance_m)
            )
            render_seed = int(np.random.SeedSequence([*stream, 3, di]).generate_state(1)[0])
            ambient = float(np.random.default_rng([*stream, 9, di]).uniform(*AMBIENT))
            view = Renderer(scene, ambient=ambient).render(T, np.random.default_rng(render_seed))
            name = f"c{k:03d}"
            ids = {g.fruit_id: oid for oid, g in present.items()}
            yield SeasonCapture(day_text, name, scene, view, ids, _rows(scene, view, present, day_text, name))


def captures_per_cluster_checked(value: object) -> int:
    """``captures_per_cluster`` checked: an integer in 1..:data:`MAX_PER_CLUSTER`.

    Raises:
        ValueError: naming the setting and the accepted range.
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, int | np.integer)
        or not 1 <= value <= MAX_PER_CLUSTER
    ):
        raise ValueError(f"captures_per_cluster must be an integer in 1..{MAX_PER_CLUSTER} (got {value!r})")
    return int(value)


def iter_fruitlet_season(
    *,
    n_clusters: int = 4,
    days: Sequence[str | dt.date],
    seed: int,
    width: int = 1440,
    height: int = 1080,
    levels: SeasonLevels = DEFAULT_LEVELS,
    fx: float | None = None,
    baseline_m: float = DEFAULT_BASELINE_M,
    distance_m: tuple[float, float] = DISTANCE_M,
    captures_per_cluster: int = 1,
) -> Iterator[SeasonCapture]:
    """The captures :func:`simulate_fruitlet_season` writes (same arguments and seed -> same
    captures), with their scenes and rendered views (masks, labels) for tests and evaluation."""
    camera = default_camera(width, height, fx=fx, baseline_m=baseline_m)
    distance_m = hand_held_distance_m(distance_m)
    per_cluster = captures_per_cluster_checked(captures_per_cluster)
    day_list, plants, _ = _plants(n_clusters, days, seed, camera, levels, distance_m)
    yield from _captures(plants, day_list, seed, levels, distance_m, per_cluster)


def simulate_fruitlet_season(
    root: str | Path,
    truth_dir: str | Path,
    *,
    n_clusters: int = 4,
    days: Sequence[str | dt.date],
    seed: int,
    width: int = 1440,
    height: int = 1080,
    levels: SeasonLevels = DEFAULT_LEVELS,
    encoding: str | float = "linear",
    fx: float | None = None,
    baseline_m: float = DEFAULT_BASELINE_M,
    distance_m: tuple[float, float] = DISTANCE_M,
    captures_per_cluster: int = 1,
) -> list[Path]:
    """Write a simulated fruitlet season (see the module docstring) and its truth.

    Args:
        root: the capture root (created; must lie outside ``truth_dir`` and vice versa).
        truth_dir: where ``fruitlets.csv`` and ``fruitlet_growth.csv`` go.
        n_clusters: clusters (1..587), each with its own tag id; ``captures_per_cluster`` captures
            (default one) per cluster per day.
        days: capture days (dates or ``YYYY-MM-DD``; sorted, duplicates dropped); the first is day 1.
        seed: same seed -> byte-identical files.
        width, height: image size in px (``fx`` scales with ``width`` unless given).
        fx, baseline_m: another lens (focal length, px) and rig (m) than the default camera's
            (:func:`~smallcrop_pipelines.sim.generate.default_camera`); the plants are drawn
            the same way, the hand-held camera steps back where a narrower lens needs it to keep
            the tag in view (within ``distance_m``).
        distance_m: range (m) of the hand-held camera's distance to the cluster, drawn per
            capture (default 0.2–0.35 m, the thesis's); 0.05..3 m.
        captures_per_cluster: captures of each cluster per day (1..8; CONTRACTS.md §3 allows
            several), each from its own hand-held pose, of the same scene; with 1 (the default)
            the season is the one it always was, and with more its first capture of each cluster
            and day is that season's capture (under another name: names are shuffled per day).
        levels: wind, falls and occlusion (:class:`SeasonLevels`; default: the simulator's).
        encoding: how the images are stored (``rig.yaml``'s ``encoding``): ``"linear"`` (the
            renderer's values, proportional to the light), or ``"srgb"`` / a γ, the renderer's
            8-bit values put through that camera curve
            (:func:`~smallcrop_pipelines.capture.rig.encoded_rgb`; the same scenes otherwise).

    Returns:
        The capture folders, day by day, in capture-name order.
    """
    root, truth_dir = Path(root), Path(truth_dir)
    r, t = root.resolve(), truth_dir.resolve()
    if r == t or t.is_relative_to(r) or r.is_relative_to(t):
        raise ValueError(f"truth_dir {truth_dir} must lie outside the capture root {root} (and vice versa)")
    encoding = normalise_encoding(encoding)
    camera = default_camera(width, height, fx=fx, baseline_m=baseline_m)
    distance_m = hand_held_distance_m(distance_m)
    per_cluster = captures_per_cluster_checked(captures_per_cluster)
    day_list, plants, tag_ids = _plants(n_clusters, days, seed, camera, levels, distance_m)
    root.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    save_rig(replace(camera.rig, encoding=encoding), root / "rig.yaml")
    folders: list[Path] = []
    rows: list[list[object]] = []
    for cap in _captures(plants, day_list, seed, levels, distance_m, per_cluster):
        folder = root / "fruitlets" / cap.day / cap.capture
        folder.mkdir(parents=True, exist_ok=True)
        write_image(folder / "left.png", encoded_rgb(cap.view.left, encoding))
        write_image(folder / "right.png", encoded_rgb(cap.view.right, encoding))
        meta = {"source": "smallcrop simulator (fruitlet season)", "day": cap.day}
        (folder / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=True), encoding="utf-8")
        folders.append(folder)
        rows.extend(cap.rows)

    with (truth_dir / "fruitlets.csv").open("w", encoding="utf-8", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(FRUITLET_TRUTH_COLUMNS)
        writer.writerows(rows)
    with (truth_dir / "fruitlet_growth.csv").open("w", encoding="utf-8", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(GROWTH_TRUTH_COLUMNS)
        for (_, growth, _), tag_id in zip(plants, tag_ids.tolist(), strict=True):
            for g in growth:
                writer.writerow(
                    [
                        g.fruit_id,
                        tag_id,
                        str(g.in_cluster).lower(),
                        f"{g.diameter_day1_mm:.4f}",
                        f"{g.rate_mm_per_day:.4f}",
                        str(g.slow).lower(),
                        "" if g.abscission_day is None else g.abscission_day.isoformat(),
                    ]
                )
    return folders
