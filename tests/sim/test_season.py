"""Simulated fruitlet seasons (issue 3, item 1): layout, truth, growth, abscission, tags."""

from __future__ import annotations

import csv
import datetime as dt
import re
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.capture.frames import load_frame, read_image
from smallcrop_pipelines.capture.rig import encoded_rgb, load_rig
from smallcrop_pipelines.sim import season as season_mod
from smallcrop_pipelines.sim.apriltag import make_detector
from smallcrop_pipelines.sim.generate import default_camera
from smallcrop_pipelines.sim.render import Renderer
from smallcrop_pipelines.sim.scene import Scene
from smallcrop_pipelines.sim.season import (
    FRUITLET_TRUTH_COLUMNS,
    hand_held_distance_m,
    iter_fruitlet_season,
    simulate_fruitlet_season,
)

DAYS = [dt.date(2021, 5, 18), dt.date(2021, 5, 21), dt.date(2021, 5, 25)]
KW = dict(n_clusters=2, days=DAYS, seed=1, width=480, height=360)


@pytest.fixture(scope="module")
def season(tmp_path_factory):
    base = tmp_path_factory.mktemp("season")
    folders = simulate_fruitlet_season(base / "root", base / "truth", **KW)
    return base, folders


@pytest.fixture(scope="module")
def captures():
    return list(iter_fruitlet_season(**KW))


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(encoding="utf-8", newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _all_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_deterministic(season, tmp_path):
    base, _ = season
    simulate_fruitlet_season(tmp_path / "root", tmp_path / "truth", **KW)
    for sub in ("root", "truth"):
        a, b = _all_files(base / sub), _all_files(tmp_path / sub)
        assert a.keys() == b.keys() and a == b
    # another seed: another season
    simulate_fruitlet_season(tmp_path / "r2", tmp_path / "t2", **{**KW, "seed": 2, "days": DAYS[:1]})
    assert (tmp_path / "t2" / "fruitlets.csv").read_bytes() != (base / "truth" / "fruitlets.csv").read_bytes()


def test_an_encoded_season_is_the_linear_one_through_the_camera_curve_and_says_so(season, tmp_path):
    base, _ = season
    kw = {**KW, "n_clusters": 1, "days": DAYS[:1]}
    lin, enc = tmp_path / "lin", tmp_path / "enc"
    simulate_fruitlet_season(lin / "root", lin / "truth", **kw)
    simulate_fruitlet_season(enc / "root", enc / "truth", **kw, encoding="sRGB")
    assert load_rig(base / "root" / "rig.yaml").encoding == "linear"
    assert load_rig(lin / "root" / "rig.yaml").encoding == "linear"
    assert load_rig(enc / "root" / "rig.yaml").encoding == "srgb"
    for side in ("left.png", "right.png"):
        linear = read_image(lin / "root" / "fruitlets" / DAYS[0].isoformat() / "c000" / side)
        encoded = read_image(enc / "root" / "fruitlets" / DAYS[0].isoformat() / "c000" / side)
        assert np.array_equal(encoded, encoded_rgb(linear, "srgb"))
        assert encoded.mean() > linear.mean() + 10  # the curve lifts the darks
    assert (enc / "truth" / "fruitlets.csv").read_bytes() == (lin / "truth" / "fruitlets.csv").read_bytes()
    with pytest.raises(ValueError, match="gamma"):
        simulate_fruitlet_season(tmp_path / "r3", tmp_path / "t3", **kw, encoding="log")


def test_layout_matches_contract(season):
    base, folders = season
    root = base / "root"
    assert load_rig(root / "rig.yaml").width == 480
    assert sorted(p.name for p in root.iterdir()) == ["fruitlets", "rig.yaml"]
    assert sorted(p.name for p in (root / "fruitlets").iterdir()) == [d.isoformat() for d in DAYS]
    assert len(folders) == KW["n_clusters"] * len(DAYS)
    for folder in folders:
        assert folder.parent.parent == root / "fruitlets"
        assert re.fullmatch(r"[A-Za-z0-9._-]+", folder.name)
        frame = load_frame(folder, root)
        assert frame.left.shape == (360, 480, 3) and frame.right.shape == (360, 480, 3)
    for day in DAYS:
        names = sorted(p.name for p in (root / "fruitlets" / day.isoformat()).iterdir())
        assert names == [f"c{k:03d}" for k in range(KW["n_clusters"])]
    # the truth lies outside the root
    assert not any(p.name.endswith(".csv") for p in root.rglob("*"))


def test_truth_columns_and_values(season):
    base, _ = season
    cols, rows = _read_csv(base / "truth" / "fruitlets.csv")
    assert tuple(cols) == FRUITLET_TRUTH_COLUMNS
    assert (
        cols
        == "day, capture, fruit_id, tag_id, in_cluster, u_px, v_px, diameter_mm, visible_fraction".split(", ")
    )
    assert rows
    for r in rows:
        assert r["in_cluster"] in ("true", "false")
        assert 0.0 <= float(r["visible_fraction"]) <= 1.0
        assert (base / "root" / "fruitlets" / r["day"] / r["capture"]).is_dir()
    # one tag per capture, distinct per cluster; capture names do not stay tied to a cluster
    tag_of = defaultdict(set)
    for r in rows:
        tag_of[(r["day"], r["capture"])].add(r["tag_id"])
    assert all(len(v) == 1 for v in tag_of.values())
    for day in DAYS:
        assert (
            len({next(iter(v)) for (d, _), v in tag_of.items() if d == day.isoformat()}) == KW["n_clusters"]
        )
    mapping = {d: next(iter(tag_of[(d.isoformat(), "c000")])) for d in DAYS}
    assert len(set(mapping.values())) > 1, "capture names must be shuffled per day"
    # day-1 sizes around 5 mm; partly hidden and well visible fruit both occur
    day1 = [float(r["diameter_mm"]) for r in rows if r["day"] == DAYS[0].isoformat()]
    assert 4.5 <= min(day1) and max(day1) <= 6.5
    vis = [float(r["visible_fraction"]) for r in rows if r["in_cluster"] == "true"]
    assert any(v == 1.0 for v in vis) and any(0.0 < v < 0.99 for v in vis)


def test_growth_and_abscission(season):
    base, _ = season
    _, rows = _read_csv(base / "truth" / "fruitlets.csv")
    _, growth = _read_csv(base / "truth" / "fruitlet_growth.csv")
    by_fruit = {int(g["fruit_id"]): g for g in growth}
    seen = defaultdict(dict)
    for r in rows:
        fid = int(r["fruit_id"])
        g = by_fruit[fid]
        assert r["tag_id"] == g["tag_id"] and r["in_cluster"] == g["in_cluster"]  # stable identity
        seen[fid][dt.date.fromisoformat(r["day"])] = float(r["diameter_mm"])
    n_abscised = 0
    rates = []
    for fid, g in by_fruit.items():
        absc = dt.date.fromisoformat(g["abscission_day"]) if g["abscission_day"] else None
        expect_days = [d for d in DAYS if absc is None or d < absc]
        assert sorted(seen[fid]) == expect_days  # once per day until it abscises, absent after
        n_abscised += absc is not None
        rate = float(g["rate_mm_per_day"])
        rates.append(rate)
        d1 = seen[fid][DAYS[0]]
        for day, d in seen[fid].items():
            assert d == pytest.approx(d1 + rate * (day - DAYS[0]).days, abs=2e-3)
        if absc is not None:
            assert g["slow"] == "true"
    assert n_abscised >= 1
    rates = np.array(rates)
    assert np.all(rates >= 0) and np.any(rates <= 0.1) and np.any(rates >= 0.3)
    slow = np.mean(rates <= 0.1)
    assert 0.1 <= slow <= 0.45


def test_captures_match_written_truth(season, captures):
    base, _ = season
    _, rows = _read_csv(base / "truth" / "fruitlets.csv")
    assert [c.view.left.tobytes() for c in captures] == [
        read_image(base / "root" / "fruitlets" / c.day / c.capture / "left.png").tobytes() for c in captures
    ]
    assert [[str(x) for x in r] for c in captures for r in c.rows] == [
        [r[k] for k in FRUITLET_TRUTH_COLUMNS] for r in rows
    ]


def test_in_cluster_and_scene_truth(captures):
    for cap in captures:
        tag_centre = cap.scene.tags[0].T_world_tag[:3, 3]
        dist = {True: [], False: []}
        for r in cap.rows:
            obj = cap.scene.object_by_id(cap.fruit_object_ids[r[2]])
            assert obj.kind == "fruitlet"
            in_cluster = r[4] == "true"
            assert obj.target is in_cluster
            dist[in_cluster].append(np.linalg.norm(obj.centre_m - tag_centre))
            # the truth diameter is the mesh's equatorial diameter (polar axis: first and last vertex)
            v = obj.mesh.vertices_m
            axis = (v[0] - v[-1]) / np.linalg.norm(v[0] - v[-1])
            rel = v - v[-1]
            perp = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
            assert 2000 * perp.max() == pytest.approx(float(r[7]), abs=2e-3)
        assert dist[True] and dist[False]  # a neighbouring cluster in every scene
        assert max(dist[True]) < min(dist[False])  # the tag hangs beside the target cluster


def test_hand_held_poses(captures):
    poses = defaultdict(list)
    for cap in captures:
        T = cap.view.T_world_camera
        mid = T[:3, 3] + T[:3, 0] * cap.scene.camera.baseline_m / 2
        target = np.mean([o.centre_m for o in cap.scene.fruitlets if o.target], axis=0)
        assert 0.19 <= np.linalg.norm(target - mid) <= 0.37
        poses[cap.scene.tags[0].tag_id].append(T)
    for Ts in poses.values():
        assert len(Ts) == len(DAYS)
        for i in range(len(Ts)):
            for j in range(i):
                assert not np.allclose(Ts[i], Ts[j], atol=1e-3)


def test_tag_detected_with_cluster_id(season, captures):
    base, _ = season
    detector = make_detector()
    for cap in captures:
        folder = base / "root" / "fruitlets" / cap.day / cap.capture
        tag_ids = {r[3] for r in cap.rows}
        assert tag_ids == {cap.scene.tags[0].tag_id}
        for side in ("left", "right"):
            img = read_image(folder / f"{side}.png")
            found = [d.tag_id for d in detector.detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))]
            assert found == [cap.scene.tags[0].tag_id]


