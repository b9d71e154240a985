"""rig.yaml parsing: exact round trips and errors that name the file and the field."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.rig import (
    StereoRig,
    UnrectifiedRig,
    encoded_rgb,
    find_rig_file,
    linear_rgb,
    load_rig,
    rig_from_dict,
    save_rig,
)
from smallcrop_pipelines.errors import InputError

RECTIFIED = {
    "width": 1440,
    "height": 1080,
    "fx": 1750.0,
    "fy": 1750.0,
    "cx": 720.0,
    "cy": 540.0,
    "baseline_m": 0.06,
}


def unrectified_dict() -> dict:
    K = [[1000.0, 0, 320.0], [0, 1000.0, 240.0], [0, 0, 1]]
    return {
        "rectified": False,
        "width": 640,
        "height": 480,
        "left": {"K": K, "dist": [0.01, -0.02, 0, 0, 0]},
        "right": {"K": K, "dist": [0, 0, 0, 0, 0]},
        "R": np.eye(3).tolist(),
        "T": [-0.06, 0.0, 0.0],
    }


def test_rectified_defaults_cx_right_to_cx():
    rig = rig_from_dict(RECTIFIED)
    assert isinstance(rig, StereoRig)
    assert rig.cx_right == 720.0 and rig.doffs_px == 0.0


def test_depth_formula_with_doffs():
    rig = rig_from_dict({**RECTIFIED, "cx_right": 730.0})
    # Z = fx B / (d + cx_right - cx) = 1750 * 0.06 / (515 + 10) = 0.2 m
    assert rig.depth_m(515.0) == pytest.approx(0.2, rel=1e-12)
    assert rig.disparity_px(0.2) == pytest.approx(515.0, rel=1e-12)
    assert math.isinf(rig.depth_m(-10.0))


def test_round_trip_both_kinds(tmp_path):
    for data in (RECTIFIED, unrectified_dict()):
        rig = rig_from_dict(data)
        path = save_rig(rig, tmp_path / "rig.yaml")
        assert load_rig(path) == rig


def test_unrectified_baseline():
    rig = rig_from_dict(unrectified_dict())
    assert isinstance(rig, UnrectifiedRig)
    assert rig.baseline_m == pytest.approx(0.06)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"baseline_m": 0}, "baseline_m"),
        ({"baseline_m": -0.06}, "baseline_m"),
        ({"baseline_m": 60.0}, "baseline_m"),
        ({"fx": 0.0}, "fx"),
        ({"fy": float("nan")}, "fy"),
        ({"cx": "left"}, "cx"),
        ({"width": 0}, "width"),
        ({"height": 10.5}, "height"),
        ({"rectified": "yes"}, "rectified"),
    ],
)
def test_absurd_rectified_fields_name_the_field(change, field):
    with pytest.raises(InputError) as err:
        rig_from_dict({**RECTIFIED, **change}, "root/rig.yaml")
    assert err.value.field == field
    assert str(err.value).startswith(f"root/rig.yaml: {field}: ")


def test_missing_field_named():
    data = dict(RECTIFIED)
    del data["baseline_m"]
    with pytest.raises(InputError, match=r"rig.yaml: baseline_m: missing"):
        rig_from_dict(data)


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d["left"].update(K=[[0, 0, 1], [0, 1, 1], [0, 0, 1]]), "left.K"),
        (lambda d: d["right"].update(K=[[1, 2], [3, 4]]), "right.K"),
        (lambda d: d.update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "R"),
        (lambda d: d.update(T=[0, 0, 0]), "T"),
        (lambda d: d.update(T=[0.06, 0]), "T"),
        (lambda d: d["left"].update(dist=[0.1, float("inf"), 0, 0, 0]), "left.dist"),
        (lambda d: d.pop("R"), "R"),
    ],
)
def test_absurd_unrectified_fields_name_the_field(mutate, field):
    data = unrectified_dict()
    mutate(data)
    with pytest.raises(InputError) as err:
        rig_from_dict(data)
    assert err.value.field == field


def test_unreadable_and_missing_files(tmp_path):
    with pytest.raises(InputError, match="rig file not found"):
        load_rig(tmp_path / "rig.yaml")
    (tmp_path / "rig.yaml").write_text("width: [1440\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_rig(tmp_path / "rig.yaml")
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump([1, 2]))
    with pytest.raises(InputError, match="must be a YAML mapping"):
        load_rig(tmp_path / "rig.yaml")


def test_nearest_ancestor_rig_wins(tmp_path):
    root = tmp_path / "root"
    frame = root / "fruitlets" / "2024-05-01" / "c1"
    frame.mkdir(parents=True)
    save_rig(rig_from_dict(RECTIFIED), root / "rig.yaml")
    assert find_rig_file(frame, root) == (root / "rig.yaml").resolve()
    save_rig(rig_from_dict({**RECTIFIED, "fx": 1000.0}), root / "fruitlets" / "rig.yaml")
    assert find_rig_file(frame, root) == (root / "fruitlets" / "rig.yaml").resolve()


def test_no_rig_up_to_root_is_an_error(tmp_path):
    root = tmp_path / "root"
    frame = root / "sorghum" / "p1" / "f000"
    frame.mkdir(parents=True)
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(RECTIFIED))  # above the root: must not be used
    with pytest.raises(InputError, match="no rig.yaml"):
        find_rig_file(frame, root)


@pytest.mark.parametrize(
    ("value", "parsed"),
    [(None, "srgb"), ("sRGB", "srgb"), ("linear", "linear"), (2.2, 2.2), ("1.8", 1.8), (1, "linear")],
)
def test_the_encoding_is_optional_srgb_by_default_and_round_trips(tmp_path, value, parsed):
    data = dict(RECTIFIED) if value is None else {**RECTIFIED, "encoding": value}
    rig = rig_from_dict(data)
    assert rig.encoding == parsed
    assert load_rig(save_rig(rig, tmp_path / "rig.yaml")) == rig
    un = rig_from_dict(unrectified_dict() if value is None else {**unrectified_dict(), "encoding": value})
    assert un.encoding == parsed and load_rig(save_rig(un, tmp_path / "un.yaml")) == un


@pytest.mark.parametrize("value", ["gamma", 0.5, 4.0, True, [2.2], float("nan")])
def test_an_absurd_encoding_names_the_field(value):
    with pytest.raises(InputError, match="encoding"):
        rig_from_dict({**RECTIFIED, "encoding": value})


def test_linear_rgb_undoes_the_srgb_curve_and_leaves_linear_images_alone():
    image = np.array([[[0, 13, 128], [188, 255, 64]]], dtype=np.uint8)
    assert linear_rgb(image, "linear") is image and linear_rgb(image, "Linear") is image
    with pytest.raises(ValueError, match="gamma"):
        linear_rgb(image, "log")
    lin = linear_rgb(image, "srgb")
    assert lin.dtype == np.uint8 and lin.shape == image.shape
    # sRGB 188 is half the light; 128 about a fifth; 255 and 0 stay
    assert lin[0, 1, 0] == 128 and lin[0, 0, 2] == 55 and lin[0, 1, 1] == 255 and lin[0, 0, 0] == 0
    assert linear_rgb(image, 2.0)[0, 0, 2] == round(255 * (128 / 255) ** 2)
    with pytest.raises(ValueError, match="uint8"):
        linear_rgb(image.astype(np.float32), "srgb")
    # encoded_rgb is its inverse, up to the 8-bit steps of the darkest values
    ramp = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for enc in ("srgb", 2.2):
        back = linear_rgb(encoded_rgb(ramp, enc), enc).astype(int)
        assert np.abs(back - ramp)[ramp >= 20].max() <= 1
