"""Simulated scenes: the ``scene.yaml`` format of CONTRACTS.md §4 and the scene ``truth.csv`` of §5.

A scene is a folder::

    scene.yaml          camera, robot base, first camera pose, objects (meshes), AprilTags, wind
    meshes/*.ply        triangle meshes with per-vertex RGB, world coordinates in metres
    truth.csv           optional: id, kind, cluster, target, x, y, z, diameter_mm per object

:func:`load_scene` validates every field and raises
:class:`~smallcrop_pipelines.errors.InputError` naming the file and the field
(``scene.yaml: objects[3].kind: must be one of fruitlet, leaf, ...``); problems inside a mesh
name the mesh file. :func:`save_scene` writes the same format, so ``load_scene(save_scene(s))``
gives back ``s``.

Value objects are frozen dataclasses; numpy fields are compared with ``np.array_equal``.
Open3D is imported only when meshes are read or written.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import yaml

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.validation import integer, load_yaml_mapping, mapping, number, rigid_transform

SCENE_FILENAME = "scene.yaml"
TRUTH_FILENAME = "truth.csv"
#: Object kinds of CONTRACTS.md §4; only ``fruitlet`` objects are regions of interest.
KINDS = ("fruitlet", "leaf", "branch", "stem", "other")
#: Kinds that move with the wind (everything but ``other``; tags stay where they are).
PLANT_KINDS = frozenset({"fruitlet", "leaf", "branch", "stem"})
#: Columns of the scene ``truth.csv`` (CONTRACTS.md §5).
TRUTH_COLUMNS = ("id", "kind", "cluster", "target", "x", "y", "z", "diameter_mm")
#: Tag families the renderer can draw.
TAG_FAMILIES = ("tag36h11",)
#: Number of ids in tag36h11.
TAG36H11_IDS = 587
#: Rotation tolerance for poses read from files (written by hand or with few digits).

_TOP_KEYS = ("units", "camera", "robot", "camera_start", "objects", "tags", "wind")
_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "baseline_m", "depth_noise_m")
_OBJECT_KEYS = ("mesh", "kind", "id")
_TAG_KEYS = ("tag_id", "family", "size_m", "T_world_tag")


def _arrays_equal(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(a, b))


# --------------------------------------------------------------------------- value objects


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with per-vertex colour.

    Attributes:
        vertices_m: (V, 3) float64 vertex positions in metres (world frame).
        triangles: (F, 3) int32 vertex indices, counter-clockwise seen from the outside.
        colors: (V, 3) uint8 per-vertex RGB (albedo × 255).
    """

    vertices_m: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices_m, dtype=np.float64)
        f = np.ascontiguousarray(self.triangles, dtype=np.int64)
        c = np.asarray(self.colors)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices_m must have shape (V, 3) (got {v.shape})")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"triangles must have shape (F, 3) (got {f.shape})")
        if c.shape != v.shape:
            raise ValueError(f"colors must have shape {v.shape} like vertices_m (got {c.shape})")
        if c.dtype != np.uint8:
            if np.issubdtype(c.dtype, np.floating) and c.size and (c.min() < 0 or c.max() > 1):
                raise ValueError("float colors must lie in [0, 1]")
            c = np.round(c * 255.0).astype(np.uint8) if np.issubdtype(c.dtype, np.floating) else c
            c = c.astype(np.uint8)
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices_m must be finite")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"triangles index vertices 0..{len(v) - 1} (got {f.min()}..{f.max()})")
        object.__setattr__(self, "vertices_m", v)
        object.__setattr__(self, "triangles", f.astype(np.int32))
        object.__setattr__(self, "colors", np.ascontiguousarray(c))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Mesh):
            return NotImplemented
        return all(
            np.array_equal(a, b)
            for a, b in zip(
                (self.vertices_m, self.triangles, self.colors),
                (other.vertices_m, other.triangles, other.colors),
                strict=True,
            )
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def triangle_areas_m2(self) -> np.ndarray:
        """(F,) float64 triangle areas in m²."""
        a, b, c = (self.vertices_m[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 unit vertex normals (area-weighted face normals; 0 at unused vertices)."""
        a, b, c = (self.vertices_m[self.triangles[:, k]] for k in range(3))
        face = np.cross(b - a, c - a)  # length = 2 × area: area weighting for free
        normals = np.zeros_like(self.vertices_m)
        for k in range(3):
            np.add.at(normals, self.triangles[:, k], face)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        return np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)

    def centroid_m(self) -> np.ndarray:
        """(3,) float64 centre: the volume centroid of a closed mesh, else the area centroid."""
        a, b, c = (self.vertices_m[self.triangles[:, k]] for k in range(3))
        if self.n_triangles == 0:
            return self.vertices_m.mean(axis=0) if len(self.vertices_m) else np.zeros(3)
        if self.is_closed():
            # signed tetrahedra against a point inside the bounding box (numerically stable)
            o = 0.5 * (self.vertices_m.min(axis=0) + self.vertices_m.max(axis=0))
            vol = np.einsum("ij,ij->i", a - o, np.cross(b - o, c - o)) / 6.0
            if abs(vol.sum()) > 0:
                return o + (vol[:, None] * (a + b + c - 3 * o) / 4.0).sum(axis=0) / vol.sum()
        area = self.triangle_areas_m2()
        if area.sum() == 0:
            return self.vertices_m[np.unique(self.triangles)].mean(axis=0)
        return (area[:, None] * (a + b + c) / 3.0).sum(axis=0) / area.sum()

    def is_closed(self) -> bool:
        """Whether every edge is shared by exactly two triangles (a watertight surface)."""
        if self.n_triangles == 0:
            return False
        edges = np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        return bool(np.all(counts == 2))

    def translated(self, offset_m: np.ndarray) -> Mesh:
        """A copy moved by a (3,) offset in metres."""
        return Mesh(self.vertices_m + np.asarray(offset_m, dtype=np.float64), self.triangles, self.colors)

    def to_o3d(self) -> Any:
        """As an ``open3d.geometry.TriangleMesh`` (colours as floats in [0, 1])."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = o3d.utility.Vector3dVector(self.vertices_m)
        mesh.triangles = o3d.utility.Vector3iVector(self.triangles)
        mesh.vertex_colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64) / 255.0)
        return mesh


@dataclass(frozen=True)
class CameraSpec:
    """The simulated stereo camera (``camera:`` of ``scene.yaml``).

    Attributes:
        width, height: image size in px.
        fx, fy, cx, cy: pinhole intrinsics of the (rectified) left camera in px; the right camera
            has the same intrinsics.
        baseline_m: distance between the optical centres; the right camera sits at
            ``+baseline_m`` along the left camera's x axis.
        depth_noise_m: std of the additive Gaussian noise of simulated depth (RGB-D mode).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    depth_noise_m: float = 0.0

    @property
    def rig(self) -> StereoRig:
        """The rectified rig of this camera (``cx_right == cx``; ``encoding`` linear)."""
        return StereoRig(
            int(self.width),
            int(self.height),
            float(self.fx),
            float(self.fy),
            float(self.cx),
            float(self.cy),
            float(self.cx),
            float(self.baseline_m),
            "linear",  # the renderer's values are proportional to the light (no tone curve)
        )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return self.rig.K

    def to_dict(self) -> dict[str, Any]:
        """The ``camera:`` mapping of scene.yaml: the rig's fields (no ``cx_right``) plus depth noise."""
        rig = {k: v for k, v in self.rig.to_dict().items() if k not in ("cx_right", "encoding")}
        return {**rig, "depth_noise_m": float(self.depth_noise_m)}


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One mesh of a scene.

    Attributes:
        mesh_path: the mesh file as named in ``scene.yaml`` (relative to the scene folder).
        kind: one of :data:`KINDS`.
        id: unique per scene (objects without an ``id`` in the file get the next free ones).
        mesh: the geometry (world frame, metres) with per-vertex colours.
        cluster: truth only — the cluster the object belongs to (``None``: not applicable).
        target: truth only — a fruitlet of the cluster nearest the tag.
        diameter_mm: truth only — the caliper (equatorial) diameter of a fruitlet.
        centre_m: (3,) truth centre in the world frame; defaults to :meth:`Mesh.centroid_m`.
    """

    mesh_path: str
    kind: str
    id: int
    mesh: Mesh
    cluster: int | None = None
    target: bool | None = None
    diameter_mm: float | None = None
    centre_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)} (got {self.kind!r})")
        centre = self.mesh.centroid_m() if self.centre_m is None else self.centre_m
        object.__setattr__(self, "centre_m", np.asarray(centre, dtype=np.float64).reshape(3))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SceneObject):
            return NotImplemented
        return (
            (self.mesh_path, self.kind, self.id, self.cluster, self.target)
            == (other.mesh_path, other.kind, other.id, other.cluster, other.target)
            and _float_or_none_equal(self.diameter_mm, other.diameter_mm)
            and _arrays_equal(self.centre_m, other.centre_m)
            and self.mesh == other.mesh
        )

    __hash__ = None  # type: ignore[assignment]


def _float_or_none_equal(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    return float(a) == float(b)


@dataclass(frozen=True, eq=False)
class TagSpec:
    """An AprilTag in the scene.

    Attributes:
        tag_id: the tag's id in its family.
        size_m: width of the black border (AprilTag convention, pupil_apriltags' ``tag_size``);
            the printed square with its one-cell white margin is ``size_m * 10 / 8`` wide.
        T_world_tag: (4, 4) pose of the detector's tag frame (origin at the centre, x right and
            y down as a viewer reads the pattern, z into the tag: the pattern faces -z).
        family: ``tag36h11``.
    """

    tag_id: int
    size_m: float
    T_world_tag: np.ndarray
    family: str = "tag36h11"

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_world_tag", np.asarray(self.T_world_tag, dtype=np.float64))

    @property
    def total_size_m(self) -> float:
        """Width of the whole printed square including the white margin, metres."""
        from smallcrop_pipelines.sim.apriltag import BORDER_CELLS, TOTAL_CELLS

        return self.size_m * TOTAL_CELLS / BORDER_CELLS

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TagSpec):
            return NotImplemented
        return (self.tag_id, self.size_m, self.family) == (other.tag_id, other.size_m, other.family) and (
            np.array_equal(self.T_world_tag, other.T_world_tag)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Scene:
    """A whole scene (``scene.yaml``).

    Attributes:
        camera: the simulated camera.
        camera_start: (4, 4) ``T_world_camera`` of the first view.
        objects: the meshes, in file order.
        tags: the AprilTags.
        T_world_base: (4, 4) pose of the arm base (identity when the file has no ``robot``).
        wind_translation_std_m: std per axis of the per-view random offset of all plant objects
            (kinds in :data:`PLANT_KINDS`); 0 = no wind.
        folder: where the scene was loaded from (``None`` for a generated scene); not compared.
    """

    camera: CameraSpec
    camera_start: np.ndarray
    objects: tuple[SceneObject, ...] = ()
    tags: tuple[TagSpec, ...] = ()
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    wind_translation_std_m: float = 0.0
    folder: Path | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "tags", tuple(self.tags))
        object.__setattr__(self, "camera_start", np.asarray(self.camera_start, dtype=np.float64))
        object.__setattr__(self, "T_world_base", np.asarray(self.T_world_base, dtype=np.float64))
        ids = [o.id for o in self.objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"object ids must be unique (got {ids})")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        return (
            self.camera == other.camera
            and np.array_equal(self.camera_start, other.camera_start)
            and np.array_equal(self.T_world_base, other.T_world_base)
            and self.wind_translation_std_m == other.wind_translation_std_m
            and self.objects == other.objects
            and self.tags == other.tags
        )

    __hash__ = None  # type: ignore[assignment]

    def object_by_id(self, object_id: int) -> SceneObject:
        """The object with ``id == object_id``.

        Raises:
            KeyError: no such object.
        """
        for obj in self.objects:
            if obj.id == object_id:
                return obj
        raise KeyError(object_id)

    @property
    def fruitlets(self) -> tuple[SceneObject, ...]:
        """The objects of kind ``fruitlet`` (the regions of interest)."""
        return tuple(o for o in self.objects if o.kind == "fruitlet")


# --------------------------------------------------------------------------- parsing


def _camera(path: Path, data: Any) -> CameraSpec:
    data = mapping(path, "camera", data, _CAMERA_KEYS)
    for key in ("width", "height", "fx", "fy", "cx", "cy", "baseline_m"):
        if key not in data:
            raise InputError(path, f"camera.{key}", "missing")
    width = integer(path, "camera.width", data["width"], minimum=1)
    height = integer(path, "camera.height", data["height"], minimum=1)
    fx = number(path, "camera.fx", data["fx"], positive=True)
    fy = number(path, "camera.fy", data["fy"], positive=True)
    cx = number(path, "camera.cx", data["cx"])
    cy = number(path, "camera.cy", data["cy"])
    baseline = number(path, "camera.baseline_m", data["baseline_m"], positive=True)
    if baseline > 10:
        raise InputError(path, "camera.baseline_m", f"must be in metres (got {baseline}; mm?)")
    noise = number(path, "camera.depth_noise_m", data.get("depth_noise_m", 0.0), nonneg=True)
    if noise > 1:
        raise InputError(path, "camera.depth_noise_m", f"must be in metres (got {noise}; mm?)")
    return CameraSpec(width, height, fx, fy, cx, cy, baseline, noise)


def load_mesh(path: str | Path) -> Mesh:
    """Read a PLY or OBJ triangle mesh with per-vertex colours.

    Raises:
        InputError: naming the mesh file — missing, unreadable, no triangles, no vertex colours,
            non-finite vertices.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "mesh file not found")
    if path.suffix.lower() not in (".ply", ".obj"):
        raise InputError(path, None, f"mesh must be PLY or OBJ (got {path.suffix or 'no suffix'})")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if len(vertices) == 0:
        raise InputError(path, None, "cannot read a mesh from this file (unreadable, corrupt or empty)")
    if len(triangles) == 0:
        raise InputError(path, "faces", "mesh has no triangles")
    if not mesh.has_vertex_colors():
        raise InputError(path, "vertex colours", "mesh has no per-vertex RGB colours")
    if not np.all(np.isfinite(vertices)):
        raise InputError(path, "vertices", "must be finite (has NaN or inf)")
    colors = np.asarray(mesh.vertex_colors, dtype=np.float64)
    if colors.min() < 0 or colors.max() > 1 + 1e-9:
        raise InputError(path, "vertex colours", "must lie in [0, 1] (0..255 as bytes)")
    extent = float(np.ptp(vertices, axis=0).max())
    if extent > 100:
        raise InputError(path, "vertices", f"mesh is {extent:.3g} wide: coordinates must be metres (mm?)")
    return Mesh(vertices, triangles, np.round(colors * 255.0).astype(np.uint8))


