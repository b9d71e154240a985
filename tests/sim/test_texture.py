"""Procedural texture: a deterministic, contrasty, mm-scale function of the 3-D point."""

from __future__ import annotations

import numpy as np
import pytest

from smallcrop_pipelines.sim import texture


def _line(n: int, step_m: float, start=(0.01, 0.02, 0.3), direction=(1.0, 0.0, 0.0)) -> np.ndarray:
    return np.asarray(start) + np.arange(n)[:, None] * step_m * np.asarray(direction)


def _autocorr(values: np.ndarray, lag: int) -> float:
    v = values - values.mean()
    return float(np.mean(v[:-lag] * v[lag:]) / np.mean(v * v))


class TestNoise:
    def test_shape_dtype_range(self):
        pts = np.random.default_rng(0).uniform(-1, 1, (5000, 3))
        n = texture.noise(pts)
        assert n.shape == (5000,) and n.dtype == np.float32
        assert 0.0 <= n.min() and n.max() <= 1.0
        assert abs(float(n.mean()) - 0.5) < 0.02

    def test_bad_input(self):
        with pytest.raises(ValueError, match="points_m"):
            texture.noise(np.zeros((4, 2)))
        with pytest.raises(ValueError, match="scale_m"):
            texture.noise(np.zeros((4, 3)), scale_m=0.0)
        assert texture.noise(np.zeros((0, 3))).shape == (0,)

    def test_function_of_the_point_alone(self):
        """Same value for a point alone, in any batch, in any order, in any call."""
        pts = np.random.default_rng(1).uniform(-0.5, 0.5, (3001, 3))
        a = texture.noise(pts)
        b = texture.noise(pts[::-1])[::-1]
        c = np.array([texture.noise(pts[k : k + 1])[0] for k in (0, 17, 1500, 3000)])
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a[[0, 17, 1500, 3000]], c)
        np.testing.assert_array_equal(a, texture.noise(pts.astype(np.float32)))

    def test_lookup_is_trilinear_value_noise(self):
        """The cv2.remap atlas lookup equals trilinear interpolation of the hashed lattice."""
        lattice = texture._lattice()
        q = np.random.default_rng(2).uniform(-100, 100, (1024, 3)).astype(np.float32)
        got = texture._lookup(q[:, 0].copy(), q[:, 1].copy(), q[:, 2].copy())
        f = np.floor(q).astype(int)
        fr = q - f
        ref = np.zeros(len(q))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (
                        np.where(dx, fr[:, 0], 1 - fr[:, 0])
                        * np.where(dy, fr[:, 1], 1 - fr[:, 1])
                        * np.where(dz, fr[:, 2], 1 - fr[:, 2])
                    )
                    P = texture.PERIOD
                    ref += w * lattice[(f[:, 2] + dz) % P, (f[:, 1] + dy) % P, (f[:, 0] + dx) % P]
        np.testing.assert_allclose(got, ref, atol=1e-3)  # remap's fixed-point weights: 1/32 steps

    def test_millimetre_scale(self):
        """Smooth below 0.1 mm, decorrelated beyond the 3 mm cell: detail for 5–11 px windows."""
        for direction in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (0.6, 0.0, 0.8)):
            v = texture.noise(_line(20000, 1e-5, direction=direction))  # 0.01 mm steps, 20 cm
            assert _autocorr(v, 10) > 0.95  # 0.1 mm
            assert _autocorr(v, 100) < 0.75  # 1 mm: fine octaves
            assert abs(_autocorr(v, 400)) < 0.3  # 4 mm

    def test_not_periodic(self):
        """The 64-cell lattice period never shows: values one period apart are unrelated."""
        for period_m in (64 * texture.DEFAULT_SCALE_M, 64 * texture.DEFAULT_SCALE_M * texture.OCTAVE_RATIO):
            p = np.random.default_rng(3).uniform(-0.2, 0.2, (20000, 3))
            for axis in range(3):
                shift = np.zeros(3)
                shift[axis] = period_m
                a, b = texture.noise(p), texture.noise(p + shift)
                assert abs(np.corrcoef(a, b)[0, 1]) < 0.3


class TestBrightness:
    def test_contrast(self):
        pts = np.random.default_rng(4).uniform(-0.05, 0.05, (20000, 3))
        f = texture.brightness(pts)
        assert 0.12 < float(f.std()) < 0.4  # about ±20 % with the default contrast
        assert abs(float(f.mean()) - 1.0) < 0.03
        np.testing.assert_array_equal(texture.brightness(pts, contrast=0.0), np.ones(len(pts), np.float32))

    def test_colours_modulate_base(self):
        pts = np.random.default_rng(5).uniform(-0.05, 0.05, (100, 3))
        base = np.array([0.5, 0.6, 0.2])
        c = texture.texture_colors(pts, base)
        ratio = c / base
        np.testing.assert_allclose(ratio[:, 0], ratio[:, 1], rtol=1e-5)
        np.testing.assert_allclose(ratio[:, 0], texture.brightness(pts), rtol=1e-5)

    def test_objects_get_their_own_texture(self):
        pts = np.random.default_rng(6).uniform(-0.05, 0.05, (5000, 3))
        a = texture.noise(pts + texture.seed_offset_m(0))
        b = texture.noise(pts + texture.seed_offset_m(1))
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.2
        np.testing.assert_array_equal(texture.seed_offset_m(7), texture.seed_offset_m(7))
