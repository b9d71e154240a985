"""Disparity backends: one abstract resource, chosen per deployment from :data:`DISPARITY_BACKENDS`.

Every backend turns a rectified pair into the left-image disparity ``d = x_left - x_right`` in px,
float32 ``(H, W)``, NaN where invalid (CONTRACTS.md §1), and describes itself for run metadata.

* :class:`SgbmDisparity` (default): OpenCV semi-global matching over the disparity range that the
  rig and the working distance imply (:mod:`smallcrop_pipelines.stereo.disparity`).
* :class:`TorchScriptDisparity`: a user-supplied TorchScript network such as an exported
  RAFT-Stereo (the thesis' matcher). Nothing is downloaded; the file is loaded once per run.

Both accept ``working_distance_m=`` and ``depth_tolerance=`` per call, overriding the configured
ones (the stereo assets pass those of the capture's layout section).
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import dagster as dg
import numpy as np
from pydantic import Field, PrivateAttr

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.stereo.disparity import (
    DEPTH_TOLERANCE,
    MIN_TEXTURE_SNR,
    auto_downscale,
    depth_range_m,
    sgbm_disparity,
    working_range_px,
)


def _check_pair(left: np.ndarray, right: np.ndarray, rig: StereoRig) -> None:
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig must be a rectified StereoRig (got {type(rig).__name__}); rectify first")
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
            raise ValueError(
                f"{name} must be an (H, W) or (H, W, 3) array (got {getattr(image, 'shape', image)!r})"
            )
        if image.shape[:2] != (rig.height, rig.width):
            raise ValueError(
                f"{name} has (height, width) = {image.shape[:2]}, the rig's is ({rig.height}, {rig.width})"
            )
        if image.dtype != np.uint8:
            raise ValueError(f"{name} must be uint8 (got {image.dtype})")
        if image.ndim == 3 and image.shape[2] != 3:
            raise ValueError(f"{name} must be grey (H, W) or RGB (H, W, 3) (got shape {image.shape})")


class DisparityBackend(dg.ConfigurableResource, ABC):
    """A stereo matcher: rectified pair → left-image disparity in px."""

    @abstractmethod
    def compute(
        self,
        left: np.ndarray,
        right: np.ndarray,
        rig: StereoRig,
        *,
        working_distance_m: float | None = None,
        depth_tolerance: float | None = None,
    ) -> np.ndarray:
        """Disparity of the left image of a rectified pair.

        Args:
            left, right: rectified (H, W, 3) RGB or (H, W) grey uint8 images of the rig's size.
            rig: the rectified rig.
            working_distance_m: distance to the target in metres; overrides the configured one.
            depth_tolerance: relative half-width of the depth band; overrides the configured one.

        Returns:
            (H, W) float32 disparity ``x_left - x_right`` in px, NaN where invalid.

        Raises:
            ValueError: images of another size than the rig's, not uint8, or not a rectified rig.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-able description for run metadata; ``"name"`` is the registry key."""

    def describe_for(self, rig: StereoRig) -> dict[str, Any]:
        """:meth:`describe` with what a setting resolved to for pairs of ``rig`` (what the
        ``disparities`` asset records beside each capture's disparity)."""
        return self.describe()

    def depth_tolerance_for(self, depth_tolerance: float | None) -> float:
        """The band's relative half-width a call with ``depth_tolerance`` searches: that one, or
        the backend's configured ``depth_tolerance`` (a field of every backend) when ``None``."""
        return self.depth_tolerance if depth_tolerance is None else float(depth_tolerance)


class SgbmDisparity(DisparityBackend):
    """OpenCV semi-global block matching (:func:`~smallcrop_pipelines.stereo.disparity.sgbm_disparity`).

    The search range follows from the rig and one working distance
    (:func:`~smallcrop_pipelines.stereo.disparity.depth_range_m`): depths within
    ``±depth_tolerance`` of it; disparities outside that range are NaN. So are pixels without
    texture above the image's noise (``min_texture_snr``, default
    :data:`~smallcrop_pipelines.stereo.disparity.MIN_TEXTURE_SNR`; ``None`` turns this off): on
    flash captures with a black background, SGBM otherwise "matches" the background's noise.
    """

    working_distance_m: float = Field(
        default=0.3, description="Distance from the camera to the target in metres (panicle scans: 0.3)."
    )
    depth_tolerance: float = Field(
        default=DEPTH_TOLERANCE,
        description="Relative half-width of the searched depth band around the working distance.",
    )
    downscale: int | None = Field(
        default=None,
        description=(
            "Match at 1/downscale resolution; null (default): the factor that matches the image "
            "about 720 px wide (stereo.disparity.auto_downscale: 2 at 1440 px, ~0.15 s for "
            "1440×1080 at 0.2 m on 2 cores; 1 below 1080 px)."
        ),
    )
    block_size_px: int = Field(default=5, description="Odd SGBM block size in px of the matched image.")
    min_texture_snr: float | None = Field(
        default=MIN_TEXTURE_SNR,
        description=(
            "Invalidate pixels whose grey-level std over 4 matching blocks of the matched image is "
            "below this many times its noise std (estimated from the left image; at least 1 DN); "
            "null keeps every SGBM match."
        ),
    )

    def compute(
        self,
        left: np.ndarray,
        right: np.ndarray,
        rig: StereoRig,
        *,
        working_distance_m: float | None = None,
        depth_tolerance: float | None = None,
    ) -> np.ndarray:
        _check_pair(left, right, rig)
        distance = self.working_distance_m if working_distance_m is None else working_distance_m
        tolerance = self.depth_tolerance if depth_tolerance is None else depth_tolerance
        min_d, num_d = working_range_px(rig, distance, tolerance)
        return sgbm_disparity(
            left,
            right,
            min_disparity_px=min_d,
            num_disparities=num_d,
            block_size_px=self.block_size_px,
            downscale=self.downscale_for(rig),
            min_texture_snr=self.min_texture_snr,
        )

    def describe(self) -> dict[str, Any]:
        import cv2

        return {
            "name": "sgbm",
            "method": "OpenCV StereoSGBM MODE_SGBM_3WAY",
            "working_distance_m": self.working_distance_m,
            "depth_tolerance": self.depth_tolerance,
            "downscale": "auto" if self.downscale is None else self.downscale,
            "block_size_px": self.block_size_px,
            "min_texture_snr": self.min_texture_snr,
            "opencv": cv2.__version__,
        }

    def downscale_for(self, rig: StereoRig) -> int:
        """The factor pairs of ``rig`` are matched at (the configured one, else :func:`auto_downscale`)."""
        return auto_downscale(rig) if self.downscale is None else self.downscale

    def describe_for(self, rig: StereoRig) -> dict[str, Any]:
        return {**self.describe(), "downscale": self.downscale_for(rig)}