def _objects(path: Path, folder: Path, data: Any) -> list[SceneObject]:
    if data is None:
        return []
    if not isinstance(data, list):
        raise InputError(path, "objects", f"must be a list (got {type(data).__name__})")
    entries = []
    explicit: dict[int, int] = {}
    for i, item in enumerate(data):
        name = f"objects[{i}]"
        item = mapping(path, name, item, _OBJECT_KEYS)
        for key in ("mesh", "kind"):
            if key not in item:
                raise InputError(path, f"{name}.{key}", "missing")
        kind = item["kind"]
        if kind not in KINDS:
            raise InputError(path, f"{name}.kind", f"must be one of {', '.join(KINDS)} (got {kind!r})")
        mesh_name = item["mesh"]
        if not isinstance(mesh_name, str) or not mesh_name.strip():
            raise InputError(path, f"{name}.mesh", f"must be a file name (got {mesh_name!r})")
        obj_id = None
        if item.get("id") is not None:
            obj_id = integer(path, f"{name}.id", item["id"], minimum=0)
            if obj_id in explicit:
                raise InputError(
                    path, f"{name}.id", f"duplicate id {obj_id} (also objects[{explicit[obj_id]}])"
                )
            explicit[obj_id] = i
        mesh_file = Path(mesh_name) if Path(mesh_name).is_absolute() else folder / mesh_name
        if not mesh_file.is_file():
            raise InputError(path, f"{name}.mesh", f"mesh file not found: {mesh_file}")
        entries.append((mesh_name, kind, obj_id, load_mesh(mesh_file)))
    next_id = max(explicit, default=-1) + 1
    objects = []
    for mesh_name, kind, obj_id, mesh in entries:
        if obj_id is None:
            obj_id, next_id = next_id, next_id + 1
        objects.append(SceneObject(mesh_name, kind, obj_id, mesh))
    return objects


