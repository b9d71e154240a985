"""Camera resources: the simulator and the replay of its captures deliver the same frames."""

from __future__ import annotations

import csv
from pathlib import Path

import dagster as dg
import numpy as np
import pytest

from smallcrop_pipelines.capture.frames import read_pose
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.resources.cameras import (
    CAMERAS,
    ReplayStereoCamera,
    SimulatedStereoCamera,
    StereoCamera,
    StereoCapture,
)
from smallcrop_pipelines.sim.generate import simulate_captures


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    base = tmp_path_factory.mktemp("cams")
    folders = simulate_captures(base / "root", base / "truth", n_captures=2, seed=3, width=320, height=240)
    rows = list(csv.DictReader((base / "truth" / "captures.csv").open()))
    return base, folders, rows


def _truth_for(rows, relpath):
    row = next(r for r in rows if r["capture"] == relpath)
    return row["scene"], int(row["render_seed"])


def test_registry():
    assert CAMERAS == {"sim": SimulatedStereoCamera, "replay": ReplayStereoCamera}
    assert all(
        issubclass(c, StereoCamera) and issubclass(c, dg.ConfigurableResource) for c in CAMERAS.values()
    )
    with pytest.raises(TypeError):
        StereoCamera()  # abstract


def test_simulated_and_replayed_frames_match(sim):
    base, folders, rows = sim
    replay = ReplayStereoCamera(root=str(base / "root"))
    for folder in folders:
        relpath = folder.relative_to(base / "root").as_posix()
        scene_rel, render_seed = _truth_for(rows, relpath)
        camera = SimulatedStereoCamera(scene_dir=str(base / "truth" / scene_rel), seed=render_seed)
        pose = read_pose(folder / "pose.txt")
        simulated = camera.capture(pose=pose)
        frame = replay.read(relpath)
        np.testing.assert_array_equal(simulated.left, frame.left)
        np.testing.assert_array_equal(simulated.right, frame.right)
        assert simulated.rig == frame.rig == replay.rig() == camera.rig()
        np.testing.assert_array_equal(simulated.T_world_camera, frame.T_world_camera)
        replayed = replay.capture(key=relpath)
        assert isinstance(replayed, StereoCapture) and replayed.key == relpath
        np.testing.assert_array_equal(replayed.left, frame.left)
        assert replayed.meta["capture"] == folder.name


def test_simulated_camera_in_a_dagster_run(sim):
    base, folders, rows = sim
    scene_rel, render_seed = _truth_for(rows, folders[0].relative_to(base / "root").as_posix())

    @dg.asset
    def first_view(camera: StereoCamera) -> None:
        a = camera.capture()  # at the scene's camera_start
        b = camera.capture()
        assert a.left.shape == (240, 320, 3) and a.depth_m.shape == (240, 320)
        assert not np.array_equal(a.left, b.left)  # the generator advances between captures
        assert np.nanstd(a.depth_m - b.depth_m) > 0  # noisy depth (RGB-D mode)
        assert a.instance_mask.max() > 0 and a.kind_mask.max() > 0

    camera = SimulatedStereoCamera(scene_dir=str(base / "truth" / scene_rel), seed=render_seed)
    result = dg.materialize([first_view], resources={"camera": camera})
    assert result.success


def test_keyed_captures_do_not_depend_on_order(sim):
    base, folders, rows = sim
    scene_rel, _ = _truth_for(rows, folders[1].relative_to(base / "root").as_posix())
    one = SimulatedStereoCamera(scene_dir=str(base / "truth" / scene_rel), seed=1)
    two = SimulatedStereoCamera(scene_dir=str(base / "truth" / scene_rel), seed=1)
    one.capture(key="warm-up")
    a, b = one.capture(key="view-3"), two.capture(key="view-3")
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.instance_mask, b.instance_mask)
    c = two.capture(key="view-4")
    assert not np.array_equal(a.left, c.left)
    truth = one.render_view(key="view-3")
    assert set(truth.label_to_id.values()) == {o.id for o in one.scene.objects}


def test_replay_errors_and_listing(sim):
    base, folders, _ = sim
    replay = ReplayStereoCamera(root=str(base / "root"))
    refs = replay.captures()
    assert [r.relpath for r in refs] == sorted(f.relative_to(base / "root").as_posix() for f in folders)
    assert replay.locate(refs[0].key) == refs[0]
    with pytest.raises(ValueError, match="cannot move"):
        replay.capture(pose=np.eye(4), key="fruitlets/2021-05-18/c000")
    with pytest.raises(ValueError, match="key"):
        replay.capture()
    for bad in ("../truth", "/etc", ""):
        with pytest.raises(ValueError, match="relative"):
            replay.read(bad)
    with pytest.raises(InputError, match="left"):
        replay.read("fruitlets/2021-05-18/missing")


def test_bad_scene_dir_and_pose(sim, tmp_path: Path):
    with pytest.raises(InputError, match="scene.yaml"):
        SimulatedStereoCamera(scene_dir=str(tmp_path)).rig()
    base, _, rows = sim
    camera = SimulatedStereoCamera(scene_dir=str(base / "truth" / rows[0]["scene"]))
    with pytest.raises(ValueError, match="pose"):
        camera.capture(pose=np.eye(3))