class TorchScriptDisparity(DisparityBackend):
    """A user-supplied TorchScript stereo network.

    Model contract (``forward(left, right)``):

    * inputs: two float32 tensors of shape (1, 3, H, W), RGB in [0, 1], on ``device``
      (grey images are repeated to three channels);
    * output: a tensor of shape (1, 1, H, W), (1, H, W) or (H, W), the left-image disparity
      ``x_left - x_right`` in px of the input resolution.

    Non-finite and ``<= 0`` outputs become NaN. When a working distance is configured or passed,
    disparities outside its depth band (as for SGBM) become NaN as well; without one the
    model's output is returned as is. The file is loaded with ``torch.jit.load`` once per run
    (in ``setup_for_execution``, or at the first ``compute`` outside a run).
    """

    model_path: str = Field(description="TorchScript file (torch.jit.save) of the stereo network.")
    device: str = Field(default="cpu", description="torch device to run on, e.g. 'cpu' or 'cuda:0'.")
    working_distance_m: float | None = Field(
        default=None, description="If set, NaN outside the depth band of this distance (metres)."
    )
    depth_tolerance: float = Field(
        default=DEPTH_TOLERANCE, description="Relative half-width of that depth band."
    )

    _model: Any = PrivateAttr(default=None)
    _sha256: str | None = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._load()

    def _load(self) -> Any:
        if self._model is not None:
            return self._model
        import torch

        path = Path(self.model_path)
        if not path.is_file():
            raise InputError(path, None, "TorchScript model file not found")
        try:
            model = torch.jit.load(str(path), map_location=self.device)
        except RuntimeError as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise InputError(
                path, None, f"not a TorchScript file or not loadable on {self.device!r} ({first})"
            ) from None
        model.eval()
        self._sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
        self._model = model
        return model

    def compute(
        self,
        left: np.ndarray,
        right: np.ndarray,
        rig: StereoRig,
        *,
        working_distance_m: float | None = None,
        depth_tolerance: float | None = None,
    ) -> np.ndarray:
        import torch

        _check_pair(left, right, rig)
        model = self._load()

        def tensor(image: np.ndarray) -> torch.Tensor:
            rgb = np.repeat(image[:, :, None], 3, axis=2) if image.ndim == 2 else image
            t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
            return (t.to(torch.float32) / 255.0).to(self.device)

        with torch.inference_mode():
            out = model(tensor(left), tensor(right))
        if not isinstance(out, torch.Tensor):
            raise ValueError(f"{self.model_path}: the model must return a tensor (got {type(out).__name__})")
        h, w = rig.height, rig.width
        if tuple(out.shape) not in ((1, 1, h, w), (1, h, w), (h, w)):
            raise ValueError(
                f"{self.model_path}: the model returned shape {tuple(out.shape)}, expected "
                f"(1, 1, {h}, {w}), (1, {h}, {w}) or ({h}, {w})"
            )
        disp = out.detach().to("cpu", torch.float32).reshape(h, w).numpy().copy()
        with np.errstate(invalid="ignore"):
            disp[~np.isfinite(disp) | (disp <= 0)] = np.nan
            distance = self.working_distance_m if working_distance_m is None else working_distance_m
            if distance is not None:
                tolerance = self.depth_tolerance if depth_tolerance is None else depth_tolerance
                near, far = depth_range_m(distance, tolerance)
                disp[(disp > rig.disparity_px(near)) | (disp < rig.disparity_px(far))] = np.nan
        return disp

    def describe(self) -> dict[str, Any]:
        import torch

        self._load()
        return {
            "name": "torchscript",
            "model_path": self.model_path,
            "model_sha256": self._sha256,
            "device": self.device,
            "working_distance_m": self.working_distance_m,
            "depth_tolerance": self.depth_tolerance,
            "torch": torch.__version__,
        }


#: Backends by the name used in resource presets and ``smallcrop disparity --backend``.
DISPARITY_BACKENDS: dict[str, type[DisparityBackend]] = {
    "sgbm": SgbmDisparity,
    "torchscript": TorchScriptDisparity,
}