def test_centres_in_masks_and_visible_fraction(captures):
    n_checked = n_hit = 0
    for ci, cap in enumerate(captures):
        id_to_label = {v: k for k, v in cap.view.label_to_id.items()}
        T = cap.view.T_world_camera
        for r in cap.rows:
            oid = cap.fruit_object_ids[r[2]]
            obj = cap.scene.object_by_id(oid)
            u, v, frac = float(r[5]), float(r[6]), float(r[8])
            ui, vi = int(round(u)), int(round(v))
            if frac > 0.5:
                n_checked += 1
                if cap.view.instance_mask[vi, ui] == id_to_label[oid]:
                    n_hit += 1
                else:  # only another object nearer to the camera may hide the centre
                    z_centre = (obj.centre_m - T[:3, 3]) @ T[:3, 2]
                    assert cap.view.depth_m[vi, ui] < z_centre - obj.diameter_mm / 2000 * 0.5
            if ci < 2:  # independent check: render the fruit alone with the full renderer
                alone = Scene(cap.scene.camera, cap.scene.camera_start, (obj,))
                view = Renderer(alone).render(T, np.random.default_rng(0))
                n_alone = int(np.count_nonzero(view.kind_mask == 1))
                n_vis = int(np.count_nonzero(cap.view.instance_mask == id_to_label[oid]))
                assert frac == pytest.approx(n_vis / n_alone if n_alone else 0.0, abs=1e-4)
                if 0 <= ui < 480 and 0 <= vi < 360:
                    assert view.kind_mask[vi, ui] == 1  # the centre projects inside the silhouette
    assert n_checked >= 5 and n_hit >= 0.8 * n_checked


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        simulate_fruitlet_season(tmp_path / "r", tmp_path / "r" / "truth", **KW)
    with pytest.raises(ValueError):
        simulate_fruitlet_season(tmp_path / "r", tmp_path / "t", **{**KW, "days": []})
    with pytest.raises(ValueError):
        simulate_fruitlet_season(tmp_path / "r", tmp_path / "t", **{**KW, "n_clusters": 0})
    assert default_camera(480, 360).width == 480
    for bad, field in (
        ({"fx": 10.0}, "fx"),
        ({"baseline_m": 0.0}, "baseline_m"),
        ({"fx": float("nan")}, "fx"),
    ):
        with pytest.raises(ValueError, match=f"camera {field} must be"):
            simulate_fruitlet_season(tmp_path / "r", tmp_path / "t", **{**KW, **bad})


