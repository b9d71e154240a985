"""Stereo renderer for simulated scenes (ray casting with ``open3d.t.geometry.RaycastingScene``).

Build a :class:`Renderer` once per scene, then call :meth:`Renderer.render` per view::

    renderer = Renderer(scene)
    view = renderer.render(T_world_camera, np.random.default_rng(0))
    view.left, view.right          # (H, W, 3) uint8 rectified stereo pair
    view.depth_m                   # (H, W) float32 z-depth of the left camera, NaN = no hit
    view.instance_mask             # (H, W) int32, labels shuffled per image (0 = none)
    view.label_to_id               # truth only: label -> scene object id

Camera model: the rectified pinhole of :class:`~smallcrop_pipelines.sim.scene.CameraSpec`;
pixel ``(u, v)`` has its centre at integer coordinates (OpenCV convention) and looks along
``((u - cx) / fx, (v - cy) / fy, 1)``. The right camera is the left one moved by
``+baseline_m`` along the left camera's x axis, so a point at depth ``Z`` has disparity
``fx * baseline_m / Z > 0``.

Shading: Lambertian surfaces lit by a flash that sits between the two lenses (one light for
both images, as on the thesis' flash stereo camera, so the two images agree photometrically)::

    value = albedo * texture * (ambient + cos(incidence) * (working_distance_m / r)²) * exposure

with ``r`` the distance flash–surface and ``exposure`` automatic per view (the same for both
images); then sensor noise (``image_noise_dn``) and 8-bit quantisation. No cast
shadows, no specular highlights; surfaces are two-sided. AprilTags are flat squares whose
albedo is their real black/white pattern (:mod:`smallcrop_pipelines.sim.apriltag`); the back of
a tag is plain grey.

Wind (``scene.wind_translation_std_m``): every plant object (kinds in
:data:`~smallcrop_pipelines.sim.scene.PLANT_KINDS`) is moved by one random offset per view;
objects of kind ``other`` and tags stay put. The texture moves with the object.

Speed: about 0.1 s of ray casting per 1.5 Mpx image on 2 cores plus numpy shading; see
``tests/sim/test_render.py`` and the module's report for measured times.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.sim import apriltag, texture
from smallcrop_pipelines.sim.scene import PLANT_KINDS, Scene

#: Codes of :attr:`RenderedView.kind_mask`.
KIND_CODES = {"background": 0, "fruitlet": 1, "leaf": 2, "branch": 3, "stem": 4, "other": 5, "tag": 6}
#: Automatic exposure puts the 99.5th percentile of the lit pixels of the left image here.
AUTO_EXPOSURE_TARGET = 0.9
#: Std of the sum of two independent uniform bytes (0..255 each).
_TRIANGULAR_STD = float(np.sqrt(2 * (256**2 - 1) / 12))
#: Albedo of the back of a tag (a grey card).
TAG_BACK_ALBEDO = 0.5
#: Above this angle between the interpolated vertex normal and the face normal the face normal
#: is used (sharp edges of boxes and boards stay sharp).
_CREASE_COS = float(np.cos(np.deg2rad(35.0)))


@dataclass(frozen=True, eq=False)
class RenderedView:
    """One rendered stereo view.

    Attributes:
        left, right: (H, W, 3) uint8 RGB, rectified.
        depth_m: (H, W) float32 z-depth of the left camera in metres; NaN where nothing is hit
            (with Gaussian noise of ``camera.depth_noise_m`` when ``depth_noise=True``).
        instance_mask: (H, W) int32 instance labels of scene objects in the left image;
            0 = background or tag. Labels are a random permutation of 1..n_objects per image.
        kind_mask: (H, W) uint8 :data:`KIND_CODES` of the left image.
        label_to_id: truth only — instance label -> scene object id.
        T_world_camera: (4, 4) pose of the left camera.
        rig: the rectified rig of the pair.
        wind_offset_m: (3,) the offset applied to the plant objects in this view.
    """

    left: np.ndarray
    right: np.ndarray
    depth_m: np.ndarray
    instance_mask: np.ndarray
    kind_mask: np.ndarray
    label_to_id: dict[int, int]
    T_world_camera: np.ndarray
    rig: StereoRig
    wind_offset_m: np.ndarray


@dataclass(frozen=True, eq=False)
class RayHits:
    """Raw ray-casting result for one camera (flattened row-major over the image).

    Attributes:
        t_hit: (N,) float32 ray parameter = z-depth in the camera (inf where nothing is hit).
        surface: (N,) int32 index of the hit surface (objects first, then tags); -1 = miss.
        triangle: (N,) int32 global triangle index (valid where ``surface >= 0``).
        uv: (N, 2) float32 barycentric coordinates (hit = (1-u-v)·v0 + u·v1 + v·v2).
        face_normal: (N, 3) float32 unit normal of the hit triangle (world frame).
        directions: (N, 3) float32 world ray directions (camera z component = 1).
        origin: (3,) float64 camera centre in the world.
    """

    t_hit: np.ndarray
    surface: np.ndarray
    triangle: np.ndarray
    uv: np.ndarray
    face_normal: np.ndarray
    directions: np.ndarray
    origin: np.ndarray


def project_points(
    points_world: np.ndarray, T_world_camera: np.ndarray, rig: StereoRig, *, eye: str = "left"
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the left (or right) rectified image.

    Args:
        points_world: (N, 3) points in metres.
        T_world_camera: (4, 4) pose of the left camera.
        rig: the rectified rig (the right camera is at ``+baseline_m`` along the left x axis).
        eye: ``"left"`` or ``"right"``.

    Returns:
        ``(uv_px, z_m)``: (N, 2) float64 pixel coordinates (NaN behind the camera) and (N,)
        float64 depth along the optical axis.
    """
    points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_camera must have shape (4, 4) (got {T.shape})")
    if eye not in ("left", "right"):
        raise ValueError(f"eye must be 'left' or 'right' (got {eye!r})")
    cam = (points - T[:3, 3]) @ T[:3, :3]
    if eye == "right":
        cam[:, 0] -= rig.baseline_m
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        cx = rig.cx_right if eye == "right" else rig.cx
        uv = np.stack([rig.fx * cam[:, 0] / z + cx, rig.fy * cam[:, 1] / z + rig.cy], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


class Renderer:
    """Ray-casting stereo renderer of one :class:`~smallcrop_pipelines.sim.scene.Scene`.

    Args:
        scene: the scene; its geometry is uploaded once.
        ambient: ambient light relative to the flash at the working distance.
        working_distance_m: distance at which the flash's irradiance is 1 (head-on).
        exposure: gain from radiance to [0, 1] image values (clipped); ``None`` (default):
            automatic, per view — the gain that puts the 99.5th percentile of the left image's
            lit pixels at :data:`AUTO_EXPOSURE_TARGET` (like a flash camera's metering), used
            for both images.
        image_noise_dn: std of the sensor noise in 8-bit digital numbers (0 = none); the noise
            is triangular (sum of two uniforms), independent per pixel and channel.
        supersample: rays per pixel along each axis (1 = one ray at the pixel centre); images are
            box-filtered back to the native size, depth and masks come from pixel-centre rays.
        texture_scale_m: cell size of the coarsest texture octave.
        texture_contrast: strength of the texture (0 = plain vertex colours).
        background_rgb: (3,) value in [0, 1] where no ray hits (before exposure).
        threads: 2 shades the left and right image in parallel threads (same result as 1).
    """

    def __init__(
        self,
        scene: Scene,
        *,
        ambient: float = 0.08,
        working_distance_m: float = 0.3,
        exposure: float | None = None,
        image_noise_dn: float = 1.0,
        supersample: int = 1,
        texture_scale_m: float = texture.DEFAULT_SCALE_M,
        texture_contrast: float = 0.4,
        background_rgb: tuple[float, float, float] = (0.0, 0.0, 0.0),
        threads: int = 2,
    ) -> None:
        import open3d as o3d

        if not working_distance_m > 0:
            raise ValueError(f"working_distance_m must be > 0 (got {working_distance_m})")
        if exposure is not None and not exposure > 0:
            raise ValueError(f"exposure must be > 0 or None (got {exposure})")
        if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
            raise ValueError(f"supersample must be an integer >= 1 (got {supersample!r})")
        if image_noise_dn < 0:
            raise ValueError(f"image_noise_dn must be >= 0 (got {image_noise_dn})")
        self.scene = scene
        self.rig = scene.camera.rig
        self.ambient = float(ambient)
        self.working_distance_m = float(working_distance_m)
        self.exposure = None if exposure is None else float(exposure)
        self.image_noise_dn = float(image_noise_dn)
        self.supersample = supersample
        self.texture_scale_m = float(texture_scale_m)
        self.texture_contrast = float(texture_contrast)
        self.background_rgb = np.asarray(background_rgb, dtype=np.float32).reshape(3)
        self.threads = int(threads)
        self._o3d = o3d

        # ---- surfaces: the scene's objects in order, then its tags
        wind = scene.wind_translation_std_m > 0
        meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        kinds, groups, tex_off, smooth, uniform, surf_rgb = [], [], [], [], [], []
        for obj in scene.objects:
            m = obj.mesh
            normals = m.vertex_normals()
            colors = m.colors.astype(np.float32) / 255.0
            meshes.append((m.vertices_m, m.triangles, normals, colors))
            kinds.append(KIND_CODES[obj.kind])
            groups.append(0 if (wind and obj.kind in PLANT_KINDS) else 1)
            tex_off.append(texture.seed_offset_m(obj.id))
            # smooth: vertex normals differ from the face normals (a curved surface)
            a, b, c = (m.vertices_m[m.triangles[:, k]] for k in range(3))
            face = np.cross(b - a, c - a)
            face /= np.maximum(np.linalg.norm(face, axis=1, keepdims=True), 1e-30)
            dev = min(
                float(np.min(np.einsum("ij,ij->i", normals[m.triangles[:, k]], face))) for k in range(3)
            )
            smooth.append(dev < np.cos(np.deg2rad(0.5)))
            used = np.unique(m.triangles)
            uniform.append(bool(np.all(m.colors[used] == m.colors[used[0]])))
            surf_rgb.append(colors[used[0]])
        self._tags = list(scene.tags)
        for tag in self._tags:
            v_tag, f_tag = apriltag.quad_tag_m(tag.size_m)
            R, t = tag.T_world_tag[:3, :3], tag.T_world_tag[:3, 3]
            meshes.append(
                (v_tag @ R.T + t, f_tag, np.repeat((-R[:, 2])[None], 4, axis=0), np.ones((4, 3), np.float32))
            )
            kinds.append(KIND_CODES["tag"])
            groups.append(1)
            tex_off.append(np.zeros(3))
            smooth.append(False)
            uniform.append(True)
            surf_rgb.append(np.ones(3, np.float32))
        self.n_objects = len(scene.objects)
        self.n_surfaces = len(meshes)
        # per-surface tables, with one extra entry at index -1 for "no hit"
        self._kind_code = np.asarray(kinds + [KIND_CODES["background"]], dtype=np.uint8)
        self._group = np.asarray(groups + [1], dtype=np.int32)
        self._smooth = np.asarray(smooth + [False], dtype=bool)
        self._uniform = np.asarray(uniform + [True], dtype=bool)
        self._is_tag = np.zeros(self.n_surfaces + 1, dtype=bool)
        self._is_tag[self.n_objects : self.n_surfaces] = True
        rgb = np.asarray(surf_rgb + [np.zeros(3)], dtype=np.float32).reshape(-1, 3)
        self._surf_rgb = [np.ascontiguousarray(rgb[:, k]) for k in range(3)]
        off = np.asarray(tex_off + [np.zeros(3)], dtype=np.float32).reshape(-1, 3)
        self._tex_off = [np.ascontiguousarray(off[:, k]) for k in range(3)]

        # ---- global vertex / triangle tables (structure of arrays: one contiguous array per column)
        tri_offset, n_vert, n_tri = [], 0, 0
        all_f, all_n, all_c = [], [], []
        for v, f, nrm, col in meshes:
            tri_offset.append(n_tri)
            all_f.append(f.astype(np.int64) + n_vert)
            all_n.append(nrm)
            all_c.append(col)
            n_vert += len(v)
            n_tri += len(f)
        F = np.concatenate(all_f) if all_f else np.zeros((0, 3), np.int64)
        Nv = np.concatenate(all_n).astype(np.float32) if all_n else np.zeros((0, 3), np.float32)
        Cv = np.concatenate(all_c).astype(np.float32) if all_c else np.zeros((0, 3), np.float32)
        self._tri_offset = np.asarray(tri_offset + [n_tri], dtype=np.int32)
        self._tri_offset_of = np.asarray(tri_offset + [0], dtype=np.int32)  # per surface, [-1] = 0
        self._F = [np.ascontiguousarray(F[:, k].astype(np.int32)) for k in range(3)]
        self._Nv = [np.ascontiguousarray(Nv[:, k]) for k in range(3)]
        self._Cv = [np.ascontiguousarray(Cv[:, k]) for k in range(3)]

        # ---- one RaycastingScene per group (0: plant objects that move with the wind, 1: static)
        self._scenes: list[tuple[object, np.ndarray, bool]] = []
        for g in (0, 1):
            members = np.flatnonzero(self._group[: self.n_surfaces] == g)
            if members.size == 0:
                continue
            rc = o3d.t.geometry.RaycastingScene()
            geom_to_surface = np.full(members.size + 1, -1, dtype=np.int32)  # [-1]: miss
            for s in members:
                v, f = meshes[s][0], meshes[s][1]
                gid = rc.add_triangles(
                    o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
                    o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)),
                )
                geom_to_surface[gid] = s
            self._scenes.append((rc, geom_to_surface, g == 0))
        self._dirs_cache: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------ ray casting

    def _camera_dirs(self, s: int) -> np.ndarray:
        """(H·s · W·s, 1, 3) float32 camera-frame ray directions with z = 1, row-major."""
        if s not in self._dirs_cache:
            rig = self.rig
            u = (np.arange(rig.width * s, dtype=np.float64) + 0.5) / s - 0.5
            v = (np.arange(rig.height * s, dtype=np.float64) + 0.5) / s - 0.5
            uu, vv = np.meshgrid((u - rig.cx) / rig.fx, (v - rig.cy) / rig.fy)
            d = np.stack([uu, vv, np.ones_like(uu)], axis=-1).reshape(-1, 1, 3)
            self._dirs_cache[s] = d.astype(np.float32)
        return self._dirs_cache[s]

    def _cast(
        self, origins: np.ndarray, dirs: np.ndarray, offset: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hit over all groups: (t, surface, primitive, uv, face normal), flattened."""
        o3d = self._o3d
        n = dirs.shape[0]
        rays = np.empty((n, 6), dtype=np.float32)
        rays[:, 3:] = dirs
        offset = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64).reshape(3)
        out = None
        for rc, geom_to_surface, moves in self._scenes:
            rays[:, :3] = (origins - offset) if moves else origins
            hit = rc.cast_rays(o3d.core.Tensor.from_numpy(rays))
            t = hit["t_hit"].numpy()
            # geometry id of a miss is 0xFFFFFFFF = -1 as int32: the table's last entry (-1)
            surface = np.take(geom_to_surface, hit["geometry_ids"].numpy().view(np.int32))
            res = [
                t,
                surface,
                hit["primitive_ids"].numpy().view(np.int32),
                hit["primitive_uvs"].numpy(),
                hit["primitive_normals"].numpy(),
            ]
            if out is None:
                out = res
                continue
            better = res[0] < out[0]
            for k in range(5):
                np.copyto(out[k], res[k], where=better if out[k].ndim == 1 else better[:, None])
        if out is None:  # an empty scene
            z = np.zeros(n, dtype=np.float32)
            return (
                np.full(n, np.inf, np.float32),
                np.full(n, -1, np.int32),
                z.view(np.int32),
                np.zeros((n, 2), np.float32),
                np.zeros((n, 3), np.float32),
            )
        return tuple(out)  # type: ignore[return-value]

    def cast_rays(
        self, origins: np.ndarray, directions: np.ndarray, *, wind_offset_m: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast arbitrary rays into the scene.

        Args:
            origins: (N, 3) or (3,) ray origins in the world, metres.
            directions: (N, 3) ray directions (not necessarily unit length).
            wind_offset_m: (3,) offset of the plant objects (``None``: at rest).

        Returns:
            ``(t_hit, surface)``: (N,) float32 ray parameter of the nearest hit (hit point =
            origin + t · direction; inf = miss) and (N,) int32 surface index (objects in scene
            order, then tags; -1 = miss).
        """
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float32), d.shape)
        t, surface, *_ = self._cast(o, d, wind_offset_m)
        return t, surface

    def cast(
        self,
        T_world_camera: np.ndarray,
        *,
        eye: str = "left",
        wind_offset_m: np.ndarray | None = None,
        supersample: int = 1,
    ) -> RayHits:
        """Cast one ray per (sub)pixel of the left or right camera.

        Args:
            T_world_camera: (4, 4) pose of the left camera.
            eye: ``"left"`` or ``"right"`` (``+baseline_m`` along the left camera's x axis).
            wind_offset_m: (3,) offset of the plant objects (``None``: no offset).
            supersample: rays per pixel along each axis.

        Returns:
            The nearest hit per ray, flattened row-major over the (H·s, W·s) image.
        """
        import cv2

        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_camera must be a finite (4, 4) matrix (got shape {T.shape})")
        if eye not in ("left", "right"):
            raise ValueError(f"eye must be 'left' or 'right' (got {eye!r})")
        R = T[:3, :3]
        origin = T[:3, 3] + (R[:, 0] * self.rig.baseline_m if eye == "right" else 0.0)
        dirs = cv2.transform(self._camera_dirs(supersample), R).reshape(-1, 3)
        t, surface, prim, uv, fnorm = self._cast(origin.astype(np.float32), dirs, wind_offset_m)
        triangle = prim + np.take(self._tri_offset_of, surface)  # [-1] (miss) -> 0
        return RayHits(t, surface, triangle, uv, fnorm, dirs, origin)

    # ------------------------------------------------------------------ shading

    def _shade(self, hits: RayHits, T_world_camera: np.ndarray, wind_offset_m: np.ndarray) -> np.ndarray:
        """(N, 3) float32 linear radiance (before exposure, noise and clipping)."""
        n = hits.t_hit.shape[0]
        out = np.empty((n, 3), dtype=np.float32)
        out[:] = self.background_rgb
        hit = hits.surface >= 0
        n_hit = int(np.count_nonzero(hit))
        if n_hit == 0:
            return out
        take = np.take
        if n_hit > n // 2:
            # most rays hit: work on whole images (no compaction), fix the misses at the end
            idx = np.arange(n)
            surf = hits.surface
            t = np.where(hit, hits.t_hit, np.float32(0))
            d = [hits.directions[:, k] for k in range(3)]
            fn = [hits.face_normal[:, k] for k in range(3)]
        else:
            idx = np.flatnonzero(hit)
            surf = take(hits.surface, idx)
            t = take(hits.t_hit, idx)
            i3 = idx * 3
            d = [take(hits.directions.reshape(-1), i3 + k) for k in range(3)]
            fn = [take(hits.face_normal.reshape(-1), i3 + k) for k in range(3)]
        full = idx.size == n
        o = hits.origin.astype(np.float32)
        p = [o[k] + t * d[k] for k in range(3)]
        # two-sided surfaces: the face normal towards the camera
        back = (fn[0] * d[0] + fn[1] * d[1] + fn[2] * d[2]) > 0
        flip = np.where(back, np.float32(-1), np.float32(1))
        nrm = [fn[k] * flip for k in range(3)]
        u_all, v_all = hits.uv[:, 0], hits.uv[:, 1]

        # smooth surfaces: interpolated vertex normals (face normal across creases)
        sm = np.flatnonzero(take(self._smooth, surf))
        if sm.size:
            j = idx[sm]
            tri = take(hits.triangle, j)
            u, v = take(u_all, j), take(v_all, j)
            w0 = np.float32(1) - u - v
            fv = [take(self._F[k], tri) for k in range(3)]
            sn = [
                w0 * take(self._Nv[c], fv[0]) + u * take(self._Nv[c], fv[1]) + v * take(self._Nv[c], fv[2])
                for c in range(3)
            ]
            norm = np.sqrt(sn[0] * sn[0] + sn[1] * sn[1] + sn[2] * sn[2])
            fs = [take(nrm[c], sm) for c in range(3)]
            dot = (sn[0] * fs[0] + sn[1] * fs[1] + sn[2] * fs[2]) / np.maximum(norm, np.float32(1e-12))
            # vertex normals point outwards like the face; flip them with it; keep creases sharp
            sign = np.where(dot < 0, np.float32(-1), np.float32(1)) / np.maximum(norm, np.float32(1e-12))
            keep = np.abs(dot) >= _CREASE_COS
            for c in range(3):
                nrm[c][sm] = np.where(keep, sn[c] * sign, fs[c])

        # albedo: vertex colours (constant per surface where they are) × texture; tag pattern
        albedo = [take(self._surf_rgb[c], surf) for c in range(3)]
        vc = np.flatnonzero(~take(self._uniform, surf))
        if vc.size:
            j = idx[vc]
            tri = take(hits.triangle, j)
            u, v = take(u_all, j), take(v_all, j)
            w0 = np.float32(1) - u - v
            fv = [take(self._F[k], tri) for k in range(3)]
            for c in range(3):
                albedo[c][vc] = (
                    w0 * take(self._Cv[c], fv[0])
                    + u * take(self._Cv[c], fv[1])
                    + v * take(self._Cv[c], fv[2])
                )
        moves = take(self._group, surf) == 0
        p_rest = p  # points in the objects' rest frame (where texture and tag pattern stick)
        if np.any(wind_offset_m) and moves.any():
            p_rest = [pk.copy() for pk in p]
            for c in range(3):
                p_rest[c][moves] -= np.float32(wind_offset_m[c])
        is_tag = take(self._is_tag, surf)
        if self.texture_contrast > 0:
            textured = ~is_tag & (surf >= 0)
            n_tex = int(np.count_nonzero(textured))
            tex = {"scale_m": self.texture_scale_m, "contrast": self.texture_contrast}
            if n_tex > 0.7 * textured.size:  # texture everything, keep it where it belongs
                pts = np.empty((textured.size, 3), dtype=np.float32)
                for c in range(3):
                    np.add(p_rest[c], take(self._tex_off[c], surf), out=pts[:, c])
                factor = np.where(textured, texture.brightness(pts, **tex), np.float32(1))
                for c in range(3):
                    albedo[c] *= factor
            elif n_tex:
                ob = np.flatnonzero(textured)
                so = take(surf, ob)
                pts = np.stack([take(p_rest[c], ob) + take(self._tex_off[c], so) for c in range(3)], axis=1)
                factor = texture.brightness(pts, **tex)
                for c in range(3):
                    albedo[c][ob] *= factor
        for j_tag, tag in enumerate(self._tags):
            k = np.flatnonzero(surf == self.n_objects + j_tag)
            if k.size == 0:
                continue
            R, tt = tag.T_world_tag[:3, :3], tag.T_world_tag[:3, 3]
            rel = np.stack([take(p_rest[c], k) for c in range(3)], axis=1).astype(np.float64) - tt
            white, _ = apriltag.lookup_white(rel @ R, tag.tag_id, tag.size_m)
            a = np.where(white, np.float32(apriltag.WHITE_ALBEDO), np.float32(apriltag.BLACK_ALBEDO))
            a[take(back, k)] = TAG_BACK_ALBEDO
            for c in range(3):
                albedo[c][k] = a

        # flash between the lenses: Lambert cos / r², normalised at the working distance
        T = np.asarray(T_world_camera, dtype=np.float64)
        flash = (T[:3, 3] + T[:3, 0] * (self.rig.baseline_m / 2)).astype(np.float32)
        lx, ly, lz = (flash[c] - p[c] for c in range(3))
        r2 = np.maximum(lx * lx + ly * ly + lz * lz, np.float32(1e-18))
        cos = (nrm[0] * lx + nrm[1] * ly + nrm[2] * lz) / np.sqrt(r2)
        np.maximum(cos, 0, out=cos)
        light = np.float32(self.ambient) + cos * (np.float32(self.working_distance_m**2) / r2)
        if full:
            for c in range(3):
                np.multiply(albedo[c], light, out=out[:, c])
            out[~hit] = self.background_rgb
        else:
            flat = out.reshape(-1)
            for c in range(3):
                np.put(flat, idx * 3 + c, albedo[c] * light)
        return out

    def _radiance(self, hits: RayHits, T: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 radiance at the native size (box-filtered when supersampling)."""
        import cv2

        s = self.supersample
        h, w = self.rig.height, self.rig.width
        img = self._shade(hits, T, wind).reshape(h * s, w * s, 3)
        if s > 1:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        return img

    def auto_exposure(self, radiance: np.ndarray, lit: np.ndarray) -> float:
        """The gain that maps the 99.5th percentile of ``radiance[lit]`` (max over RGB, on every
        4th pixel of every 4th row, like a camera's metering grid) to
        :data:`AUTO_EXPOSURE_TARGET` (1.0 when nothing is lit)."""
        values = radiance[::4, ::4].max(axis=2)[lit[::4, ::4]]
        if values.size == 0:
            return 1.0
        p = float(np.percentile(values, 99.5))
        return AUTO_EXPOSURE_TARGET / p if p > 1e-6 else 1.0

    def _to_uint8(self, radiance: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
        img = radiance * np.float32(255.0 * gain)
        if self.image_noise_dn > 0:
            # sensor noise: the sum of two uniform bytes (triangular, std image_noise_dn), four
            # times cheaper to draw than Gaussian noise
            u = rng.integers(0, 256, (2, *img.shape), dtype=np.uint8)
            noise = u[0].astype(np.float32)
            noise += u[1]
            noise -= np.float32(255.0)
            noise *= np.float32(self.image_noise_dn / _TRIANGULAR_STD)
            img += noise
        np.clip(img, 0.0, 255.0, out=img)
        return np.rint(img).astype(np.uint8)

    def render(
        self,
        T_world_camera: np.ndarray,
        rng: np.random.Generator,
        *,
        depth_noise: bool = False,
        wind: bool = True,
    ) -> RenderedView:
        """Render the stereo pair, depth and masks of one view.

        Args:
            T_world_camera: (4, 4) pose of the left camera (camera to world, metres).
            rng: draws, in this order, the wind offset (when the scene has wind), the label
                permutation, the left and right sensor noise, and the depth noise (when asked).
            depth_noise: add Gaussian noise of ``camera.depth_noise_m`` to ``depth_m``.
            wind: apply the scene's wind (``False``: plant objects at rest).

        Returns:
            A :class:`RenderedView`.
        """
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(
                f"T_world_camera must be a finite (4, 4) matrix (got {np.shape(T_world_camera)})"
            )
        std = self.scene.wind_translation_std_m
        offset = rng.normal(0.0, std, 3) if (wind and std > 0) else np.zeros(3)
        perm = rng.permutation(self.n_objects).astype(np.int32) + 1
        s = self.supersample
        h, w = self.rig.height, self.rig.width
        hits_l = self.cast(T, eye="left", wind_offset_m=offset, supersample=s)
        hits_r = self.cast(T, eye="right", wind_offset_m=offset, supersample=s)
        centre = hits_l if s == 1 else self.cast(T, eye="left", wind_offset_m=offset, supersample=1)
        if self.threads > 1:  # numpy and OpenCV release the GIL: shade the two eyes side by side
            with ThreadPoolExecutor(max_workers=2) as pool:
                job_r = pool.submit(self._radiance, hits_r, T, offset)
                rad_l = self._radiance(hits_l, T, offset)
                rad_r = job_r.result()
        else:
            rad_l, rad_r = self._radiance(hits_l, T, offset), self._radiance(hits_r, T, offset)
        del hits_l, hits_r
        lit = (centre.surface >= 0).reshape(h, w)
        gain = self.exposure if self.exposure is not None else self.auto_exposure(rad_l, lit)
        left = self._to_uint8(rad_l, gain, rng)
        right = self._to_uint8(rad_r, gain, rng)
        del rad_l, rad_r
        depth = centre.t_hit.reshape(h, w).copy()
        depth[~np.isfinite(depth)] = np.nan
        if depth_noise and self.scene.camera.depth_noise_m > 0:
            hit = np.isfinite(depth)
            depth[hit] += rng.normal(0.0, self.scene.camera.depth_noise_m, int(hit.sum())).astype(np.float32)
        label_of_surface = np.zeros(self.n_surfaces + 1, dtype=np.int32)  # [-1] -> 0 (background)
        label_of_surface[: self.n_objects] = perm
        instance = label_of_surface[centre.surface].reshape(h, w)
        kind = self._kind_code[centre.surface].reshape(h, w)
        label_to_id = {int(perm[i]): int(obj.id) for i, obj in enumerate(self.scene.objects)}
        return RenderedView(left, right, depth, instance, kind, label_to_id, T.copy(), self.rig, offset)
