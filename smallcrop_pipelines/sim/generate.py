"""A small, varied procedural plant-scene generator, and simulated capture roots.

This is the generic generator used by the demo and the stereo tests — not the fruitlet-season
simulator (growth over days, abscission, stable fruit ids), which builds on it later.

:func:`random_plant_scene` draws one scene: a cluster of 3–6 ellipsoidal fruitlets (5–25 mm) on
pedicels from a spur, sometimes a second (distractor) cluster further along the branch, a branch
(cylinder), 3–9 leaves (folded blades), an AprilTag (tag36h11, 3 cm) hung beside the target
cluster and facing the first camera roughly, and either a background board or nothing (a flash
photo at night). Sizes, colours, distances (0.2–0.35 m), view angles and roll all vary with the
random generator; the tag is guaranteed to be fully visible in both images of the first view.

:func:`simulate_captures` writes a capture root in the CONTRACTS.md §3 layout
(``ROOT/rig.yaml``, ``ROOT/fruitlets/<YYYY-MM-DD>/<capture>/{left.png,right.png,pose.txt,meta.yaml}``)
and the truth beside it (``TRUTH/captures.csv``, ``TRUTH/scenes/<day>__<capture>/``).

World frame: z up (gravity -z), metres; the arm base is the world origin; the camera looks
roughly along +x at plants about 0.6–0.8 m in front of the base.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from smallcrop_pipelines.capture.frames import read_pose, write_image, write_pose
from smallcrop_pipelines.capture.rig import save_rig
from smallcrop_pipelines.sim import shapes
from smallcrop_pipelines.sim.geometry import look_at, pose, rotation_matrix
from smallcrop_pipelines.sim.render import Renderer, project_points
from smallcrop_pipelines.sim.scene import (
    CameraSpec,
    Mesh,
    Scene,
    SceneObject,
    TagSpec,
    load_scene,
    save_scene,
)

#: Days of the thesis' fruitlet data set (Day 1, 4, 6, 8).
DEFAULT_DAYS = ("2021-05-18", "2021-05-21", "2021-05-23", "2021-05-25")
#: Columns of ``TRUTH/captures.csv``: one row per object and per tag of each capture.
CAPTURE_TRUTH_COLUMNS = (
    "capture",
    "day",
    "scene",
    "render_seed",
    "object_id",
    "kind",
    "cluster",
    "target",
    "tag_id",
    "x",
    "y",
    "z",
    "u_px",
    "v_px",
    "depth_m",
    "diameter_mm",
    "visible_px",
)
_UP = np.array([0.0, 0.0, 1.0])
#: Spread of the fruitlet diameters of one cluster around its growth stage.
_SPREAD = (0.8, 1.15)


#: The default camera's focal length at 1440 px wide, and its baseline.
DEFAULT_FX_PX, DEFAULT_BASELINE_M = 1750.0, 0.06


def default_camera(
    width: int = 1440, height: int = 1080, *, fx: float | None = None, baseline_m: float = DEFAULT_BASELINE_M
) -> CameraSpec:
    """The thesis-like flash stereo camera: 1440×1080 at fx = 1750 px, 6 cm baseline.

    Other sizes keep the field of view (``fx`` scales with ``width``) unless ``fx`` is given (px,
    another lens); ``baseline_m`` another rig. Both are checked: a camera the renderer and the
    pipeline cannot use (``fx`` under ``width / 8`` — a field of view over 150° — or above ``20
    width``; a baseline outside 5 mm .. 0.5 m) is refused naming the setting.
    """
    if width < 16 or height < 16:
        raise ValueError(f"camera width and height must be >= 16 px (got {width}x{height})")
    fx = DEFAULT_FX_PX * width / 1440.0 if fx is None else float(fx)
    if not (math.isfinite(fx) and width / 8 <= fx <= 20 * width):
        raise ValueError(f"camera fx must be {width / 8:g}..{20 * width:g} px for {width} px wide (got {fx})")
    if not (math.isfinite(baseline_m) and 0.005 <= baseline_m <= 0.5):
        raise ValueError(f"camera baseline_m must be 0.005..0.5 m (got {baseline_m})")
    return CameraSpec(width, height, fx, fx, width / 2.0, height / 2.0, float(baseline_m), 0.001)


# --------------------------------------------------------------------------- helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame_from_z(z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random rotation whose third column is ``z``."""
    z = _unit(np.asarray(z, dtype=np.float64))
    helper = _unit(rng.normal(size=3))
    while abs(helper @ z) > 0.95:
        helper = _unit(rng.normal(size=3))
    x = _unit(np.cross(helper, z))
    return np.stack([x, np.cross(z, x), z], axis=1)


