"""Synthetic scenes shared by the stereo and disparity-backend tests (a helper, not a test module)."""

from __future__ import annotations

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig


def plane_pair(
    rig: StereoRig, z_left_m: float, z_right_m: float | None = None, *, seed: int = 0, grey: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured plane seen by a rectified rig, rendered exactly.

    The plane's depth runs from ``z_left_m`` at column 0 to ``z_right_m`` at the last column
    (a plane tilted about the vertical axis: ``1/Z`` is affine in the column ``u``), so the true
    disparity is ``d(u) = a u + c``. The left image is a random texture (coarse noise upsampled
    2x, cubic); the right pixel at column ``x_r`` shows the texture at the left column ``u`` with
    ``u - d(u) = x_r``.

    Returns:
        ``(left, right, disparity_px)``: (H, W, 3) uint8 RGB (or (H, W) grey) images and the
        (H, W) float64 true left-image disparity.
    """
    z_right_m = z_left_m if z_right_m is None else z_right_m
    rng = np.random.default_rng(seed)
    h, w = rig.height, rig.width
    d0, d1 = rig.disparity_px(z_left_m), rig.disparity_px(z_right_m)
    a, c = (d1 - d0) / (w - 1), d0
    margin = int(np.ceil(max(d0, d1))) + 8
    channels = 1 if grey else 3
    coarse = rng.integers(0, 256, (h // 2 + 2, (w + margin) // 2 + 2, channels), dtype=np.uint8)
    texture = cv2.resize(coarse, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    texture = texture.reshape(texture.shape[0], texture.shape[1], -1).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    left = texture[:h, :w]
    right = cv2.remap(texture, ((xs + c) / (1 - a)).astype(np.float32), ys, cv2.INTER_CUBIC)
    right = right.reshape(h, w, -1)

    def to8(im: np.ndarray) -> np.ndarray:
        out = np.clip(np.rint(im), 0, 255).astype(np.uint8)
        return out[:, :, 0] if grey else out

    disparity = np.broadcast_to(a * np.arange(w) + c, (h, w)).copy()
    return to8(left), to8(right), disparity
