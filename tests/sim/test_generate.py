"""Procedural scenes and simulated capture roots."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.frames import load_frame
from smallcrop_pipelines.capture.rig import load_rig
from smallcrop_pipelines.sim.apriltag import make_detector
from smallcrop_pipelines.sim.generate import (
    CAPTURE_TRUTH_COLUMNS,
    default_camera,
    random_plant_scene,
    simulate_captures,
)
from smallcrop_pipelines.sim.render import Renderer
from smallcrop_pipelines.sim.scene import load_scene, save_scene

CAM = default_camera(480, 360)


@pytest.fixture(scope="module")
def scenes():
    return [random_plant_scene(np.random.default_rng(seed), camera=CAM) for seed in range(8)]


class TestRandomPlantScene:
    def test_contents(self, scenes):
        for s in scenes:
            target = [o for o in s.fruitlets if o.target]
            assert 3 <= len(target) <= 6
            assert all(o.cluster == 0 for o in target)
            assert all(5.0 <= o.diameter_mm <= 25.0 for o in s.fruitlets)
            kinds = {o.kind for o in s.objects}
            assert {"fruitlet", "leaf", "branch", "stem"} <= kinds
            assert len(s.tags) == 1 and s.tags[0].size_m == 0.03
            distance = np.linalg.norm(
                s.camera_start[:3, 3] + s.camera_start[:3, 0] * 0.03 - s.tags[0].T_world_tag[:3, 3]
            )
            assert 0.15 < distance < 0.45
            # the tag is nearer the target cluster than any distractor fruitlet
            tag = s.tags[0].T_world_tag[:3, 3]
            near = min(np.linalg.norm(o.centre_m - tag) for o in target)
            others = [np.linalg.norm(o.centre_m - tag) for o in s.fruitlets if not o.target]
            assert all(near < d for d in others)

    def test_varies_with_the_seed(self, scenes):
        assert len({s.tags[0].tag_id for s in scenes}) >= 6
        stages = [np.mean([o.diameter_mm for o in s.fruitlets]) for s in scenes]
        assert np.ptp(stages) > 6.0
        assert len(
            {
                round(float(np.linalg.norm(s.camera_start[:3, 3] - s.tags[0].T_world_tag[:3, 3])), 3)
                for s in scenes
            }
        ) == len(scenes)
        assert any(any(not o.target for o in s.fruitlets) for s in scenes)  # some have a distractor
        assert any(o.kind == "other" for s in scenes for o in s.objects)  # some have a board
        assert not all(any(o.kind == "other" for o in s.objects) for s in scenes)  # some not
        colours = [s.fruitlets[0].mesh.colors.mean(axis=0) for s in scenes]
        assert np.ptp(np.array(colours), axis=0).max() > 20

    def test_deterministic(self):
        a = random_plant_scene(np.random.default_rng(11), camera=CAM)
        b = random_plant_scene(np.random.default_rng(11), camera=CAM)
        assert a == b

    def test_round_trips(self, scenes, tmp_path: Path):
        save_scene(scenes[0], tmp_path / "s")
        assert load_scene(tmp_path / "s") == scenes[0]

    def test_tag_detected_in_both_images(self, scenes):
        detector = make_detector()
        for s in scenes:
            view = Renderer(s).render(s.camera_start, np.random.default_rng(0))
            for img in (view.left, view.right):
                found = [d.tag_id for d in detector.detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))]
                assert found == [s.tags[0].tag_id]
            assert (view.kind_mask == 1).sum() > 50  # fruitlets are in view


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    base = tmp_path_factory.mktemp("sim")
    folders = simulate_captures(
        base / "root",
        base / "truth",
        n_captures=3,
        seed=5,
        width=320,
        height=240,
        days=["2021-05-18", "2021-05-21"],
    )
    return base, folders


class TestSimulateCaptures:
    def test_layout(self, captures):
        base, folders = captures
        root = base / "root"
        rig = load_rig(root / "rig.yaml")
        assert (rig.width, rig.height) == (320, 240)
        assert [f.relative_to(root).as_posix() for f in folders] == [
            "fruitlets/2021-05-18/c000",
            "fruitlets/2021-05-21/c001",
            "fruitlets/2021-05-18/c002",
        ]
        for f in folders:
            assert sorted(p.name for p in f.iterdir()) == ["left.png", "meta.yaml", "pose.txt", "right.png"]
            frame = load_frame(f, root)
            assert frame.left.shape == (240, 320, 3) and frame.T_world_camera is not None
            assert "tag" not in yaml.safe_load((f / "meta.yaml").read_text())  # no truth in the root
        assert not list(root.rglob("*.csv")) and not list(root.rglob("scene.yaml"))

    def test_truth(self, captures):
        base, folders = captures
        rows = list(csv.DictReader((base / "truth" / "captures.csv").open()))
        assert tuple(rows[0]) == CAPTURE_TRUTH_COLUMNS
        assert {r["capture"] for r in rows} == {f.relative_to(base / "root").as_posix() for f in folders}
        for capture in {r["capture"] for r in rows}:
            mine = [r for r in rows if r["capture"] == capture]
            scene = load_scene(base / "truth" / mine[0]["scene"])
            tags = [r for r in mine if r["kind"] == "tag"]
            assert [int(t["tag_id"]) for t in tags] == [scene.tags[0].tag_id]
            fruit = [r for r in mine if r["kind"] == "fruitlet"]
            assert len(fruit) == len(scene.fruitlets)
            assert all(5 <= float(r["diameter_mm"]) <= 25 for r in fruit)
            assert sum(int(r["visible_px"]) for r in fruit) > 0

    def test_deterministic_and_seeded(self, captures, tmp_path: Path):
        base, folders = captures
        again = simulate_captures(
            tmp_path / "root",
            tmp_path / "truth",
            n_captures=2,
            seed=5,
            width=320,
            height=240,
            days=["2021-05-18", "2021-05-21"],
        )
        for a, b in zip(folders[:2], again, strict=True):
            for name in ("left.png", "right.png", "pose.txt", "meta.yaml"):
                assert (a / name).read_bytes() == (b / name).read_bytes()
        other = simulate_captures(
            tmp_path / "r2", tmp_path / "t2", n_captures=1, seed=6, width=320, height=240
        )
        assert (other[0] / "left.png").read_bytes() != (folders[0] / "left.png").read_bytes()
        assert other[0].parent.name == "2021-05-18"  # the thesis' first day by default

    def test_truth_outside_root(self, tmp_path: Path):
        with pytest.raises(ValueError, match="outside"):
            simulate_captures(
                tmp_path / "root", tmp_path / "root" / "truth", n_captures=1, seed=0, width=320, height=240
            )