def test_another_camera(tmp_path):
    """Another lens and baseline: rig.yaml says so, the truth's fruit project into its images and
    the hand-held camera keeps the tag in view."""
    kw = {**KW, "n_clusters": 2, "days": DAYS[:1], "fx": 800.0, "baseline_m": 0.1}
    simulate_fruitlet_season(tmp_path / "r", tmp_path / "t", **kw)
    rig = load_rig(tmp_path / "r" / "rig.yaml")
    assert (rig.width, rig.height, rig.fx, rig.baseline_m) == (480, 360, 800.0, 0.1)
    with (tmp_path / "t" / "fruitlets.csv").open() as fh:
        seen = [r for r in csv.DictReader(fh) if float(r["visible_fraction"]) > 0]
    assert len(seen) >= 2
    assert all(0 <= float(r["u_px"]) < 480 and 0 <= float(r["v_px"]) < 360 for r in seen)
    for cap in iter_fruitlet_season(**kw):
        assert cap.view.rig.fx == 800.0 and cap.view.rig.baseline_m == 0.1
        assert (cap.view.kind_mask == 6).sum() > 0  # the tag


def test_another_distance():
    """The hand-held camera held farther (``distance_m``): every capture's camera lies in the range
    (the tag kept in view), the plants are the same; a range outside the limits is refused."""
    kw = {**KW, "n_clusters": 2, "days": DAYS[:2]}
    near = list(iter_fruitlet_season(**kw))
    far = list(iter_fruitlet_season(**kw, distance_m=(0.45, 0.5)))
    for a, b in zip(near, far, strict=True):
        T = b.view.T_world_camera
        mid = T[:3, 3] + T[:3, 0] * b.scene.camera.baseline_m / 2
        target = np.mean([o.centre_m for o in b.scene.fruitlets if o.target], axis=0)
        assert 0.44 <= np.linalg.norm(target - mid) <= 0.52
        assert (b.view.kind_mask == 6).sum() > 0  # the tag
        assert [o.diameter_mm for o in a.scene.fruitlets] == [o.diameter_mm for o in b.scene.fruitlets]
    assert hand_held_distance_m([0.3, 0.3]) == (0.3, 0.3)
    for bad in ((0.4, 0.3), (0.01, 0.3), (0.3, 5.0), (0.3,), "far", (0.2, float("nan"))):
        with pytest.raises(ValueError, match="distance_m must be"):
            hand_held_distance_m(bad)
    with pytest.raises(ValueError, match="distance_m must be"):
        next(iter_fruitlet_season(**kw, distance_m=(0.5, 0.4)))


