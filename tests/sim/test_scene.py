"""scene.yaml: load/save round trip and errors that name the file and the field."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import yaml

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.sim.scene import (
    TRUTH_COLUMNS,
    CameraSpec,
    Mesh,
    Scene,
    SceneObject,
    load_mesh,
    load_scene,
    save_scene,
)
from tests.sim.scenes import SMALL, plane_object, sphere_object, tag_facing_origin


def _scene() -> Scene:
    objects = (
        sphere_object((0.01, 0.0, 0.3), 0.008, 0),
        sphere_object((-0.01, 0.005, 0.31), 0.006, 1),
        plane_object(0.5, 0.2, kind="other", obj_id=7),
        plane_object(0.45, 0.02, kind="leaf", obj_id=3, rgb=(30, 120, 20)),
    )
    objects = (
        SceneObject(
            objects[0].mesh_path,
            "fruitlet",
            0,
            objects[0].mesh,
            cluster=0,
            target=True,
            diameter_mm=16.0,
            centre_m=objects[0].centre_m,
        ),
        SceneObject(
            objects[1].mesh_path, "fruitlet", 1, objects[1].mesh, cluster=1, target=False, diameter_mm=12.0
        ),
        *objects[2:],
    )
    return Scene(
        SMALL,
        np.eye(4),
        objects,
        (tag_facing_origin(3, (0.05, 0.0, 0.3)), tag_facing_origin(9, (-0.05, 0.0, 0.3), 0.02)),
        T_world_base=np.array([[0.0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1]]),
        wind_translation_std_m=0.002,
    )


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    save_scene(_scene(), tmp_path / "scene")
    return tmp_path / "scene"


def _edit(folder: Path, change) -> None:
    path = folder / "scene.yaml"
    data = yaml.safe_load(path.read_text())
    change(data)
    path.write_text(yaml.safe_dump(data))


class TestRoundTrip:
    def test_load_save_load(self, saved: Path, tmp_path: Path):
        loaded = load_scene(saved)
        assert loaded == _scene()
        assert loaded.folder == saved
        save_scene(loaded, tmp_path / "again")
        assert load_scene(tmp_path / "again") == loaded
        assert (tmp_path / "again" / "meshes" / "fruitlet_000.ply").read_bytes() == (
            saved / "meshes" / "fruitlet_000.ply"
        ).read_bytes()

    def test_files(self, saved: Path):
        data = yaml.safe_load((saved / "scene.yaml").read_text())
        assert data["units"] == "m"
        assert [o["kind"] for o in data["objects"]] == ["fruitlet", "fruitlet", "other", "leaf"]
        assert data["wind"] == {"translation_std_m": 0.002}
        assert data["tags"][1] == {
            "tag_id": 9,
            "family": "tag36h11",
            "size_m": 0.02,
            "T_world_tag": data["tags"][1]["T_world_tag"],
        }
        assert (saved / "meshes" / "leaf_003.ply").is_file()
        rows = list(csv.DictReader((saved / "truth.csv").open()))
        assert tuple(rows[0]) == TRUTH_COLUMNS
        assert rows[0]["target"] == "true" and rows[1]["target"] == "false" and rows[2]["target"] == ""
        assert float(rows[0]["diameter_mm"]) == 16.0 and rows[2]["diameter_mm"] == ""
        np.testing.assert_allclose([float(rows[0][c]) for c in "xyz"], [0.01, 0.0, 0.3])

    def test_mesh_keeps_colours_and_geometry(self, saved: Path):
        m = load_mesh(saved / "meshes" / "fruitlet_000.ply")
        assert m == _scene().objects[0].mesh
        np.testing.assert_allclose(m.centroid_m(), [0.01, 0.0, 0.3], atol=1e-9)  # closed: volume centroid
        assert m.is_closed()

    def test_without_truth_and_without_ids(self, saved: Path):
        (saved / "truth.csv").unlink()

        def drop_ids(d):
            for o in d["objects"]:
                o.pop("id")
            d["objects"][3]["id"] = 5

        _edit(saved, drop_ids)
        s = load_scene(saved)
        assert [o.id for o in s.objects] == [6, 7, 8, 5]  # missing ids: after the largest given one
        assert s.objects[0].diameter_mm is None and s.objects[0].target is None
        np.testing.assert_allclose(s.objects[0].centre_m, [0.01, 0.0, 0.3], atol=1e-9)

    def test_robot_and_wind_optional(self, saved: Path):
        _edit(saved, lambda d: (d.pop("robot"), d.pop("wind")))
        s = load_scene(saved)
        np.testing.assert_array_equal(s.T_world_base, np.eye(4))
        assert s.wind_translation_std_m == 0.0

    def test_camera_rig(self):
        rig = SMALL.rig
        assert (rig.width, rig.height, rig.fx, rig.cx, rig.cx_right, rig.baseline_m) == (
            320,
            240,
            400.0,
            160.0,
            160.0,
            0.06,
        )


def _set(path: list, value):
    def change(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return change


NOT_RIGID = [[2.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
BAD_FIELDS = [
    (_set(["units"], "mm"), "units"),
    (lambda d: d.pop("units"), "units"),
    (lambda d: d.pop("camera"), "camera"),
    (_set(["camera", "fx"], -1.0), "camera.fx"),
    (_set(["camera", "width"], 320.5), "camera.width"),
    (_set(["camera", "baseline_m"], 60.0), "camera.baseline_m"),
    (_set(["camera", "lens"], "wide"), "camera.lens"),
    (_set(["objects", 3, "kind"], "fruit"), "objects[3].kind"),
    (_set(["objects", 2, "id"], 0), "objects[2].id"),
    (_set(["objects", 1, "id"], "one"), "objects[1].id"),
    (_set(["objects", 1, "mesh"], "meshes/nope.ply"), "objects[1].mesh"),
    (lambda d: d["objects"][0].pop("kind"), "objects[0].kind"),
    (_set(["camera_start"], NOT_RIGID), "camera_start"),
    (_set(["camera_start"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "camera_start"),
    (
        _set(["robot", "T_world_base"], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
        "robot.T_world_base",
    ),
    (_set(["tags", 0, "T_world_tag"], NOT_RIGID), "tags[0].T_world_tag"),
    (_set(["tags", 0, "size_m"], 0.0), "tags[0].size_m"),
    (_set(["tags", 1, "size_m"], -0.03), "tags[1].size_m"),
    (_set(["tags", 1, "tag_id"], 3), "tags[1].tag_id"),
    (_set(["tags", 1, "tag_id"], 600), "tags[1].tag_id"),
    (_set(["tags", 0, "family"], "tag16h5"), "tags[0].family"),
    (_set(["wind", "translation_std_m"], -0.1), "wind.translation_std_m"),
    (_set(["lights"], []), "lights"),
]


@pytest.mark.parametrize(("change", "field"), BAD_FIELDS, ids=[f for _, f in BAD_FIELDS])
def test_bad_field_names_file_and_field(saved: Path, change, field: str):
    _edit(saved, change)
    with pytest.raises(InputError) as err:
        load_scene(saved)
    assert err.value.field == field
    assert Path(err.value.path).name == "scene.yaml"
    assert str(err.value).startswith(f"{saved / 'scene.yaml'}: {field}: ")


class TestBadFiles:
    def test_missing_scene(self, tmp_path: Path):
        with pytest.raises(InputError, match="scene file not found"):
            load_scene(tmp_path)

    def test_not_yaml(self, saved: Path):
        (saved / "scene.yaml").write_text("camera: [unclosed")
        with pytest.raises(InputError, match="not valid YAML"):
            load_scene(saved)

    def test_unreadable_mesh(self, saved: Path):
        (saved / "meshes" / "leaf_003.ply").write_bytes(b"not a ply file")
        with pytest.raises(InputError) as err:
            load_scene(saved)
        assert Path(err.value.path).name == "leaf_003.ply"

    def test_mesh_without_triangles(self, saved: Path):
        path = saved / "meshes" / "leaf_003.ply"
        path.write_text(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
            "0 0 0 255 0 0\n1 0 0 255 0 0\n0 1 0 255 0 0\n"
        )
        with pytest.raises(InputError) as err:
            load_scene(saved)
        assert Path(err.value.path).name == "leaf_003.ply" and err.value.field == "faces"

    def test_mesh_without_colours(self, saved: Path):
        path = saved / "meshes" / "leaf_003.ply"
        path.write_text(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
        )
        with pytest.raises(InputError) as err:
            load_scene(saved)
        assert Path(err.value.path).name == "leaf_003.ply" and err.value.field == "vertex colours"

    def test_mesh_in_millimetres(self, saved: Path, tmp_path: Path):
        obj = _scene().objects[2]
        big = SceneObject(
            obj.mesh_path,
            obj.kind,
            obj.id,
            Mesh(obj.mesh.vertices_m * 1000, obj.mesh.triangles, obj.mesh.colors),
        )
        s = _scene()
        save_scene(Scene(s.camera, s.camera_start, (big,), ()), tmp_path / "mm")
        with pytest.raises(InputError, match="metres"):
            load_scene(tmp_path / "mm")

    def test_truth_with_unknown_id(self, saved: Path):
        text = (saved / "truth.csv").read_text().replace("\n7,other", "\n70,other")
        (saved / "truth.csv").write_text(text)
        with pytest.raises(InputError) as err:
            load_scene(saved)
        assert Path(err.value.path).name == "truth.csv" and err.value.field == "row 3.id"


class TestValueObjects:
    def test_mesh_checks(self):
        with pytest.raises(ValueError, match="triangles index"):
            Mesh(np.zeros((3, 3)), [[0, 1, 3]], np.zeros((3, 3), np.uint8))
        with pytest.raises(ValueError, match="colors"):
            Mesh(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((2, 3), np.uint8))

    def test_duplicate_ids(self):
        o = plane_object(0.3, 0.1)
        with pytest.raises(ValueError, match="unique"):
            Scene(SMALL, np.eye(4), (o, o), ())

    def test_unknown_kind(self):
        o = plane_object(0.3, 0.1)
        with pytest.raises(ValueError, match="kind"):
            SceneObject(o.mesh_path, "flower", 0, o.mesh)

    def test_camera_spec_equality(self):
        assert CameraSpec(10, 10, 1.0, 1.0, 5.0, 5.0, 0.1) == CameraSpec(10, 10, 1.0, 1.0, 5.0, 5.0, 0.1, 0.0)