def _tags(path: Path, data: Any) -> list[TagSpec]:
    if data is None:
        return []
    if not isinstance(data, list):
        raise InputError(path, "tags", f"must be a list (got {type(data).__name__})")
    tags = []
    seen: dict[int, int] = {}
    for i, item in enumerate(data):
        name = f"tags[{i}]"
        item = mapping(path, name, item, _TAG_KEYS)
        for key in ("tag_id", "size_m", "T_world_tag"):
            if key not in item:
                raise InputError(path, f"{name}.{key}", "missing")
        family = item.get("family", "tag36h11")
        if family not in TAG_FAMILIES:
            raise InputError(
                path, f"{name}.family", f"must be one of {', '.join(TAG_FAMILIES)} (got {family!r})"
            )
        tag_id = integer(path, f"{name}.tag_id", item["tag_id"], minimum=0)
        if tag_id >= TAG36H11_IDS:
            raise InputError(path, f"{name}.tag_id", f"tag36h11 ids are 0..{TAG36H11_IDS - 1} (got {tag_id})")
        if tag_id in seen:
            raise InputError(path, f"{name}.tag_id", f"duplicate tag id {tag_id} (also tags[{seen[tag_id]}])")
        seen[tag_id] = i
        size = number(path, f"{name}.size_m", item["size_m"], positive=True)
        if size > 5:
            raise InputError(path, f"{name}.size_m", f"must be in metres (got {size}; mm?)")
        T = rigid_transform(path, f"{name}.T_world_tag", item["T_world_tag"])
        tags.append(TagSpec(tag_id, size, T, family))
    return tags