def test_several_captures_per_cluster():
    """Two captures of each cluster per day: each from its own pose of the same scene, the first
    of each the one-capture season's capture (names shuffled), every capture with its truth."""
    kw = {**KW, "n_clusters": 2, "days": DAYS[:2]}
    one = list(iter_fruitlet_season(**kw))
    two = list(iter_fruitlet_season(**kw, captures_per_cluster=2))
    assert len(two) == 2 * len(one)
    for day in {c.day for c in one}:
        assert sorted(c.capture for c in two if c.day == day) == [f"c{k:03d}" for k in range(4)]
    by_tag_day = defaultdict(list)
    for cap in two:
        by_tag_day[(cap.scene.tags[0].tag_id, cap.day)].append(cap)
        assert {r[1] for r in cap.rows} == {cap.capture} and cap.rows
    assert sorted(len(v) for v in by_tag_day.values()) == [2] * len(one)
    for cap in one:
        a, b = by_tag_day[(cap.scene.tags[0].tag_id, cap.day)]
        assert not np.allclose(a.view.T_world_camera, b.view.T_world_camera, atol=1e-3)
        # the same scene: the same fruit, sizes and positions
        assert [o.centre_m.tolist() for o in a.scene.fruitlets] == [
            o.centre_m.tolist() for o in b.scene.fruitlets
        ]
        firsts = [c for c in (a, b) if np.array_equal(c.view.left, cap.view.left)]
        assert len(firsts) == 1 and np.array_equal(firsts[0].view.right, cap.view.right)
        assert [r[2:] for r in firsts[0].rows] == [r[2:] for r in cap.rows]
    for bad in (0, 9, 1.5, True):
        with pytest.raises(ValueError, match="captures_per_cluster must be"):
            next(iter_fruitlet_season(**kw, captures_per_cluster=bad))


