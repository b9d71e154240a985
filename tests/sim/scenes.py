"""Small hand-made scenes shared by the simulator tests."""

from __future__ import annotations

import numpy as np

from smallcrop_pipelines.sim import shapes
from smallcrop_pipelines.sim.geometry import look_at, pose, rotation_matrix
from smallcrop_pipelines.sim.scene import CameraSpec, Mesh, Scene, SceneObject, TagSpec

#: A small camera for fast tests: 320×240, fx = 400 px, 6 cm baseline.
SMALL = CameraSpec(320, 240, 400.0, 400.0, 160.0, 120.0, 0.06, 0.001)


def plane_object(
    depth_m: float, half_m: float, *, kind: str = "other", obj_id: int = 0, rgb=(150, 150, 150)
) -> SceneObject:
    """A square of side 2·half_m at z = depth_m facing a camera at the origin looking +z."""
    v, f = shapes.plane(2 * half_m, 2 * half_m, n=2)
    v[:, 2] = depth_m
    return SceneObject(
        f"meshes/{kind}_{obj_id:03d}.ply", kind, obj_id, Mesh(v, f, np.tile(np.uint8(rgb), (len(v), 1)))
    )


def sphere_object(centre, radius_m: float, obj_id: int, *, kind: str = "fruitlet") -> SceneObject:
    v, f = shapes.ellipsoid((radius_m, radius_m, radius_m), n_lat=16, n_lon=32)
    return SceneObject(
        f"meshes/{kind}_{obj_id:03d}.ply",
        kind,
        obj_id,
        Mesh(v + np.asarray(centre), f, np.tile(np.uint8([90, 160, 40]), (len(v), 1))),
        diameter_mm=2000 * radius_m,
        centre_m=np.asarray(centre, dtype=float),
    )


def tag_facing_origin(tag_id: int, centre, size_m: float = 0.03) -> TagSpec:
    """A tag at ``centre`` whose pattern faces a camera at the origin (tag axes = camera axes)."""
    return TagSpec(tag_id, size_m, pose(np.eye(3), np.asarray(centre, dtype=float)))


def viewing_pose(
    T_world_tag: np.ndarray, distance_m: float, yaw_deg: float, pitch_deg: float, roll_deg: float
) -> np.ndarray:
    """T_world_camera looking at a tag's centre from its pattern side, at an oblique angle."""
    R = T_world_tag[:3, :3]
    direction = (
        rotation_matrix(R[:, 1], np.deg2rad(yaw_deg))
        @ rotation_matrix(R[:, 0], np.deg2rad(pitch_deg))
        @ (-R[:, 2])
    )
    eye = T_world_tag[:3, 3] + distance_m * direction
    T = look_at(eye, T_world_tag[:3, 3], up=-R[:, 1])
    return T @ pose(rotation_matrix([0, 0, 1], np.deg2rad(roll_deg)), np.zeros(3))


def plane_scene(depth_m: float = 0.3, half_m: float = 0.05) -> Scene:
    """One grey plane at ``depth_m`` (a ``2·half_m`` square), camera at the origin looking +z."""
    return Scene(SMALL, np.eye(4), (plane_object(depth_m, half_m),), ())
