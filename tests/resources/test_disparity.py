"""Disparity backends: SGBM on a synthetic plane and on Middlebury, TorchScript with a tiny model."""

from __future__ import annotations

from pathlib import Path

import cv2
import dagster as dg
import numpy as np
import pytest

from smallcrop_pipelines.capture.frames import read_image
from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.resources.disparity import (
    DISPARITY_BACKENDS,
    DisparityBackend,
    SgbmDisparity,
    TorchScriptDisparity,
)
from smallcrop_pipelines.stereo.datasets import read_middlebury_calib, read_pfm
from smallcrop_pipelines.stereo.disparity import MIN_TEXTURE_SNR, sgbm_disparity, working_range_px
from tests.stereo.synthetic import plane_pair

MB = Path(__file__).resolve().parents[1] / "data" / "middlebury2014_motorcycle_Q"
# torch 2.13 deprecates TorchScript in favour of torch.export; the backend's contract is TorchScript.
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.*` is deprecated:DeprecationWarning")

RIG = StereoRig(480, 360, 600.0, 600.0, 238.0, 181.0, 244.0, 0.06)  # fx b = 36 px m, doffs 6 px


def test_registry():
    assert DISPARITY_BACKENDS == {"sgbm": SgbmDisparity, "torchscript": TorchScriptDisparity}
    assert all(issubclass(cls, DisparityBackend) for cls in DISPARITY_BACKENDS.values())
    with pytest.raises(TypeError):
        DisparityBackend()  # abstract


class TestSgbmBackend:
    def test_plane_depth(self):
        left, right, truth = plane_pair(RIG, 0.25, seed=4)  # d = 138 px
        backend = SgbmDisparity(working_distance_m=0.25)
        disp = backend.compute(left, right, RIG)
        assert disp.shape == (360, 480) and disp.dtype == np.float32
        valid = np.isfinite(disp[:, 150:])
        assert valid.mean() > 0.95
        assert np.median(np.abs(disp[:, 150:][valid] - truth[:, 150:][valid])) < 0.5

    def test_working_distance_override(self):
        # the plane (0.25 m) lies outside the band of 0.6 m (0.4-0.8 m): nothing valid near it
        left, right, truth = plane_pair(RIG, 0.25, seed=4)
        backend = SgbmDisparity(working_distance_m=0.25)
        disp = backend.compute(left, right, RIG, working_distance_m=0.6)
        assert not (np.abs(disp - truth) < 2).any()
        valid = disp[np.isfinite(disp)]
        assert valid.size == 0 or valid.max() <= 36 / 0.4 - 6 + 2

    def test_describe(self):
        info = SgbmDisparity().describe()
        assert info["name"] == "sgbm" and info["working_distance_m"] == 0.3 and info["downscale"] == "auto"
        assert SgbmDisparity(downscale=2).describe()["downscale"] == 2
        assert info["min_texture_snr"] == MIN_TEXTURE_SNR == 2.0
        assert SgbmDisparity(min_texture_snr=None).describe()["min_texture_snr"] is None
        assert SgbmDisparity(min_texture_snr=3.0).describe()["min_texture_snr"] == 3.0

    def test_texture_filter(self):
        # pure noise on a dark constant (a flash photo's background): the default invalidates it,
        # None passes the configuration through to sgbm_disparity and keeps OpenCV's "matches"
        rng = np.random.default_rng(7)
        left, right = (
            np.clip(np.rint(10 + rng.normal(0, 1.5, (360, 480, 3))), 0, 255).astype(np.uint8)
            for _ in range(2)
        )
        lo, num = working_range_px(RIG, 0.25)
        off = SgbmDisparity(working_distance_m=0.25, min_texture_snr=None).compute(left, right, RIG)
        expected = sgbm_disparity(
            left, right, min_disparity_px=lo, num_disparities=num, min_texture_snr=None, downscale=1
        )  # a 480 px wide rig is matched at full resolution (auto_downscale)
        assert off.tobytes() == expected.tobytes()
        assert np.isfinite(off).mean() > 0.05
        assert np.isfinite(SgbmDisparity(working_distance_m=0.25).compute(left, right, RIG)).mean() < 0.002
        with pytest.raises(ValueError, match="min_texture_snr"):
            SgbmDisparity(min_texture_snr=-1.0).compute(left, right, RIG)

    def test_the_default_downscale_matches_about_720_px_wide(self):
        from dataclasses import replace

        from smallcrop_pipelines.stereo.disparity import auto_downscale

        widths = [480, 720, 1079, 1080, 1440, 1800, 1801, 2880]
        assert [auto_downscale(replace(RIG, width=w)) for w in widths] == [1, 1, 1, 2, 2, 2, 3, 4]
        left, right, _ = plane_pair(RIG, 0.25, seed=4)
        lo, num = working_range_px(RIG, 0.25)
        auto = SgbmDisparity(working_distance_m=0.25).compute(left, right, RIG)
        full = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=1)
        assert auto.tobytes() == full.tobytes()
        # what the disparities asset records beside each capture: the factor used
        assert SgbmDisparity().describe_for(RIG)["downscale"] == 1
        assert SgbmDisparity().describe_for(replace(RIG, width=1440))["downscale"] == 2
        assert SgbmDisparity(downscale=3).describe_for(RIG)["downscale"] == 3

    def test_texture_filter_off_in_a_dagster_run(self):
        left, right, truth = plane_pair(RIG, 0.25, seed=4)

        @dg.asset
        def described(disparity: DisparityBackend) -> dg.MaterializeResult:
            disp = disparity.compute(left, right, RIG)
            return dg.MaterializeResult(
                metadata={"valid": float(np.isfinite(disp).mean()), **disparity.describe()}
            )

        backend = SgbmDisparity(working_distance_m=0.25, min_texture_snr=None)
        result = dg.materialize([described], resources={"disparity": backend})
        assert result.success
        meta = result.asset_materializations_for_node("described")[0].metadata
        assert meta["valid"].value > 0.6 and meta["min_texture_snr"].value is None

    def test_bad_input(self):
        img = np.zeros((360, 480, 3), dtype=np.uint8)
        backend = SgbmDisparity()
        with pytest.raises(ValueError, match="right has"):
            backend.compute(img, img[:-1], RIG)
        with pytest.raises(ValueError, match="left must be uint8"):
            backend.compute(img.astype(np.float32), img, RIG)
        with pytest.raises(ValueError, match="rig"):
            backend.compute(img, img, {"fx": 600})
        with pytest.raises(ValueError, match="working_distance_m"):
            SgbmDisparity(working_distance_m=-1.0).compute(img, img, RIG)

    def test_in_a_dagster_asset(self):
        left, right, truth = plane_pair(RIG, 0.25, seed=4)

        @dg.asset
        def disparity_map(disparity: DisparityBackend) -> dg.MaterializeResult:
            disp = disparity.compute(left, right, RIG)
            return dg.MaterializeResult(
                metadata={"valid": float(np.isfinite(disp).mean()), **disparity.describe()}
            )

        result = dg.materialize(
            [disparity_map], resources={"disparity": SgbmDisparity(working_distance_m=0.25)}
        )
        assert result.success
        meta = result.asset_materializations_for_node("disparity_map")[0].metadata
        assert meta["name"].value == "sgbm" and meta["valid"].value > 0.6


def _middlebury_bad2(downscale: int) -> tuple[float, float, float]:
    rig = read_middlebury_calib(MB / "calib.txt")
    left, right = read_image(MB / "im0.png"), read_image(MB / "im1.png")
    gt = read_pfm(MB / "disp0GT.pfm")
    mask = cv2.imread(str(MB / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    # GT depths are 2.0-4.6 m: 3.2 m +- 45 % (1.76-4.64 m) covers them (disparities 7..86)
    backend = SgbmDisparity(working_distance_m=3.2, depth_tolerance=0.45, downscale=downscale)
    disp = backend.compute(left, right, rig)
    evaluated = (mask == 255) & np.isfinite(gt)  # non-occluded pixels with a GT disparity
    valid = np.isfinite(disp)
    wrong = np.abs(disp - gt) > 2.0  # NaN compares False: invalid pixels are not "wrong" here
    bad_all = float((wrong | ~valid)[evaluated].mean())  # invalid counted as bad
    bad_valid = float(wrong[evaluated & valid].mean())  # among SGBM's valid pixels only
    invalid = float((~valid)[evaluated].mean())
    return bad_all, bad_valid, invalid


class TestSgbmOnMiddlebury:
    """bad-2.0 on Middlebury 2014 Motorcycle (quarter size), non-occluded pixels (mask == 255).

    Reported two ways: ``bad_all`` counts pixels SGBM left invalid as bad (Middlebury's rule for
    incomplete maps), ``bad_valid`` only scores the pixels SGBM gave a disparity. Bounds are the
    values measured with OpenCV 5.1.0 plus a margin for thread-count and version drift.
    """

    def test_full_resolution(self):
        bad_all, bad_valid, invalid = _middlebury_bad2(downscale=1)
        # measured: bad_all 0.0694, bad_valid 0.0361, invalid 0.0345 (without the texture filter,
        # min_texture_snr=None: 0.0652, 0.0360, 0.0303)
        assert bad_all < 0.075
        assert bad_valid < 0.045
        assert invalid < 0.04

    def test_half_resolution(self):
        bad_all, bad_valid, invalid = _middlebury_bad2(downscale=2)
        # measured: bad_all 0.0946, bad_valid 0.0616, invalid 0.0352 (matching a 370 x 248 pair),
        # the same without the texture filter
        assert bad_all < 0.105
        assert bad_valid < 0.07
        assert invalid < 0.045


# ----------------------------------------------------------------------------- TorchScript

torch = pytest.importorskip("torch")


class Brightness(torch.nn.Module):
    """disparity = 100 * mean(left RGB) - 20 (so dark pixels give <= 0), in one of three shapes."""

    def __init__(self, layout: int = 0) -> None:
        super().__init__()
        self.layout = layout

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        d = left.mean(dim=1, keepdim=True) * 100.0 - 20.0 + 0.0 * right.mean()
        if self.layout == 1:
            return d[0]
        if self.layout == 2:
            return d[0, 0]
        return d


def _save(module: torch.nn.Module, path: Path) -> Path:
    torch.jit.script(module).save(str(path))
    return path


def _expected(image: np.ndarray) -> np.ndarray:
    rgb = image if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)
    d = (rgb.astype(np.float32) / 255.0).mean(axis=2) * 100.0 - 20.0
    return np.where(d > 0, d, np.nan).astype(np.float32)


SMALL = StereoRig(40, 30, 100.0, 100.0, 20.0, 15.0, 20.0, 0.1)  # fx b = 10 px m


@pytest.fixture
def image() -> np.ndarray:
    img = np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    img[0, :5] = 0  # -> disparity -20: NaN
    img[1, :5] = 51  # -> 100 * 0.2 - 20 = 0: NaN
    return img


class TestTorchScriptBackend:
    @pytest.mark.parametrize("layout", [0, 1, 2])
    def test_exact_output(self, tmp_path, image, layout):
        backend = TorchScriptDisparity(model_path=str(_save(Brightness(layout), tmp_path / "m.pt")))
        disp = backend.compute(image, image, SMALL)
        assert disp.shape == (30, 40) and disp.dtype == np.float32
        expected = _expected(image)
        np.testing.assert_array_equal(np.isnan(disp), np.isnan(expected))
        assert np.isnan(disp[0, :5]).all() and np.isnan(disp[1, :5]).all()
        np.testing.assert_allclose(disp, expected, rtol=1e-5, atol=1e-4)

    def test_grey_input(self, tmp_path, image):
        grey = image[:, :, 0].copy()
        backend = TorchScriptDisparity(model_path=str(_save(Brightness(), tmp_path / "m.pt")))
        np.testing.assert_allclose(backend.compute(grey, grey, SMALL), _expected(grey), rtol=1e-5, atol=1e-4)

    def test_working_distance_band(self, tmp_path, image):
        # 0.25 m +- 1/3: depths 0.1667-0.3333 m = disparities 30..60 px on this rig
        backend = TorchScriptDisparity(model_path=str(_save(Brightness(), tmp_path / "m.pt")))
        disp = backend.compute(image, image, SMALL, working_distance_m=0.25)
        expected = _expected(image)
        inside = (expected >= 30.0) & (expected <= 60.0)
        clear = ~(np.isclose(expected, 30.0, atol=1e-3) | np.isclose(expected, 60.0, atol=1e-3))
        assert inside.any() and (~inside).any()
        np.testing.assert_array_equal(np.isfinite(disp)[clear], inside[clear])
        np.testing.assert_allclose(disp[inside & clear], expected[inside & clear], rtol=1e-5)

    def test_loaded_once_per_run(self, tmp_path, image):
        path = _save(Brightness(), tmp_path / "m.pt")
        backend = TorchScriptDisparity(model_path=str(path))
        outputs = []

        @dg.asset
        def twice(disparity: DisparityBackend) -> None:
            path.unlink()  # loaded in setup_for_execution: the file is not read again
            outputs.append(disparity.compute(image, image, SMALL))
            outputs.append(disparity.compute(image, image, SMALL))

        assert dg.materialize([twice], resources={"disparity": backend}).success
        assert len(outputs) == 2
        np.testing.assert_array_equal(outputs[0], outputs[1])
        np.testing.assert_allclose(outputs[0], _expected(image), rtol=1e-5, atol=1e-4)

    def test_describe(self, tmp_path):
        path = _save(Brightness(), tmp_path / "m.pt")
        info = TorchScriptDisparity(model_path=str(path)).describe()
        assert info["name"] == "torchscript" and info["model_path"] == str(path)
        assert len(info["model_sha256"]) == 64 and info["device"] == "cpu"

    def test_missing_file(self, tmp_path):
        missing = tmp_path / "nope.pt"
        with pytest.raises(InputError, match=r"nope\.pt: TorchScript model file not found"):
            TorchScriptDisparity(model_path=str(missing)).compute(
                np.zeros((30, 40, 3), np.uint8), np.zeros((30, 40, 3), np.uint8), SMALL
            )

    @pytest.mark.parametrize("content", [b"garbage bytes", b""])
    def test_not_torchscript(self, tmp_path, content):
        path = tmp_path / "garbage.pt"
        path.write_bytes(content)
        with pytest.raises(InputError, match=r"garbage\.pt: not a TorchScript file"):
            TorchScriptDisparity(model_path=str(path)).describe()

    def test_plain_pickle_is_not_torchscript(self, tmp_path):
        path = tmp_path / "eager.pt"
        torch.save(Brightness(), str(path))
        with pytest.raises(InputError, match=r"eager\.pt: not a TorchScript file"):
            TorchScriptDisparity(model_path=str(path)).describe()

    def test_wrong_output_shape(self, tmp_path, image):
        class Wrong(torch.nn.Module):
            def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
                return left  # (1, 3, H, W)

        backend = TorchScriptDisparity(model_path=str(_save(Wrong(), tmp_path / "wrong.pt")))
        with pytest.raises(ValueError, match=r"wrong\.pt: the model returned shape \(1, 3, 30, 40\)"):
            backend.compute(image, image, SMALL)

    def test_size_must_match_rig(self, tmp_path, image):
        backend = TorchScriptDisparity(model_path=str(_save(Brightness(), tmp_path / "m.pt")))
        with pytest.raises(ValueError, match="left has"):
            backend.compute(image[:, :-1], image, SMALL)
