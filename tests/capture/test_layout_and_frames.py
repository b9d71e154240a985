"""Capture layout discovery, opaque keys, content versions and frame validation."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.frames import load_frame, read_image, read_pose, write_image, write_pose
from smallcrop_pipelines.capture.layout import (
    capture_versions,
    discover_captures,
    find_capture,
    partition_key,
)
from smallcrop_pipelines.errors import InputError

RIG = {"width": 64, "height": 48, "fx": 100.0, "fy": 100.0, "cx": 32.0, "cy": 24.0, "baseline_m": 0.06}


def make_frame(folder, *, size=(48, 64), seed=0, suffix=".png", pose=None):
    rng = np.random.default_rng(seed)
    write_image(folder / f"left{suffix}", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    write_image(folder / f"right{suffix}", rng.integers(0, 255, (*size, 3), dtype=np.uint8))
    if pose is not None:
        write_pose(folder / "pose.txt", pose)


@pytest.fixture
def root(tmp_path):
    root = tmp_path / "captures"
    root.mkdir()
    (root / "rig.yaml").write_text(yaml.safe_dump(RIG))
    make_frame(root / "fruitlets" / "2024-05-01" / "c1")
    make_frame(root / "fruitlets" / "2024-05-03" / "c1", suffix=".jpg")
    make_frame(root / "sorghum" / "p01" / "f001", pose=np.eye(4))
    make_frame(root / "sorghum" / "p01" / "f000", pose=np.eye(4))
    (root / "seed_scans").mkdir()
    write_image(root / "seed_scans" / "s1.png", np.zeros((8, 8, 3), np.uint8))
    return root


def test_discovery_finds_every_section_in_order(root):
    refs, problems = discover_captures(root)
    assert problems == []
    assert [r.relpath for r in refs] == [
        "fruitlets/2024-05-01/c1",
        "fruitlets/2024-05-03/c1",
        "seed_scans/s1.png",
        "sorghum/p01/f000",
        "sorghum/p01/f001",
    ]
    fr = refs[0]
    assert fr.day == dt.date(2024, 5, 1) and fr.group == "2024-05-01" and fr.name == "c1"
    assert refs[3].group == "p01" and refs[3].day is None


def test_keys_are_opaque_and_stable(root, tmp_path):
    refs, _ = discover_captures(root)
    keys = [r.key for r in refs]
    assert len(set(keys)) == len(keys)
    assert keys[0].startswith("2024-05-01__") and keys[3].startswith("sorghum__")
    assert all("/" not in k for k in keys)
    assert keys[0] == partition_key("fruitlets", "fruitlets/2024-05-01/c1", dt.date(2024, 5, 1))
    moved = tmp_path / "elsewhere"
    root.rename(moved)
    assert [r.key for r in discover_captures(moved)[0]] == keys
    assert find_capture(moved, keys[2]).relpath == "seed_scans/s1.png"
    with pytest.raises(KeyError, match="no capture with this key"):
        find_capture(moved, "2024-05-01__000000000000")


def test_layout_problems_are_reported_not_fatal(root):
    (root / "notes.txt").write_text("hello")
    (root / "fruitlets" / "May-1").mkdir()
    (root / "fruitlets" / "2024-05-01" / "bad name").mkdir()
    (root / "fruitlets" / "2024-05-01" / "empty").mkdir()
    (root / "seed_scans" / "scan.tif").write_bytes(b"x")
    refs, problems = discover_captures(root)
    assert len(refs) == 5
    reported = {p.path: p.reason for p in problems}
    assert set(reported) == {
        "notes.txt",
        "fruitlets/May-1",
        "fruitlets/2024-05-01/bad name",
        "fruitlets/2024-05-01/empty",
        "seed_scans/scan.tif",
    }
    assert "YYYY-MM-DD" in reported["fruitlets/May-1"]


def test_versions_follow_content_not_timestamps(root):
    refs = {r.relpath: r for r in discover_captures(root)[0]}
    ref = refs["sorghum/p01/f000"]
    v0 = capture_versions(root, ref)
    folder = ref.folder(root)
    (folder / "left.png").write_bytes((folder / "left.png").read_bytes())  # touch: same bytes
    assert capture_versions(root, ref) == v0
    pose = np.eye(4)
    pose[0, 3] = 0.01
    write_pose(folder / "pose.txt", pose)
    v1 = capture_versions(root, ref)
    assert v1.images == v0.images and v1.pose != v0.pose
    make_frame(folder, seed=5)
    v2 = capture_versions(root, ref)
    assert v2.images != v1.images and v2.pose == v1.pose
    (root / "rig.yaml").write_text(yaml.safe_dump({**RIG, "fx": 101.0}))
    assert capture_versions(root, ref).images != v2.images


def test_load_frame_reads_everything(root):
    frame = load_frame(root / "sorghum" / "p01" / "f000", root)
    assert frame.left.shape == (48, 64, 3) and frame.left.dtype == np.uint8
    np.testing.assert_array_equal(frame.T_world_camera, np.eye(4))
    assert frame.rig.width == 64
    jpg = load_frame(root / "fruitlets" / "2024-05-03" / "c1", root)
    assert jpg.T_world_camera is None and jpg.meta == {}


def test_grey_images_become_rgb(tmp_path):
    write_image(tmp_path / "g.png", np.full((4, 5), 77, np.uint8))
    rgb = read_image(tmp_path / "g.png")
    assert rgb.shape == (4, 5, 3) and (rgb == 77).all()


def test_bad_frames_name_file_and_field(root):
    folder = root / "fruitlets" / "2024-05-01" / "c1"
    (folder / "left.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match=r"left.png: cannot decode image"):
        load_frame(folder, root)
    make_frame(folder)
    write_image(folder / "right.png", np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(InputError) as err:
        load_frame(folder, root)
    assert err.value.path.endswith("right.png") and err.value.field == "size"
    make_frame(folder, size=(40, 60))
    with pytest.raises(InputError, match=r"left.png: size: 60×40 does not match the rig"):
        load_frame(folder, root)
    make_frame(folder)
    (folder / "right.png").unlink()
    with pytest.raises(InputError, match="missing right image"):
        load_frame(folder, root)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "16 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x", "16 whitespace-separated"),
        ("2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "must be rigid"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1", r"last row must be \[0, 0, 0, 1\]"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0 0 0 0 1", "finite"),
    ],
)
def test_bad_poses(tmp_path, text, match):
    (tmp_path / "pose.txt").write_text(text)
    with pytest.raises(InputError, match=match):
        read_pose(tmp_path / "pose.txt")