def _albedo_features(objs) -> np.ndarray:
    """(N, 7) per object: HSV of its mean vertex colour (OpenCV: hue in degrees), excess green, RGB."""
    rgb = np.array([o.mesh.colors.mean(axis=0) for o in objs], dtype=np.float32) / 255.0
    hsv = cv2.cvtColor(rgb[None], cv2.COLOR_RGB2HSV)[0]
    exg = 2 * rgb[:, 1] - rgb[:, 0] - rgb[:, 2]
    return np.column_stack([hsv, exg, rgb])


def _lab(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(rgb, dtype=np.float32).reshape(1, -1, 3), cv2.COLOR_RGB2Lab)[0]


def test_fruit_colours_close_to_leaves_but_distinguishable():
    """Fruit are leaf-like greens: across seeds no colour threshold (hue, saturation, value,
    excess green, R, G or B of the albedo) puts every fruit on one side and every leaf on the
    other; within a cluster the fruit differ from the leaves on average (ΔE76 >= 5) and from
    each other, and clusters differ."""
    fruit, leaves, cluster_means = [], [], []
    for seed in range(3):
        _, plants, _ = season_mod._plants(8, DAYS, seed, default_camera(320, 240))
        for base, _, _ in plants:
            f = [o for o in base.objects if o.kind == "fruitlet"]
            lv = [o for o in base.objects if o.kind == "leaf"]
            fruit.append(_albedo_features(f))
            leaves.append(_albedo_features(lv))
            f_rgb = np.array([o.mesh.colors.mean(axis=0) for o in f]) / 255.0
            l_rgb = np.array([o.mesh.colors.mean(axis=0) for o in lv]) / 255.0
            d_e = np.linalg.norm(_lab(f_rgb.mean(axis=0)) - _lab(l_rgb.mean(axis=0)))
            assert d_e >= 5.0, "fruit must stay a little different from the cluster's leaves"
            assert np.ptp(f_rgb, axis=0).max() > 0.01, "fruit colours vary within a cluster"
            cluster_means.append(f_rgb.mean(axis=0))
    F, L = np.vstack(fruit), np.vstack(leaves)
    assert 60 <= np.median(F[:, 0]) <= 130 and 60 <= np.median(L[:, 0]) <= 140  # greens
    for k, name in enumerate(("hue", "saturation", "value", "exg", "r", "g", "b")):
        overlap = min(F[:, k].max(), L[:, k].max()) - max(F[:, k].min(), L[:, k].min())
        assert overlap > 0, f"a single {name} threshold separates fruit from leaves on every seed"
    assert np.ptp(np.array(cluster_means), axis=0).max() > 0.15, "clusters differ in colour"


def test_rendered_fruit_are_green(captures):
    """In the rendered images the fruit pixels are greens near the leaves' hue (not yellow/orange)."""
    n = 0
    for cap in captures:
        hsv = cv2.cvtColor(cap.view.left, cv2.COLOR_RGB2HSV_FULL).astype(np.float64) * (360 / 256)
        fruit, leaf = cap.view.kind_mask == 1, cap.view.kind_mask == 2
        if fruit.sum() < 20 or leaf.sum() < 20:
            continue
        h_f, h_l = np.median(hsv[..., 0][fruit]), np.median(hsv[..., 0][leaf])
        assert 55 <= h_f <= 140 and abs(h_f - h_l) < 45
        n += 1
    assert n >= 2


def test_scene_variety():
    """Tag size, occluding leaves and backdrop vary between clusters; camera distances span the range."""
    _, plants, _ = season_mod._plants(10, DAYS, 3, default_camera(320, 240))
    sizes = [base.tags[0].size_m for base, _, _ in plants]
    assert all(0.02 <= s <= 0.04 for s in sizes) and np.ptp(sizes) > 0.008
    n_leaves = [sum(o.kind == "leaf" for o in base.objects) for base, _, _ in plants]
    assert len(set(n_leaves)) >= 3
    boards = [o.mesh.colors.mean() for base, _, _ in plants for o in base.objects if o.kind == "other"]
    assert boards and (len(boards) < 2 or np.ptp(boards) > 20)


