"""The `smallcrop` command: contract commands, exit codes and one-line errors."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.frames import read_image, write_image
from smallcrop_pipelines.capture.rig import UnrectifiedRig, load_rig
from smallcrop_pipelines.cli import main
from smallcrop_pipelines.stereo.rectify import rectification_for, rectify_points
from tests.conftest import DATA, TINY_RIG, plane_pair


def test_disparity_command_writes_float32_with_nan(tmp_path, capsys):
    left, right = plane_pair(TINY_RIG, 0.25, seed=3)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", right)
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(TINY_RIG))
    out = tmp_path / "d.npy"
    code = main(
        ["disparity", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--rig", str(tmp_path / "rig.yaml"),
         "--out", str(out), "--working-distance-m", "0.25"]
    )  # fmt: skip
    assert code == 0
    disp = np.load(out)
    assert disp.dtype == np.float32 and disp.shape == (TINY_RIG["height"], TINY_RIG["width"])
    assert np.isnan(disp).any()  # the left border has no match
    assert np.nanmedian(disp) == pytest.approx(TINY_RIG["fx"] * TINY_RIG["baseline_m"] / 0.25, rel=0.005)
    assert "wrote" in capsys.readouterr().out


def test_disparity_command_bad_rig_is_one_line(tmp_path, capsys):
    left, right = plane_pair(TINY_RIG, 0.25, seed=3)
    write_image(tmp_path / "left.png", left)
    write_image(tmp_path / "right.png", right)
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump({**TINY_RIG, "baseline_m": 0}))
    code = main(["disparity", str(tmp_path / "left.png"), str(tmp_path / "right.png"),
                 "--rig", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "d.npy")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "rig.yaml: baseline_m: must be > 0" in err
    assert not (tmp_path / "d.npy").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "sorghum", "--out", "r", "--truth", "t"],
    ],
)
def test_unfinished_commands_say_so(argv, capsys):
    assert main(argv) == 2
    assert "not implemented yet" in capsys.readouterr().err


def test_calibrate_real_chessboard_then_rectified_rows_agree(tmp_path, capsys):
    pairs = DATA / "opencv_stereo_chessboard"
    rig_path = tmp_path / "rig.yaml"
    assert (
        main(
            [
                "calibrate",
                "--pairs",
                str(pairs),
                "--board",
                "9x6",
                "--square-mm",
                "25",
                "--out",
                str(rig_path),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "RMS reprojection error" in printed
    rig = load_rig(rig_path)
    assert isinstance(rig, UnrectifiedRig) and (rig.width, rig.height) == (640, 480)
    rect = rectification_for(rig)
    dy = []
    for left_file in sorted(pairs.glob("left*.jpg")):
        right_file = pairs / left_file.name.replace("left", "right")
        grey = [cv2.cvtColor(read_image(f), cv2.COLOR_RGB2GRAY) for f in (left_file, right_file)]
        found = [cv2.findChessboardCorners(g, (9, 6)) for g in grey]
        if not (found[0][0] and found[1][0]):
            continue
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        corners = [
            cv2.cornerSubPix(g, f[1], (5, 5), (-1, -1), crit).reshape(-1, 2)
            for g, f in zip(grey, found, strict=True)
        ]
        left_r = rectify_points(corners[0], "left", rect)
        right_r = rectify_points(corners[1], "right", rect)
        dy.append(left_r[:, 1] - right_r[:, 1])
    dy = np.concatenate(dy)
    assert len(dy) >= 9 * 6 * 8
    assert np.sqrt(np.mean(dy**2)) < 0.5


def test_calibrate_without_pairs_fails_clearly(tmp_path, capsys):
    assert main(["calibrate", "--pairs", str(tmp_path), "--board", "9x6", "--square-mm", "25",
                 "--out", str(tmp_path / "rig.yaml")]) == 2  # fmt: skip
    assert str(tmp_path) in capsys.readouterr().err


def test_run_stereo_exit_status_names_the_failing_capture(capture_root, tmp_path, capsys):
    (capture_root / "sorghum" / "p01" / "f000" / "right.png").write_bytes(b"broken")
    code = main(["run", "stereo", "--captures", str(capture_root), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 1
    assert "2 capture(s) processed" in captured.out
    assert "sorghum/p01/f000" in captured.err and "right.png" in captured.err


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--captures", "2"]) == 0
    printed = capsys.readouterr().out
    assert "smallcrop ui --out" in printed and "2 capture(s) processed" in printed
    from smallcrop_pipelines.storage.tables import TableStore

    store = TableStore(out / "smallcrop.duckdb")
    rows = store.read("stereo_frames")
    assert len(rows) == 2 + 6  # the stereo captures + the fruitlet season (3 clusters x 2 days)
    # flash captures: dark, textureless background is invalid; the lit plant must match
    assert (rows.valid_fraction > 0.1).all()
    assert rows.median_depth_m.between(0.18, 0.36).all()  # the simulated hand-held range
    assert (store.read("fruitlet_captures")["status"] == "ok").all()
    assert store.read("fruitlet_sizes")["diameter_mm"].notna().sum() >= 6
    assert len(store.read("growth_summary", where={"source": "vision"})) == 1
    assert (out / "report.html").is_file() and "season report" in printed
    # a second demo run into the same OUT re-simulates identical files and so runs nothing
    shutil.rmtree(out / "sim")
    assert main(["demo", "--out", str(out), "--captures", "2"]) == 0
    again = capsys.readouterr().out
    assert "2 capture(s) unchanged" in again and "6 capture(s) unchanged" in again


def test_simulate_fruitlets_writes_the_contract_layout(tmp_path, capsys):
    root, truth = tmp_path / "root", tmp_path / "truth"
    argv = ["simulate", "fruitlets", "--out", str(root), "--truth", str(truth), "--clusters", "1"]
    assert main([*argv, "--days", "2024-05-01,2024-05-04", "--seed", "5"]) == 0
    assert "wrote 2 capture(s)" in capsys.readouterr().out
    from smallcrop_pipelines.capture.layout import discover_captures

    refs, problems = discover_captures(root)
    assert problems == [] and [r.day.isoformat() for r in refs] == ["2024-05-01", "2024-05-04"]
    header = (truth / "fruitlets.csv").read_text().splitlines()[0]
    assert header == "day,capture,fruit_id,tag_id,in_cluster,u_px,v_px,diameter_mm,visible_fraction"
    assert main([*argv, "--days", "May 1"]) == 2
    assert "--days must be YYYY-MM-DD" in capsys.readouterr().err
    assert main([*argv, "--encoding", "log"]) == 2
    assert "--encoding must be one of srgb, linear" in capsys.readouterr().err
    assert main([*argv, "--baseline-m", "2"]) == 2
    assert "camera baseline_m must be 0.005..0.5 m (got 2.0)" in capsys.readouterr().err
    assert main([*argv, "--width", "640", "--fx", "20"]) == 2
    assert "camera fx must be 80..12800 px for 640 px wide (got 20.0)" in capsys.readouterr().err
    far = ["--out", str(tmp_path / "far"), "--truth", str(tmp_path / "far_truth"), "--clusters", "1"]
    far_args = [
        *far,
        "--days",
        "2024-05-01",
        "--width",
        "320",
        "--height",
        "240",
        "--distance-m",
        "0.45",
        "0.5",
    ]
    assert main(["simulate", "fruitlets", *far_args]) == 0
    assert "wrote 1 capture(s)" in capsys.readouterr().out
    assert main([*argv, "--captures-per-cluster", "0"]) == 2
    assert "captures_per_cluster must be an integer in 1..8 (got 0)" in capsys.readouterr().err
    assert main([*argv, "--distance-m", "0.5", "0.4"]) == 2
    assert "distance_m must be near <= far within 0.05..3 m (got 0.5, 0.4)" in capsys.readouterr().err


def test_a_batch_that_failed_as_a_whole_while_every_capture_succeeded_is_reported(tmp_path, capsys):
    from smallcrop_pipelines.cli import _print_summary
    from smallcrop_pipelines.runner import RunSummary

    quiet = RunSummary(succeeded=["a", "b"])
    assert _print_summary(quiet, tmp_path) == 0 and "warning" not in capsys.readouterr().err
    slow = RunSummary(succeeded=["a", "b"], batch_failures=["fruitlet_sizes: table 'x': cannot stage"])
    assert _print_summary(slow, tmp_path) == 0  # the results are right: not a failure
    err = capsys.readouterr().err
    assert "1 batch(es)" in err and "one capture at a time" in err and "cannot stage" in err
    # when a capture did fail, its batch's fallback is the expected path: no warning
    bad = RunSummary(
        failed=[("c/broken", "left.png: cannot decode")], batch_failures=["left.png: cannot decode"]
    )
    assert _print_summary(bad, tmp_path) == 1 and "warning" not in capsys.readouterr().err
