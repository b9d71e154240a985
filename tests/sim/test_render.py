"""Renderer: exact ray casting, exact stereo disparity, shuffled labels, detectable tags."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.sim import apriltag
from smallcrop_pipelines.sim.geometry import invert, look_at, pose, rotation_matrix
from smallcrop_pipelines.sim.render import KIND_CODES, Renderer, project_points
from smallcrop_pipelines.sim.scene import Mesh, Scene, SceneObject
from tests.sim.scenes import SMALL, plane_object, plane_scene, sphere_object, tag_facing_origin, viewing_pose


def _pixel_rays(rig):
    u, v = np.meshgrid(np.arange(rig.width), np.arange(rig.height))
    return (u - rig.cx) / rig.fx, (v - rig.cy) / rig.fy


class TestRayCasting:
    """Open3D-test style: a known quad, rays that hit and rays that miss, exact depth."""

    def test_plane_depth_exact_and_nan_outside(self):
        scene = plane_scene(0.3, 0.05)
        view = Renderer(scene).render(np.eye(4), np.random.default_rng(0))
        x, y = _pixel_rays(SMALL.rig)
        inside = (np.abs(x * 0.3) < 0.05 - 1e-9) & (np.abs(y * 0.3) < 0.05 - 1e-9)
        outside = (np.abs(x * 0.3) > 0.05 + 1e-9) | (np.abs(y * 0.3) > 0.05 + 1e-9)
        assert inside.sum() > 10000 and outside.sum() > 10000
        np.testing.assert_allclose(view.depth_m[inside], 0.3, rtol=1e-6)
        assert np.isnan(view.depth_m[outside]).all()
        assert view.depth_m.dtype == np.float32
        assert (view.kind_mask[inside] == KIND_CODES["other"]).all() and (view.kind_mask[outside] == 0).all()
        assert (view.instance_mask[outside] == 0).all()
        assert (view.left[outside] <= 6).all()  # black background + sensor noise

    def test_tilted_plane_depth(self):
        """A plane z = 0.3 + 0.5 x seen from the origin: Z = 0.3 / (1 - 0.5 x/z)."""
        v = np.array(
            [[-0.2, -0.2, 0.3 - 0.1], [0.2, -0.2, 0.3 + 0.1], [0.2, 0.2, 0.3 + 0.1], [-0.2, 0.2, 0.3 - 0.1]]
        )
        mesh = Mesh(v, [[0, 1, 2], [0, 2, 3]], np.full((4, 3), 100, np.uint8))
        scene = Scene(SMALL, np.eye(4), (SceneObject("meshes/other_000.ply", "other", 0, mesh),), ())
        depth = Renderer(scene).render(np.eye(4), np.random.default_rng(0)).depth_m
        x, _ = _pixel_rays(SMALL.rig)
        np.testing.assert_allclose(depth, 0.3 / (1 - 0.5 * x), rtol=1e-5)

    def test_camera_pose_and_right_eye(self):
        """The same plane seen from a moved camera; the right eye is +baseline along camera x."""
        T = look_at([0.3, 0.0, 0.3], [0.0, 0.0, 0.3], up=[0, -1, 0])  # looks along -x
        v, f = (
            np.array([[0.0, -0.1, 0.2], [0.0, 0.1, 0.2], [0.0, 0.1, 0.4], [0.0, -0.1, 0.4]]),
            [[0, 1, 2], [0, 2, 3]],
        )
        scene = Scene(
            SMALL,
            T,
            (SceneObject("meshes/other_000.ply", "other", 0, Mesh(v, f, np.full((4, 3), 90, np.uint8))),),
            (),
        )
        r = Renderer(scene)
        for eye in ("left", "right"):
            hits = r.cast(T, eye=eye)
            hit = hits.surface >= 0
            p = hits.origin + hits.t_hit[hit, None] * hits.directions[hit]
            np.testing.assert_allclose(p[:, 0], 0.0, atol=1e-6)
            np.testing.assert_allclose(hits.t_hit[hit], 0.3, rtol=1e-5)
        np.testing.assert_allclose(r.cast(T, eye="right").origin - T[:3, 3], T[:3, 0] * SMALL.baseline_m)

    def test_barycentric_convention(self):
        """hit = (1-u-v) v0 + u v1 + v v2 — the convention the shading interpolates with."""
        scene = Scene(SMALL, np.eye(4), (sphere_object((0.0, 0.0, 0.2), 0.03, 0),), ())
        r = Renderer(scene)
        hits = r.cast(np.eye(4))
        hit = np.flatnonzero(hits.surface >= 0)
        mesh = scene.objects[0].mesh
        tri = mesh.triangles[hits.triangle[hit]]
        u, v = hits.uv[hit, 0:1], hits.uv[hit, 1:2]
        p = (
            (1 - u - v) * mesh.vertices_m[tri[:, 0]]
            + u * mesh.vertices_m[tri[:, 1]]
            + v * mesh.vertices_m[tri[:, 2]]
        )
        np.testing.assert_allclose(p, hits.t_hit[hit, None] * hits.directions[hit], atol=2e-6)

    def test_cast_rays_hit_and_miss(self):
        r = Renderer(plane_scene(0.3, 0.05))
        t, surface = r.cast_rays(np.zeros(3), np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))
        np.testing.assert_allclose(t[0], 0.15, rtol=1e-6)
        assert surface.tolist() == [0, -1, -1] and np.isinf(t[1:]).all()

    def test_bad_pose(self):
        with pytest.raises(ValueError, match="T_world_camera"):
            Renderer(plane_scene()).render(np.eye(3), np.random.default_rng(0))


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)


def _disparity(left: np.ndarray, right: np.ndarray, row: slice, col: slice, max_d: int) -> float:
    """Integer block match (SSD) of a left patch along the right row, refined by phase correlation."""
    gl, gr = _gray(left), _gray(right)
    patch = gl[row, col]
    costs = [np.sum((gr[row, col.start - d : col.stop - d] - patch) ** 2) for d in range(max_d)]
    d0 = int(np.argmin(costs))
    (shift, _), _ = cv2.phaseCorrelate(gr[row, col.start - d0 : col.stop - d0], patch)
    return d0 + shift


class TestStereo:
    @pytest.mark.parametrize("depth_m", [0.25, 0.31, 0.42])
    def test_plane_disparity_is_fx_b_over_z(self, depth_m):
        scene = plane_scene(depth_m, 0.3)
        view = Renderer(scene).render(np.eye(4), np.random.default_rng(1))
        expected = SMALL.fx * SMALL.baseline_m / depth_m
        assert expected == pytest.approx(SMALL.rig.disparity_px(depth_m))
        d = _disparity(view.left, view.right, slice(60, 188), slice(160, 288), 140)
        assert d == pytest.approx(expected, abs=0.1)

    def test_textured_and_lit(self):
        view = Renderer(plane_scene(0.3, 0.3)).render(np.eye(4), np.random.default_rng(2))
        g = _gray(view.left)[40:200, 60:260]
        assert g.std() > 12  # the texture is visible
        assert np.abs(np.diff(g, axis=1)).mean() > 3  # and has pixel-scale detail
        assert g[60:100, 80:120].mean() > g[:20, :20].mean()  # flash fall-off towards the corners
        assert view.left.max() < 255 or (view.left == 255).mean() < 0.01  # auto exposure

    def test_supersampling(self):
        scene = plane_scene(0.3, 0.05)
        a = Renderer(scene).render(np.eye(4), np.random.default_rng(0))
        b = Renderer(scene, supersample=2).render(np.eye(4), np.random.default_rng(0))
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.kind_mask, b.kind_mask)
        inside = np.isfinite(a.depth_m)
        inner = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        diff = np.abs(a.left.astype(int) - b.left.astype(int))[inner]
        assert diff.mean() < 12  # same picture, slightly smoother

    def test_threads_do_not_change_the_result(self):
        scene = _four_spheres()
        a = Renderer(scene, threads=1).render(np.eye(4), np.random.default_rng(9))
        b = Renderer(scene, threads=2).render(np.eye(4), np.random.default_rng(9))
        for name in ("left", "right", "depth_m", "instance_mask", "kind_mask"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))

    def test_deterministic(self):
        r = Renderer(plane_scene(0.3, 0.3))
        a, b = (r.render(np.eye(4), np.random.default_rng(5)) for _ in range(2))
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
        c = r.render(np.eye(4), np.random.default_rng(6))
        assert not np.array_equal(a.left, c.left)  # sensor noise follows the rng


def _four_spheres() -> Scene:
    objects = tuple(
        sphere_object((x, y, 0.25), 0.012, i)
        for i, (x, y) in enumerate([(-0.03, -0.02), (0.03, -0.02), (-0.03, 0.02), (0.03, 0.02)])
    )
    objects += (plane_object(0.4, 0.3, kind="other", obj_id=10),)
    return Scene(SMALL, np.eye(4), objects, ())


class TestMasks:
    def test_labels_shuffled_but_same_objects(self):
        r = Renderer(_four_spheres())
        views = [r.render(np.eye(4), np.random.default_rng(seed)) for seed in range(6)]
        id_maps = []
        for v in views:
            assert sorted(v.label_to_id) == [1, 2, 3, 4, 5] and sorted(v.label_to_id.values()) == [
                0,
                1,
                2,
                3,
                10,
            ]
            lut = np.full(6, -1)
            for label, obj_id in v.label_to_id.items():
                lut[label] = obj_id
            id_maps.append(lut[v.instance_mask])
        for m in id_maps[1:]:
            np.testing.assert_array_equal(m, id_maps[0])  # same pixels -> same objects
        assert len({tuple(sorted(v.label_to_id.items())) for v in views}) > 1  # labels differ
        assert {int(v.instance_mask[120, 160]) for v in views} != {
            views[0].instance_mask[120, 160]
        }  # no fixed label per object

    def test_instance_mask_matches_projection(self):
        scene = _four_spheres()
        view = Renderer(scene).render(np.eye(4), np.random.default_rng(0))
        id_to_label = {v: k for k, v in view.label_to_id.items()}
        uv, z = project_points([o.centre_m for o in scene.objects[:4]], np.eye(4), SMALL.rig)
        for k, (u, v) in enumerate(np.rint(uv).astype(int)):
            assert view.instance_mask[v, u] == id_to_label[k]
            assert view.kind_mask[v, u] == KIND_CODES["fruitlet"]
            assert view.depth_m[v, u] == pytest.approx(z[k] - 0.012, abs=2e-4)  # front of the sphere
        area = (view.instance_mask == id_to_label[0]).sum()
        assert area == pytest.approx(np.pi * (0.012 * SMALL.fx / 0.25) ** 2, rel=0.05)

    def test_depth_noise(self):
        r = Renderer(plane_scene(0.3, 0.3))
        d = r.render(np.eye(4), np.random.default_rng(0), depth_noise=True).depth_m
        assert abs(np.nanstd(d) - SMALL.depth_noise_m) < 1e-4
        assert abs(np.nanmean(d) - 0.3) < 1e-4

    def test_wind_moves_plant_objects_only(self):
        leaf = plane_object(0.3, 0.02, kind="leaf", obj_id=0)
        board = plane_object(0.4, 0.3, kind="other", obj_id=1)
        scene = Scene(SMALL, np.eye(4), (leaf, board), (), wind_translation_std_m=0.004)
        r = Renderer(scene)
        v = r.render(np.eye(4), np.random.default_rng(3))
        assert np.linalg.norm(v.wind_offset_m) > 0
        centre = v.depth_m[120, 160]
        assert centre == pytest.approx(0.3 + v.wind_offset_m[2], abs=1e-6)
        assert v.depth_m[5, 5] == pytest.approx(0.4, abs=1e-6)  # the board does not move
        calm = r.render(np.eye(4), np.random.default_rng(3), wind=False)
        assert calm.depth_m[120, 160] == pytest.approx(0.3, abs=1e-6)


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


POSES = [  # (distance_m, yaw_deg, pitch_deg, roll_deg)
    (0.25, 0, 5, 0),
    (0.30, 35, 10, 20),
    (0.22, -50, -15, -70),
    (0.35, 20, 55, 140),
    (0.28, 60, 0, 45),
]


class TestAprilTag:
    """The rendered tag is found by pupil_apriltags with its id, corners and pose.

    The AprilTag library puts pixel centres at +0.5 px (OpenCV, and this renderer, at integer
    coordinates), so the detector gets ``cx + 0.5, cy + 0.5`` and its corners are shifted back.
    Near-frontal views are ill-conditioned for 4-corner pose estimation (0.3 px of corner error
    tilts a 100 px tag by several degrees, even in real images), hence the looser bound there.
    """

    @pytest.fixture(scope="class")
    @classmethod
    def detector(cls):
        return apriltag.make_detector()

    @pytest.mark.parametrize("tag_id", [7, 211])
    @pytest.mark.parametrize("view", POSES, ids=[f"d{p[0]}_yaw{p[1]}_pitch{p[2]}" for p in POSES])
    def test_detected_with_id_corners_and_pose(self, detector, tag_id, view):
        cam = dataclasses.replace(SMALL, width=640, height=480, fx=800.0, fy=800.0, cx=320.0, cy=240.0)
        T_world_tag = pose(rotation_matrix([1, 0.3, 0], 1.9), [0.4, -0.1, 1.2])
        tag = dataclasses.replace(tag_facing_origin(tag_id, (0, 0, 0)), T_world_tag=T_world_tag)
        scene = Scene(cam, np.eye(4), (), (tag,))
        T = viewing_pose(T_world_tag, *view)
        img = Renderer(scene).render(T, np.random.default_rng(0)).left
        dets = detector.detect(
            _gray(img).astype(np.uint8),
            estimate_tag_pose=True,
            camera_params=(cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5),
            tag_size=0.03,
        )
        assert [d.tag_id for d in dets] == [tag_id]
        corners_world = apriltag.border_corners_tag_m(0.03) @ T_world_tag[:3, :3].T + T_world_tag[:3, 3]
        uv, _ = project_points(corners_world, T, cam.rig)
        np.testing.assert_allclose(dets[0].corners - 0.5, uv, atol=0.8)  # same order, sub-pixel
        T_cam_tag = invert(T) @ T_world_tag
        assert np.linalg.norm(dets[0].pose_t.ravel() - T_cam_tag[:3, 3]) < 0.003
        off_axis = np.rad2deg(
            np.arccos(-T_cam_tag[:3, 2] @ (-T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])))
        )
        assert _rotation_angle_deg(dets[0].pose_R, T_cam_tag[:3, :3]) < (3.0 if off_axis > 20 else 6.0)


def test_tag_back_is_plain_grey():
    """Seen from behind (+z side), a tag is a uniform grey card, not its pattern."""
    tag = tag_facing_origin(5, (0.0, 0.0, 0.25))
    front = Renderer(Scene(SMALL, np.eye(4), (), (tag,)), image_noise_dn=0.0)
    T_back = look_at([0.0, 0.0, 0.5], [0.0, 0.0, 0.25], up=[0, -1, 0])
    v_front = front.render(np.eye(4), np.random.default_rng(0))
    v_back = front.render(T_back, np.random.default_rng(0))
    on_front, on_back = v_front.kind_mask == KIND_CODES["tag"], v_back.kind_mask == KIND_CODES["tag"]
    assert on_front.sum() > 2000 and on_back.sum() > 500
    assert _gray(v_front.left)[on_front].std() > 50  # black and white cells
    inner = cv2.erode(on_back.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert _gray(v_back.left)[inner].std() < 8.0  # only the smooth flash fall-off