def _optional_int(text: str) -> int | None:
    return None if text.strip() == "" else int(text)


def _optional_float(text: str) -> float | None:
    if text.strip() == "":
        return None
    value = float(text)
    return None if math.isnan(value) else value


def _optional_bool(text: str) -> bool | None:
    t = text.strip().lower()
    if t == "":
        return None
    if t in ("true", "1"):
        return True
    if t in ("false", "0"):
        return False
    raise ValueError(f"must be true or false (got {text!r})")


def load_truth(path: str | Path, objects: list[SceneObject] | tuple[SceneObject, ...]) -> list[SceneObject]:
    """Apply a scene ``truth.csv`` to ``objects`` (returns new objects; missing rows keep theirs).

    Raises:
        InputError: naming ``truth.csv`` and the row/column at fault (unknown id, kind that
            disagrees with ``scene.yaml``, a value that is not a number).
    """
    path = Path(path)
    by_id = {o.id: o for o in objects}
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, None, f"cannot read truth ({err})") from None
    reader = csv.DictReader(text.splitlines())
    missing = [c for c in TRUTH_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise InputError(path, "header", f"missing columns {', '.join(missing)}")
    updated: dict[int, SceneObject] = {}
    for r, row in enumerate(reader, start=1):
        try:
            obj_id = int(row["id"])
        except ValueError:
            raise InputError(path, f"row {r}.id", f"must be an integer (got {row['id']!r})") from None
        if obj_id not in by_id:
            raise InputError(path, f"row {r}.id", f"no object with id {obj_id} in {SCENE_FILENAME}")
        obj = by_id[obj_id]
        if row["kind"] != obj.kind:
            raise InputError(path, f"row {r}.kind", f"{row['kind']!r} but {SCENE_FILENAME} says {obj.kind!r}")
        values: dict[str, Any] = {}
        for column, parse in (
            ("cluster", _optional_int),
            ("target", _optional_bool),
            ("diameter_mm", _optional_float),
        ):
            try:
                values[column] = parse(row[column])
            except ValueError:
                raise InputError(path, f"row {r}.{column}", f"bad value {row[column]!r}") from None
        try:
            centre = np.array([float(row[c]) for c in ("x", "y", "z")])
        except ValueError:
            raise InputError(path, f"row {r}.x/y/z", "must be numbers (metres)") from None
        if not np.all(np.isfinite(centre)):
            centre = None
        updated[obj_id] = replace(obj, centre_m=obj.centre_m if centre is None else centre, **values)
    return [updated.get(o.id, o) for o in objects]


def load_scene(folder: str | Path) -> Scene:
    """Read and validate a scene folder (``scene.yaml``, its meshes, optional ``truth.csv``).

    Args:
        folder: the scene folder (or the ``scene.yaml`` file itself).

    Raises:
        InputError: naming ``scene.yaml`` (or the mesh / truth file) and the field, e.g.
            ``scene.yaml: objects[3].kind: must be one of fruitlet, leaf, branch, stem, other``.
    """
    folder = Path(folder)
    if folder.name == SCENE_FILENAME and folder.is_file():
        folder = folder.parent
    path = folder / SCENE_FILENAME
    data = load_yaml_mapping(path, "scene")
    for key in data:
        if key not in _TOP_KEYS:
            raise InputError(path, str(key), f"unknown field (expected one of {', '.join(_TOP_KEYS)})")
    if "units" not in data:
        raise InputError(path, "units", "missing (must be 'm': all geometry is in metres)")
    if data["units"] != "m":
        raise InputError(path, "units", f"must be 'm' (got {data['units']!r})")
    if "camera" not in data:
        raise InputError(path, "camera", "missing")
    camera = _camera(path, data["camera"])
    T_world_base = np.eye(4)
    if data.get("robot") is not None:
        robot = mapping(path, "robot", data["robot"], ("T_world_base",))
        if "T_world_base" not in robot:
            raise InputError(path, "robot.T_world_base", "missing")
        T_world_base = rigid_transform(path, "robot.T_world_base", robot["T_world_base"])
    if "camera_start" not in data:
        raise InputError(path, "camera_start", "missing (4×4 T_world_camera of the first view)")
    camera_start = rigid_transform(path, "camera_start", data["camera_start"])
    objects = _objects(path, folder, data.get("objects"))
    tags = _tags(path, data.get("tags"))
    wind = 0.0
    if data.get("wind") is not None:
        w = mapping(path, "wind", data["wind"], ("translation_std_m",))
        wind = number(path, "wind.translation_std_m", w.get("translation_std_m", 0.0), nonneg=True)
        if wind > 1:
            raise InputError(path, "wind.translation_std_m", f"must be in metres (got {wind}; mm?)")
    if (folder / TRUTH_FILENAME).is_file():
        objects = load_truth(folder / TRUTH_FILENAME, objects)
    return Scene(camera, camera_start, tuple(objects), tuple(tags), T_world_base, wind, folder)


# --------------------------------------------------------------------------- writing


def _matrix_list(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T, dtype=np.float64)]


