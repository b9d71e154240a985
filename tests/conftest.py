"""Shared fixtures: tiny synthetic capture roots whose true disparity is known exactly."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.frames import write_image, write_pose

# A small rectified rig: at 0.25 m a point has disparity fx * B / Z = 300 * 0.06 / 0.25 = 72 px.
TINY_RIG = {"width": 192, "height": 144, "fx": 300.0, "fy": 300.0, "cx": 96.0, "cy": 72.0, "baseline_m": 0.06}
DATA = Path(__file__).parent / "data"


def plane_pair(rig: dict, depth_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel textured plane at ``depth_m``: (left, right) uint8 RGB of the rig's size.

    The right image is the left texture shifted by the exact disparity ``fx * B / Z`` (sub-pixel,
    by bilinear remapping), so stereo must recover ``depth_m``.
    """
    h, w = rig["height"], rig["width"]
    disparity = rig["fx"] * rig["baseline_m"] / depth_m
    rng = np.random.default_rng(seed)
    margin = int(np.ceil(disparity)) + 8
    coarse = rng.integers(0, 256, ((h + 7) // 4, (w + margin + 7) // 4, 3), dtype=np.uint8)
    texture = cv2.resize(coarse, ((w + margin + 7) // 4 * 4, (h + 7) // 4 * 4), interpolation=cv2.INTER_CUBIC)
    texture = texture[:h, : w + margin].astype(np.float32)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    # x_right = x_left - d: sample the texture at x + margin for the left, x + margin + d for the right
    left = cv2.remap(texture, xs + margin, ys, cv2.INTER_LINEAR)
    right = cv2.remap(texture, xs + margin + np.float32(disparity), ys, cv2.INTER_LINEAR)
    return left.clip(0, 255).astype(np.uint8), right.clip(0, 255).astype(np.uint8)


def write_plane_capture(
    folder: Path, depth_m: float, seed: int, rig: dict = TINY_RIG, pose: bool = True
) -> Path:
    """Write one frame folder of a textured plane at ``depth_m``."""
    left, right = plane_pair(rig, depth_m, seed)
    write_image(folder / "left.png", left)
    write_image(folder / "right.png", right)
    if pose:
        T = np.eye(4)
        T[0, 3] = 0.01 * seed
        write_pose(folder / "pose.txt", T)
    return folder


@pytest.fixture
def capture_root(tmp_path) -> Path:
    """A capture root with two fruitlet captures (one day) and one sorghum frame, rig at the root."""
    root = tmp_path / "captures"
    root.mkdir()
    (root / "rig.yaml").write_text(yaml.safe_dump(TINY_RIG), encoding="utf-8")
    write_plane_capture(root / "fruitlets" / "2024-05-01" / "c1", 0.25, seed=1)
    write_plane_capture(root / "fruitlets" / "2024-05-01" / "c2", 0.22, seed=2)
    write_plane_capture(root / "sorghum" / "p01" / "f000", 0.30, seed=3)
    return root