def test_long_season_grows_past_25_mm():
    """A 40-day season: sizes follow the growth model past 25 mm (no clip), fruit never overlap."""
    days = [dt.date(2026, 5, 1), dt.date(2026, 6, 10)]
    caps = list(iter_fruitlet_season(n_clusters=2, days=days, seed=4, width=320, height=240))
    last = [c for c in caps if c.day == days[-1].isoformat()]
    sizes = [float(r[7]) for c in last for r in c.rows]
    assert max(sizes) > 25.0
    for cap in last:
        fruit = cap.scene.fruitlets
        for i, a in enumerate(fruit):
            # the mesh's equatorial diameter is the truth diameter (see test_in_cluster_and_scene_truth)
            for b in fruit[:i]:
                gap = np.linalg.norm(a.centre_m - b.centre_m) - (a.diameter_mm + b.diameter_mm) / 2000
                assert gap > 0, "grown fruit must stay in the room the scene reserved for them"


def test_levels_are_parameters_with_the_simulators_defaults(captures):
    """Wind, falls and occlusion are a ``SeasonLevels`` argument (no module patching): the default
    gives the same season as before, other levels change only what they say."""
    from smallcrop_pipelines.sim.season import DEFAULT_LEVELS, SeasonLevels

    assert DEFAULT_LEVELS == SeasonLevels(
        fruit_move_std_m=season_mod.FRUIT_MOVE_STD_M,
        plant_move_std_m=season_mod.PLANT_MOVE_STD_M,
        p_abscise=season_mod.P_ABSCISE,
        slow_fraction=season_mod.SLOW_FRACTION,
        occluding_leaves=season_mod.OCCLUDING_LEAVES,
    )
    explicit = list(iter_fruitlet_season(**KW, levels=SeasonLevels()))
    assert [c.rows for c in explicit] == [c.rows for c in captures]
    assert all(np.array_equal(a.view.left, b.view.left) for a, b in zip(explicit, captures, strict=True))

    camera = default_camera(320, 240)
    falls = SeasonLevels(p_abscise=1.0, slow_fraction=(1.0, 1.0))
    for _, growth, _ in season_mod._plants(3, DAYS, 2, camera, falls)[1]:
        assert all(g.slow and g.abscission_day is not None for g in growth)  # every fruit slow, all fall
    none = season_mod._plants(3, DAYS, 2, camera, SeasonLevels(occluding_leaves=(0, 0)))[1]
    five = season_mod._plants(3, DAYS, 2, camera, SeasonLevels(occluding_leaves=(5, 5)))[1]
    for (b0, _, _), (b5, _, _) in zip(none, five, strict=True):
        assert 0 < len(b5.objects) - len(b0.objects) <= 5  # only the extra leaves differ
        assert all(o.kind == "leaf" for o in b5.objects[len(b0.objects) :])

    still = SeasonLevels(fruit_move_std_m=0.0, plant_move_std_m=0.0)
    _, plants, _ = season_mod._plants(1, DAYS, 4, camera, still)
    base, growth, _ = plants[0]
    scene, _ = season_mod._day_scene(base, growth, DAYS[1], DAYS[0], np.random.default_rng(0), still)
    assert np.allclose(scene.tags[0].T_world_tag, base.tags[0].T_world_tag)  # no wind: the tag stays

    with pytest.raises(ValueError):
        SeasonLevels(p_abscise=1.5)
    with pytest.raises(ValueError):
        SeasonLevels(occluding_leaves=(4, 2))


def test_extra_leaves_never_hide_the_tag_from_the_starting_camera():
    """Occluding leaves are drawn near the cluster; one that would hide the tag is not added.
    Cluster 8 of seed 7202 once had a leaf in front of its tag (at 1440×1080), so that no
    hand-held pose saw the tag and the season could not be simulated."""
    from smallcrop_pipelines.sim.generate import _tag_visible

    camera = default_camera(1440, 1080)
    _, plants, _ = season_mod._plants(9, DAYS, 7202, camera)
    base, _, _ = plants[8]
    assert len(base.objects) > 0 and _tag_visible(base, base.camera_start)