def _safe_mesh_name(obj: SceneObject, used: set[str]) -> str:
    p = PurePosixPath(obj.mesh_path)
    ok = (
        not p.is_absolute()
        and ".." not in p.parts
        and p.suffix.lower() == ".ply"
        and "\\" not in obj.mesh_path
    )
    name = str(p) if ok else f"meshes/{obj.kind}_{obj.id:03d}.ply"
    k = 1
    while name in used:
        name, k = f"meshes/{obj.kind}_{obj.id:03d}_{k}.ply", k + 1
    used.add(name)
    return name


def _fmt(value: float | None) -> str:
    return "" if value is None else repr(float(value))


def save_scene(scene: Scene, folder: str | Path) -> Path:
    """Write ``scene`` as a scene folder: ``scene.yaml``, ``meshes/*.ply``, ``truth.csv``.

    Mesh files keep the object's ``mesh_path`` when it is a relative ``.ply`` path inside the
    folder; other objects get ``meshes/<kind>_<id>.ply``. Floats are written with full
    precision, so :func:`load_scene` gives back an equal scene.

    Returns:
        The path of the written ``scene.yaml``.
    """
    import open3d as o3d

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    used: set[str] = set()
    entries = []
    for obj in scene.objects:
        name = _safe_mesh_name(obj, used)
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        ok = o3d.io.write_triangle_mesh(
            str(target),
            obj.mesh.to_o3d(),
            write_ascii=False,
            compressed=False,
            write_vertex_normals=False,
            write_vertex_colors=True,
            write_triangle_uvs=False,
        )
        if not ok:
            raise OSError(f"cannot write mesh {target}")
        entries.append({"mesh": name, "kind": obj.kind, "id": int(obj.id)})
    doc: dict[str, Any] = {
        "units": "m",
        "camera": scene.camera.to_dict(),
        "robot": {"T_world_base": _matrix_list(scene.T_world_base)},
        "camera_start": _matrix_list(scene.camera_start),
        "objects": entries,
        "tags": [
            {
                "tag_id": int(t.tag_id),
                "family": t.family,
                "size_m": float(t.size_m),
                "T_world_tag": _matrix_list(t.T_world_tag),
            }
            for t in scene.tags
        ],
    }
    if scene.wind_translation_std_m > 0:
        doc["wind"] = {"translation_std_m": float(scene.wind_translation_std_m)}
    path = folder / SCENE_FILENAME
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    with (folder / TRUTH_FILENAME).open("w", encoding="utf-8", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(TRUTH_COLUMNS)
        for obj in scene.objects:
            writer.writerow(
                [
                    obj.id,
                    obj.kind,
                    "" if obj.cluster is None else int(obj.cluster),
                    "" if obj.target is None else str(bool(obj.target)).lower(),
                    *(repr(float(v)) for v in obj.centre_m),
                    _fmt(obj.diameter_mm),
                ]
            )
    return path