def _colored(vertices: np.ndarray, triangles: np.ndarray, rgb: np.ndarray) -> Mesh:
    rgb = np.clip(np.broadcast_to(rgb, vertices.shape), 0.0, 1.0)
    return Mesh(vertices, triangles, np.round(rgb * 255.0).astype(np.uint8))


def _cone_direction(axis: np.ndarray, max_angle_rad: float, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector within ``max_angle_rad`` of ``axis`` (uniform on the cap)."""
    cos_max = np.cos(max_angle_rad)
    c = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0, 2 * np.pi)
    s = np.sqrt(1 - c * c)
    R = _frame_from_z(axis, rng)
    return R @ np.array([s * np.cos(phi), s * np.sin(phi), c])


class _Builder:
    def __init__(self) -> None:
        self.objects: list[SceneObject] = []

    def add(self, kind: str, mesh: Mesh, **truth: object) -> int:
        obj_id = len(self.objects)
        self.objects.append(SceneObject(f"meshes/{kind}_{obj_id:03d}.ply", kind, obj_id, mesh, **truth))
        return obj_id


def _stem(
    b: _Builder,
    start: np.ndarray,
    end: np.ndarray,
    radius_m: float,
    rgb: np.ndarray,
    rng: np.random.Generator,
    **truth: object,
) -> None:
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length < 1e-4:
        return
    v, f = shapes.cylinder(radius_m, length, n_around=10)
    R = _frame_from_z(axis, rng)
    b.add("stem", _colored(v @ R.T + start, f, rgb), **truth)


#: Largest polar/equatorial radius ratio of a simulated fruitlet (they are slightly elongated).
_MAX_ELONGATION = 1.2


def _cluster(
    b: _Builder,
    rng: np.random.Generator,
    spur: np.ndarray,
    n: int,
    stage_mm: float,
    cluster: int,
    target: bool,
    placed: list[tuple[np.ndarray, float]],
    diameter_mm: tuple[float, float] = (5.0, 25.0),
    spread: tuple[float, float] = _SPREAD,
) -> None:
    """Fruitlets on pedicels hanging from ``spur``; appends (centre, radius) to ``placed``.

    Each fruit's diameter is ``stage_mm`` times a factor drawn from ``spread``, clipped to the
    ``diameter_mm`` range the caller asked for (there is no size limit of its own).
    """
    base = np.array([rng.uniform(0.28, 0.55), rng.uniform(0.45, 0.75), rng.uniform(0.08, 0.25)])
    stem_rgb = np.array([rng.uniform(0.3, 0.45), rng.uniform(0.4, 0.55), rng.uniform(0.12, 0.22)])
    made = 0
    for _ in range(60 * n):
        if made == n:
            break
        d_mm = float(np.clip(stage_mm * rng.uniform(spread[0], spread[1]), *diameter_mm))
        r = d_mm / 2000.0
        direction = _cone_direction(-_UP, np.deg2rad(75), rng)
        pedicel = rng.uniform(0.008, 0.022)
        centre = spur + direction * (pedicel + r)
        bound = _MAX_ELONGATION * r  # bounding-sphere radius of the ellipsoid drawn below
        if any(np.linalg.norm(centre - c) < bound + rc + 0.0008 for c, rc in placed):
            continue
        placed.append((centre, bound))
        # equatorial radii (a >= b): the caliper diameter is 2a; polar axis along the pedicel
        # fruitlets in the thinning window are about round across and a little longer than wide
        a, bb, c = r, r * rng.uniform(0.92, 1.0), r * rng.uniform(0.95, _MAX_ELONGATION)
        v, f = shapes.ellipsoid((a, bb, c), n_lat=20, n_lon=40)
        R = _frame_from_z(-direction, rng)  # local +z (stalk end) towards the spur
        world = v @ R.T + centre
        rgb = np.clip(base + rng.normal(0, 0.04, 3), 0, 1)
        colors = np.broadcast_to(rgb, world.shape).copy()
        if rng.random() < 0.4:  # a reddish blush on one side
            blush_dir = _unit(rng.normal(size=3))
            w = np.clip((v / np.array([a, bb, c])) @ (R.T @ blush_dir), 0, 1)[:, None] ** 2
            colors = colors * (1 - 0.5 * w) + np.array([0.7, 0.2, 0.1]) * 0.5 * w
        b.add(
            "fruitlet",
            _colored(world, f, colors),
            cluster=cluster,
            target=target,
            diameter_mm=2000.0 * a,
            centre_m=centre,
        )
        _stem(
            b, centre + R[:, 2] * c * 0.9, spur, rng.uniform(0.0005, 0.0009), stem_rgb, rng, cluster=cluster
        )
        made += 1


def _leaf(
    b: _Builder,
    rng: np.random.Generator,
    attach: np.ndarray,
    camera_eye: np.ndarray,
    keep_clear: list[tuple[np.ndarray, float]],
) -> bool:
    """One leaf blade from ``attach``; refused (False) if it would hide a keep-clear sphere."""
    length = rng.uniform(0.04, 0.08)
    width = length * rng.uniform(0.35, 0.55)
    v, f = shapes.leaf(
        length, width, fold_m=width * rng.uniform(0.0, 0.15), curl_m=length * rng.uniform(-0.15, 0.15)
    )
    out = _unit(rng.normal(size=3) + np.array([0, 0, 0.3]))  # midrib direction, slightly upwards
    z = _frame_from_z(out, rng)[:, 0]  # a random blade normal perpendicular to the midrib
    R = np.stack([out, np.cross(z, out), z], axis=1)  # local +x (midrib) along `out`
    world = v @ R.T + attach + out * rng.uniform(0.005, 0.02)
    centre = world.mean(axis=0)
    # keep clear: no leaf point inside the view cylinder from the camera to a protected sphere
    for c, radius in keep_clear:
        ray = c - camera_eye
        L = np.linalg.norm(ray)
        u = ray / L
        rel = world - camera_eye
        along = rel @ u
        perp = np.linalg.norm(rel - along[:, None] * u, axis=1)
        if np.any((along < L) & (along > 0) & (perp < radius + 0.004)):
            return False
        if np.linalg.norm(centre - c) < radius + 0.004:
            return False
    rgb = np.array([rng.uniform(0.1, 0.3), rng.uniform(0.3, 0.55), rng.uniform(0.05, 0.15)])
    b.add("leaf", _colored(world, f, rgb))
    return True


def _tag_visible(scene: Scene, T_world_camera: np.ndarray) -> bool:
    """Whether the whole tag (a 9 × 9 grid over it, margin included) is in both images, unoccluded."""
    renderer = Renderer(scene, texture_contrast=0.0)
    tag = scene.tags[0]
    g = np.linspace(-0.49, 0.49, 9) * tag.total_size_m
    gx, gy = np.meshgrid(g, g)
    local = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    pts = local @ tag.T_world_tag[:3, :3].T + tag.T_world_tag[:3, 3]
    rig = scene.camera.rig
    margin = 4.0
    for eye in ("left", "right"):
        uv, z = project_points(pts, T_world_camera, rig, eye=eye)
        if np.any(z <= 0) or np.any(~np.isfinite(uv)):
            return False
        if np.any(uv[:, 0] < margin) or np.any(uv[:, 0] > rig.width - 1 - margin):
            return False
        if np.any(uv[:, 1] < margin) or np.any(uv[:, 1] > rig.height - 1 - margin):
            return False
        origin = T_world_camera[:3, 3] + (T_world_camera[:3, 0] * rig.baseline_m if eye == "right" else 0)
        t, surface = renderer.cast_rays(np.broadcast_to(origin, pts.shape), pts - origin)
        if np.any(surface != len(scene.objects)) or np.any(np.abs(t - 1.0) > 1e-3):
            return False
        # the pattern side must face the camera
        if (origin - tag.T_world_tag[:3, 3]) @ (-tag.T_world_tag[:3, 2]) <= 0:
            return False
    return True


# --------------------------------------------------------------------------- scenes


def random_plant_scene(
    rng: np.random.Generator,
    *,
    camera: CameraSpec | None = None,
    distance_m: tuple[float, float] = (0.2, 0.35),
    n_fruitlets: tuple[int, int] = (3, 6),
    diameter_mm: tuple[float, float] = (5.0, 25.0),
    tag_size_m: float = 0.03,
    tag_id: int | None = None,
    p_distractor: float = 0.5,
    p_board: float = 0.5,
    wind_std_m: float = 0.0,
    max_tries: int = 50,
    diameter_spread: tuple[float, float] = _SPREAD,
) -> Scene:
    """Draw one random plant scene (see the module docstring).

    Args:
        rng: the only source of randomness (same state -> same scene).
        camera: the camera spec (default :func:`default_camera`).
        distance_m: range of the first view's distance to the point it aims at.
        n_fruitlets: inclusive range of fruitlets in the target cluster.
        diameter_mm: range of the fruitlet diameters (each cluster has a growth stage; its
            fruitlets are ``diameter_spread`` times it, clipped to this range; any range works,
            there is no built-in size limit).
        tag_size_m: black-border width of the tag.
        tag_id: the tag's id (default: random in 0..586).
        p_distractor: probability of a second, non-target cluster.
        p_board: probability of a background board (else nothing behind the plant).
        wind_std_m: the scene's wind (per-view offset std).
        max_tries: redraws allowed to get a fully visible tag.
        diameter_spread: factors (low, high) between a cluster's stage and its fruit's
            diameters; ``diameter_mm[1] / diameter_mm[0]`` must be at least
            ``diameter_spread[1] / diameter_spread[0]`` for the stages to cover the range.

    Returns:
        A :class:`~smallcrop_pipelines.sim.scene.Scene`; truth (cluster, target, diameter_mm,
        centre) is set on the objects: the target cluster is 0, the distractor 1.

    Raises:
        RuntimeError: no layout with a visible tag in ``max_tries`` draws (not seen in practice).
    """
    camera = camera or default_camera()
    lo, hi = diameter_mm[0] / diameter_spread[0], diameter_mm[1] / diameter_spread[1]
    if not (
        0 < diameter_mm[0] <= diameter_mm[1] and 0 < diameter_spread[0] <= diameter_spread[1] and lo <= hi
    ):
        raise ValueError(
            f"diameter_mm {diameter_mm} must be a range at least as wide (as a ratio) as "
            f"diameter_spread {diameter_spread}"
        )
    for _ in range(max_tries):
        scene = _draw_scene(
            rng,
            camera,
            distance_m,
            n_fruitlets,
            diameter_mm,
            tag_size_m,
            tag_id,
            p_distractor,
            p_board,
            wind_std_m,
            diameter_spread,
        )
        if _tag_visible(scene, scene.camera_start):
            return scene
    raise RuntimeError(f"random_plant_scene: no scene with a visible tag in {max_tries} tries")


def _draw_scene(
    rng: np.random.Generator,
    camera: CameraSpec,
    distance_m: tuple[float, float],
    n_fruitlets: tuple[int, int],
    diameter_mm: tuple[float, float],
    tag_size_m: float,
    tag_id: int | None,
    p_distractor: float,
    p_board: float,
    wind_std_m: float,
    spread: tuple[float, float] = _SPREAD,
) -> Scene:
    b = _Builder()
    placed: list[tuple[np.ndarray, float]] = []
    spur = np.array([rng.uniform(0.6, 0.8), rng.uniform(-0.15, 0.15), rng.uniform(1.0, 1.4)])
    # the cluster's growth stage, so that stage × spread covers diameter_mm without clipping
    stage = rng.uniform(diameter_mm[0] / spread[0], diameter_mm[1] / spread[1])
    n = int(rng.integers(n_fruitlets[0], n_fruitlets[1] + 1))
    _cluster(b, rng, spur, n, stage, 0, True, placed, diameter_mm, spread)
    fruit = [o for o in b.objects if o.kind == "fruitlet"]
    cluster_centre = np.mean([o.centre_m for o in fruit], axis=0)
    cluster_radius = max(np.linalg.norm(o.centre_m - cluster_centre) + o.diameter_mm / 2000 for o in fruit)

    # view: roughly along +x, azimuth ±35°, elevation ±20°
    az, el = np.deg2rad(rng.uniform(-35, 35)), np.deg2rad(rng.uniform(-20, 20))
    view = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    side = _unit(np.cross(view, _UP)) * (1 if rng.random() < 0.5 else -1)  # left/right in the image

    # branch through a point above the spur, roughly horizontal and across the view
    branch_r = rng.uniform(0.004, 0.010)
    branch_dir = _unit(
        rotation_matrix(_UP, rng.uniform(-0.6, 0.6)) @ side + np.array([0, 0, rng.uniform(-0.4, 0.4)])
    )
    branch_point = spur + np.array([0, 0, rng.uniform(0.006, 0.02) + branch_r])
    length = rng.uniform(0.35, 0.5)
    v, f = shapes.cylinder(branch_r, length, n_around=20, n_along=8)
    R = _frame_from_z(branch_dir, rng)
    start = branch_point - branch_dir * length * rng.uniform(0.35, 0.65)
    bark = np.array([rng.uniform(0.3, 0.45), rng.uniform(0.22, 0.32), rng.uniform(0.12, 0.2)])
    b.add("branch", _colored(v @ R.T + start, f, bark))
    _stem(b, spur, branch_point, 0.0015, bark * 1.1, rng)

    # optional distractor cluster further along the branch, on the side away from the tag
    if rng.random() < p_distractor:
        away = -1.0 if branch_dir @ side > 0 else 1.0  # along the branch, away from the tag's side
        spur2 = branch_point + branch_dir * away * rng.uniform(0.07, 0.12) - _UP * (branch_r + 0.004)
        n2 = int(rng.integers(2, 6))
        stage2 = stage * rng.uniform(0.8, 1.2)
        _cluster(b, rng, spur2, n2, stage2, 1, False, placed, diameter_mm, spread)

    # the tag: beside the target cluster, facing the camera (±25° tilt, ±30° roll)
    tag_half = tag_size_m * 10 / 8 / 2
    gap = cluster_radius + tag_half * 1.5 + rng.uniform(0.005, 0.02)
    tag_centre = (
        cluster_centre + side * gap + _UP * rng.uniform(-0.015, 0.015) - view * rng.uniform(-0.01, 0.02)
    )
    # hang it clear of the branch (below it)
    clearance = tag_half * 1.5 + branch_r + 0.005
    for _ in range(40):
        rel = tag_centre - branch_point
        if np.linalg.norm(rel - (rel @ branch_dir) * branch_dir) >= clearance:
            break
        tag_centre = tag_centre - _UP * 0.003
    facing = _cone_direction(view, np.deg2rad(25), rng)  # tag +z (into the tag) ≈ view direction
    y_down = _unit(-_UP - (-_UP @ facing) * facing)
    y_down = rotation_matrix(facing, np.deg2rad(rng.uniform(-30, 30))) @ y_down
    x_right = np.cross(y_down, facing)
    T_world_tag = pose(np.stack([x_right, y_down, facing], axis=1), tag_centre)
    tag = TagSpec(
        int(rng.integers(0, 587)) if tag_id is None else int(tag_id), float(tag_size_m), T_world_tag
    )

    # camera: aim between cluster and tag
    aim = 0.5 * (cluster_centre + tag_centre) + rng.normal(0, 0.005, 3)
    distance = rng.uniform(*distance_m)
    # far enough that the tag lies inside the part of the view both cameras share
    axes = look_at(aim - view, aim, _UP)[:3, :3]
    dx, dy, _ = np.abs(axes.T @ (tag_centre - aim)) + tag_half * 1.45 + 0.004  # 1.45: diagonal and roll
    needed = max(
        (dx + camera.baseline_m / 2) / (camera.width / 2 / camera.fx), dy / (camera.height / 2 / camera.fy)
    )
    distance = float(np.clip(max(distance, needed), *distance_m))
    eye = aim - view * distance
    T_cam = look_at(eye, aim, _UP) @ pose(
        rotation_matrix([0, 0, 1], np.deg2rad(rng.uniform(-12, 12))), np.zeros(3)
    )
    # the stereo pair's midpoint should see the same: shift the rig so that the baseline is centred
    T_cam[:3, 3] -= T_cam[:3, 0] * camera.baseline_m / 2

    # leaves on the branch and around the spur, none hiding the tag or the target cluster
    keep_clear = [(tag_centre, tag_half * 1.5), (cluster_centre, cluster_radius)]
    n_leaves = int(rng.integers(3, 10))
    for _ in range(4 * n_leaves):
        if sum(o.kind == "leaf" for o in b.objects) >= n_leaves:
            break
        along = rng.uniform(-0.15, 0.15)
        attach = branch_point + branch_dir * along if rng.random() < 0.7 else spur
        _leaf(b, rng, attach, T_cam[:3, 3], keep_clear)

    # background board or nothing
    if rng.random() < p_board:
        behind = rng.uniform(0.08, 0.3)
        normal = _cone_direction(-view, np.deg2rad(20), rng)
        v, f = shapes.plane(1.0, 1.0, n=4)
        R = _frame_from_z(normal, rng)
        grey = rng.uniform(0.15, 0.5)
        tint = np.array([rng.uniform(0.8, 1.1), rng.uniform(0.9, 1.2), rng.uniform(0.7, 1.0)])
        b.add("other", _colored(v @ R.T + aim + view * (behind + cluster_radius), f, grey * tint))

    return Scene(camera, T_cam, tuple(b.objects), (tag,), np.eye(4), float(wind_std_m))


# --------------------------------------------------------------------------- capture roots


def _days(days: Sequence[str | dt.date] | None) -> list[str]:
    out = []
    for d in days or DEFAULT_DAYS:
        text = d.isoformat() if isinstance(d, dt.date) else str(d)
        dt.date.fromisoformat(text)  # raises ValueError on a bad day
        out.append(text)
    if not out:
        raise ValueError("days must not be empty")
    return out


def simulate_captures(
    root: str | Path,
    truth_dir: str | Path,
    *,
    n_captures: int,
    seed: int,
    width: int = 1440,
    height: int = 1080,
    days: Sequence[str | dt.date] | None = None,
) -> list[Path]:
    """Write a simulated fruitlet capture root and its truth.

    Capture ``i`` is an independent random scene (``np.random.default_rng([seed, i])``) seen from
    its ``camera_start`` and lands on day ``days[i % len(days)]`` as ``c<i:03d>``. Each capture's
    scene is saved as ``TRUTH/scenes/<day>__c<i>/`` and rendered from the saved files and from
    the pose as written to ``pose.txt``, so that
    ``SimulatedStereoCamera(scene_dir, seed=render_seed).capture(pose)`` reproduces it exactly.

    Args:
        root: the capture root to write (created; must lie outside ``truth_dir``).
        truth_dir: where the truth goes (a sibling of ``root``, never inside it).
        n_captures: number of captures (>= 1).
        seed: same seed -> byte-identical files.
        width, height: image size in px (``fx`` scales with ``width``).
        days: capture days (``YYYY-MM-DD``), default :data:`DEFAULT_DAYS`.

    Returns:
        The capture folders, in order.
    """
    root, truth_dir = Path(root), Path(truth_dir)
    if n_captures < 1:
        raise ValueError(f"n_captures must be >= 1 (got {n_captures})")
    r, t = root.resolve(), truth_dir.resolve()
    if r == t or t.is_relative_to(r) or r.is_relative_to(t):
        raise ValueError(f"truth_dir {truth_dir} must lie outside the capture root {root} (and vice versa)")
    day_list = _days(days)
    camera = default_camera(width, height)
    root.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    save_rig(camera.rig, root / "rig.yaml")
    folders: list[Path] = []
    rows: list[list[object]] = []
    for i in range(n_captures):
        day = day_list[i % len(day_list)]
        name = f"c{i:03d}"
        folder = root / "fruitlets" / day / name
        folder.mkdir(parents=True, exist_ok=True)
        scene_rel = f"scenes/{day}__{name}"
        rng = np.random.default_rng([seed, i])
        scene = random_plant_scene(rng, camera=camera)
        save_scene(scene, truth_dir / scene_rel)
        scene = load_scene(truth_dir / scene_rel)
        write_pose(folder / "pose.txt", scene.camera_start)
        T = read_pose(folder / "pose.txt")
        render_seed = int(np.random.SeedSequence([seed, i, 1]).generate_state(1)[0])
        view = Renderer(scene).render(T, np.random.default_rng(render_seed))
        write_image(folder / "left.png", view.left)
        write_image(folder / "right.png", view.right)
        meta = {"source": "smallcrop simulator", "day": day, "capture": name}
        (folder / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=True), encoding="utf-8")
        folders.append(folder)
        rows.extend(_truth_rows(scene, view, f"fruitlets/{day}/{name}", day, scene_rel, render_seed))
    with (truth_dir / "captures.csv").open("w", encoding="utf-8", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CAPTURE_TRUTH_COLUMNS)
        writer.writerows(rows)
    return folders


def _truth_rows(
    scene: Scene, view, capture: str, day: str, scene_rel: str, render_seed: int
) -> list[list[object]]:
    tag_id = scene.tags[0].tag_id if scene.tags else ""
    id_to_label = {v: k for k, v in view.label_to_id.items()}
    centres = np.array(
        [o.centre_m for o in scene.objects] + [t.T_world_tag[:3, 3] for t in scene.tags]
    ).reshape(-1, 3)
    uv, z = project_points(centres, view.T_world_camera, view.rig)
    rows = []
    for k, obj in enumerate(scene.objects):
        visible = int(np.count_nonzero(view.instance_mask == id_to_label[obj.id]))
        rows.append(
            [
                capture,
                day,
                scene_rel,
                render_seed,
                obj.id,
                obj.kind,
                "" if obj.cluster is None else obj.cluster,
                "" if obj.target is None else str(obj.target).lower(),
                tag_id,
                *(f"{c:.6f}" for c in obj.centre_m),
                f"{uv[k, 0]:.3f}",
                f"{uv[k, 1]:.3f}",
                f"{z[k]:.6f}",
                "" if obj.diameter_mm is None else f"{obj.diameter_mm:.4f}",
                visible,
            ]
        )
    n = len(scene.objects)
    for j, tag in enumerate(scene.tags):
        visible = int(np.count_nonzero(view.kind_mask == 6))
        rows.append(
            [
                capture,
                day,
                scene_rel,
                render_seed,
                "",
                "tag",
                "",
                "",
                tag.tag_id,
                *(f"{c:.6f}" for c in tag.T_world_tag[:3, 3]),
                f"{uv[n + j, 0]:.3f}",
                f"{uv[n + j, 1]:.3f}",
                f"{z[n + j]:.6f}",
                "",
                visible,
            ]
        )
    return rows
