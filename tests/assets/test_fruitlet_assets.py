"""The fruitlet pipeline end to end through Dagster on a tiny simulated season with bad captures."""

import csv
import shutil

import numpy as np
import pytest
import yaml

from smallcrop_pipelines.capture.frames import read_image, write_image
from smallcrop_pipelines.fruitlets.association import MIN_DEPTH_SUPPORT
from smallcrop_pipelines.runner import run_fruitlets
from smallcrop_pipelines.sim.apriltag import tag_image
from smallcrop_pipelines.sim.season import simulate_fruitlet_season
from smallcrop_pipelines.storage.tables import TableStore
from tests.conftest import write_plane_capture

DAYS = ["2024-05-01", "2024-05-04"]


@pytest.fixture(scope="module")
def season(tmp_path_factory):
    base = tmp_path_factory.mktemp("fruitlet_season")
    root, truth = base / "captures", base / "truth"
    simulate_fruitlet_season(root, truth, n_clusters=2, days=DAYS, seed=5, width=720, height=540)
    # a capture without a tag (a textured plane), one with an unreadable image
    rig = yaml.safe_load((root / "rig.yaml").read_text())
    write_plane_capture(root / "fruitlets" / DAYS[0] / "notag", 0.27, seed=3, rig=rig, pose=False)
    broken = root / "fruitlets" / DAYS[1] / "broken"
    shutil.copytree(root / "fruitlets" / DAYS[1] / "c000", broken)
    (broken / "left.png").write_bytes(b"not a png")
    # a capture showing a second tag of another id: ambiguous cluster
    two = root / "fruitlets" / DAYS[0] / "twotags"
    shutil.copytree(root / "fruitlets" / DAYS[0] / "c000", two)
    left = read_image(two / "left.png")
    patch = np.repeat(tag_image(500, px_per_cell=8)[:, :, None], 3, axis=2)
    left[10 : 10 + patch.shape[0], 10 : 10 + patch.shape[1]] = patch
    write_image(two / "left.png", left)
    out = base / "out"
    summary, season_result = run_fruitlets(root, out, progress=lambda _: None)
    with (truth / "fruitlets.csv").open() as fh:
        truth_rows = list(csv.DictReader(fh))
    return root, out, summary, season_result, truth_rows


def test_every_capture_has_an_outcome_and_bad_ones_fail_alone(season):
    root, out, summary, season_result, _ = season
    assert season_result.success
    assert [relpath for relpath, _ in summary.failed] == [f"fruitlets/{DAYS[1]}/broken"]
    # only the broken capture's batch fell back to one run per capture (a batch that fails for
    # another reason, e.g. its table rows cannot be written together, would run every capture
    # alone: right, but several times slower)
    assert summary.batch_failures and all("broken/left.png" in r for r in summary.batch_failures)
    assert "left.png" in summary.failed[0][1]
    store = TableStore(out / "smallcrop.duckdb")
    caps = store.read("fruitlet_captures").set_index("capture")
    assert caps.loc["notag", "status"] == "no_tag" and "no tag36h11" in caps.loc["notag", "error"]
    assert caps.loc["twotags", "status"] == "ambiguous_tag" and "500" in caps.loc["twotags", "error"]
    assert (caps.drop(index=["notag", "twotags"])["status"] == "ok").all()
    assert len(caps) == 6  # 4 simulated captures + 2 without a cluster id; the broken one never got this far
    sizes = store.read("fruitlet_sizes")
    assert not {"notag", "twotags"} & set(sizes["capture"])  # no cluster id: nothing sized or guessed
    # the unreadable capture has its outcome in the generic captures table
    generic = store.read("captures").set_index("relpath")
    assert generic.loc[f"fruitlets/{DAYS[1]}/broken", "status"] == "failed"
    assert "left.png" in generic.loc[f"fruitlets/{DAYS[1]}/broken", "error"]
    assert (generic.drop(index=f"fruitlets/{DAYS[1]}/broken")["status"] == "ok").all()


def _found_and_errors(sizes, truth_rows):
    """Target fruit (in-cluster, at least half visible), how many a detection is on, and the size
    errors of those sized."""
    errors, found, targets = [], 0, 0
    for t in truth_rows:
        if t["in_cluster"] != "true" or float(t["visible_fraction"]) < 0.5:
            continue
        targets += 1
        mine = sizes[(sizes["capture"] == t["capture"]) & (sizes["day"].astype(str).str[:10] == t["day"])]
        if not len(mine):
            continue
        dist = np.hypot(mine["u_px"] - float(t["u_px"]), mine["v_px"] - float(t["v_px"]))
        k = int(np.argmin(dist.to_numpy()))
        radius_px = 0.5 * mine["minor_px"].iloc[k]
        if dist.iloc[k] < max(3.0, radius_px):
            found += 1
            if np.isfinite(mine["diameter_mm"].iloc[k]):
                errors.append(mine["diameter_mm"].iloc[k] - float(t["diameter_mm"]))
    return found, targets, np.asarray(errors)


def test_sizes_are_close_to_the_truth(season):
    _, out, _, _, truth_rows = season
    sizes = TableStore(out / "smallcrop.duckdb").read("fruitlet_sizes")
    found, targets, errors = _found_and_errors(sizes, truth_rows)
    assert targets >= 4
    assert found / targets >= 0.75
    # half-resolution images (fruit ~15 px across): typical errors well under a millimetre; a rare
    # gross error (two touching fruit taken as one) is allowed here, the benchmark measures MAE
    errors = np.abs(errors)
    assert len(errors) >= 3 and np.median(errors) < 0.8 and np.mean(errors < 1.0) >= 0.7
    # the association's depth support: a share of each mask (0 also for a sliver, which keeps its
    # centre), and a centre wherever the depth is trusted
    support = sizes["depth_support"].to_numpy()
    assert np.all((support >= 0) & (support <= 1)) and np.median(support) > 0.5
    has_centre = np.isfinite(sizes[["x_tag_m", "y_tag_m", "z_tag_m"]].to_numpy()).all(axis=1)
    assert has_centre[support >= MIN_DEPTH_SUPPORT].all()


def test_sizes_say_which_views_gave_them_and_the_right_detections_are_stored(season):
    from smallcrop_pipelines.fruitlets.detections import unpack
    from smallcrop_pipelines.fruitlets.views import RIGHT
    from smallcrop_pipelines.resources.stores import stores_for_out

    _, out, _, _, _ = season
    sizes = TableStore(out / "smallcrop.duckdb").read("fruitlet_sizes")
    sized = sizes[sizes["diameter_mm"].notna()]
    assert (
        set(sized["sized_from"]) <= {"left", "right", "both"}
        and sizes["sized_from"][sizes["diameter_mm"].isna()].isna().all()
    )
    both = sized[sized["sized_from"] == "both"]
    assert len(both) >= 1
    np.testing.assert_allclose(
        both["diameter_mm"], 0.5 * (both["diameter_left_mm"] + both["diameter_right_mm"])
    )
    left = sized[sized["sized_from"] == "left"]
    np.testing.assert_allclose(left["diameter_mm"], left["diameter_left_mm"])
    assert left["diameter_right_mm"].isna().all()
    # only the tagged cluster's fruit are looked for in the right image
    assert (sizes["sized_from"].isin(["right", "both"]) <= sizes["in_cluster"]).all()
    arrays = stores_for_out(out)["arrays"]
    key = str(both["capture_key"].iloc[0])
    x0, y0, x1, y1 = arrays.attrs("fruitlet_masks", key)["right_region"]
    right = unpack(arrays.read("fruitlet_masks", key), prefix=RIGHT)
    assert right and all(x0 <= d.box_xyxy[0] and d.box_xyxy[2] <= x1 and y0 <= d.box_xyxy[1] for d in right)


def test_tracks_link_days_and_a_rerun_changes_nothing(season):
    root, out, _, _, _ = season
    store = TableStore(out / "smallcrop.duckdb")
    tracks = store.read("fruitlet_tracks")
    sizes = store.read("fruitlet_sizes")
    assert len(tracks) == len(sizes)
    per_track_days = tracks.groupby("track_id")["day"].nunique()
    assert (per_track_days == 2).any()  # some fruit followed from day 1 to day 2
    assert not tracks.duplicated(["day", "capture", "track_id"]).any()
    growth = store.read("growth_summary", where={"source": "vision"})
    assert len(growth) == 1 and growth["n_fruitlets"].iloc[0] >= 1
    before = {t: len(store.read(t)) for t in ("fruitlet_sizes", "fruitlet_tracks", "fruitlet_captures")}
    summary, again = run_fruitlets(root, out, progress=lambda _: None)
    assert again.success
    assert summary.succeeded == []  # nothing new; the broken capture fails again, alone
    assert [r for r, _ in summary.failed] == [f"fruitlets/{DAYS[1]}/broken"]
    assert {t: len(store.read(t)) for t in before} == before


def test_fruitlet_tracks_reads_one_cluster_tag_at_a_time(monkeypatch):
    import pandas as pd

    import smallcrop_pipelines.assets.fruitlets as module

    built: list[str] = []
    monkeypatch.setattr(
        module,
        "_observation",
        lambda rows, arrays, association: (
            built.append(rows["capture_key"].iloc[0]) or rows["capture_key"].iloc[0]
        ),
    )
    sizes = pd.DataFrame(
        {
            "capture_key": ["d2/b", "d1/b", "d1/a", "d2/a", "d1/a"],
            "tag_id": [7, 7, 3, 3, 3],
            "detection_id": [0, 0, 0, 0, 1],
        }
    )
    by_tag = module._observations_by_tag(sizes, None, True)
    assert next(by_tag) == (3, ["d1/a", "d2/a"])  # tag 3's captures, in capture order
    assert built == ["d1/a", "d2/a"]  # tag 7's not read yet: one cluster's pixels in memory
    assert next(by_tag) == (7, ["d1/b", "d2/b"])
    assert next(by_tag, None) is None


def test_the_gnn_reads_only_its_window_and_tracks_as_with_the_whole_capture(season, monkeypatch):
    from smallcrop_pipelines.assets.fruitlets import season_tracks
    from smallcrop_pipelines.resources.association import AttentionalAssociator, FruitletAssociator
    from smallcrop_pipelines.resources.stores import stores_for_out

    _, out, _, _, _ = season
    stores = stores_for_out(out)
    gnn = AttentionalAssociator()
    read: list[tuple] = []
    real_read = type(stores["arrays"]).read_window
    monkeypatch.setattr(
        type(stores["arrays"]),
        "read_window",
        lambda self, asset, key, name, window: (
            read.append((name, window)) or real_read(self, asset, key, name, window)
        ),
    )
    windowed = season_tracks(stores["tables"], stores["arrays"], gnn)
    assert read and all((y1 - y0) * (x1 - x0) < 540 * 720 for _, ((y0, y1), (x0, x1)) in read)
    stored = TableStore(out / "smallcrop.duckdb").read("fruitlet_tracks")
    key = ["capture", "detection_id"]
    assert list(windowed.sort_values(key)["track_id"]) == list(stored.sort_values(key)["track_id"])
    monkeypatch.setattr(AttentionalAssociator, "pixel_window", FruitletAssociator.pixel_window)  # all of it
    read.clear()
    whole = season_tracks(stores["tables"], stores["arrays"], gnn)
    assert all(window == ((0, 540), (0, 720)) for _, window in read)
    assert (
        whole.sort_values(key).reset_index(drop=True).equals(windowed.sort_values(key).reset_index(drop=True))
    )


def test_the_benchmark_compares_the_associators_on_the_stored_season(season):
    from benchmarks import fruitlets as bench
    from smallcrop_pipelines.capture.rig import load_rig
    from smallcrop_pipelines.evaluation.fruitlets import load_truth

    root, out, _, _, _ = season
    truth, _ = load_truth(root.parent / "truth")
    days = sorted(set(truth["day"]))
    text = bench.compare_associators(
        root, out, truth, days, load_rig(root / "rig.yaml").baseline_m, ["hungarian", "gnn"], wall_s=10.0
    )
    rows = [line for line in text.splitlines() if line.startswith("| hungarian") or line.startswith("| gnn")]
    assert len(rows) == 2 and rows[1].startswith("| gnn (the default) |")
    cells = [r.strip("|").split("|") for r in rows]
    assert all(float(c[1]) > 0 and c[3].strip().endswith("%") for c in cells)
    assert float(cells[1][6]) == pytest.approx(
        10.0 / 4, abs=0.01
    )  # the default's own: the wall time / captures


def test_the_same_season_stored_as_srgb_finds_and_sizes_the_fruit_as_the_linear_one(season, tmp_path):
    """rig.yaml's encoding reaches the stages that decode it (the stored rig says srgb), and an
    sRGB capture gives what the simulator's linear one gives — up to borderline detections, which
    the 8-bit round trip through the curve can flip (it coarsens the brightest values). On fruit
    this small the undecoded images find as many (their sizes are worse); what decoding is worth
    on full-size captures is in BENCHMARKS.md (*Classical detector alone*)."""
    from smallcrop_pipelines.assets.stereo import _rig_of
    from smallcrop_pipelines.resources.stores import stores_for_out

    _, out, _, _, truth_rows = season
    root = tmp_path / "captures"
    simulate_fruitlet_season(
        root, tmp_path / "truth", n_clusters=2, days=DAYS, seed=5, width=720, height=540, encoding="srgb"
    )
    summary, result = run_fruitlets(root, tmp_path / "out", progress=lambda _: None)
    assert result.success and not summary.failed
    linear = _found_and_errors(TableStore(out / "smallcrop.duckdb").read("fruitlet_sizes"), truth_rows)
    srgb = _found_and_errors(
        TableStore(tmp_path / "out" / "smallcrop.duckdb").read("fruitlet_sizes"), truth_rows
    )
    assert srgb[1] == linear[1] >= 4 and srgb[0] >= linear[0] - 1
    assert len(srgb[2]) >= len(linear[2]) - 1 and np.median(np.abs(srgb[2])) < 0.8
    tracks = TableStore(tmp_path / "out" / "smallcrop.duckdb").read("fruitlet_tracks")
    assert (tracks.groupby("track_id")["day"].nunique() == 2).any()
    arrays = stores_for_out(tmp_path / "out")["arrays"]
    key = str(TableStore(tmp_path / "out" / "smallcrop.duckdb").read("fruitlet_sizes")["capture_key"].iloc[0])
    assert _rig_of(arrays, key)[0].encoding == "srgb"
    assert _rig_of(stores_for_out(out)["arrays"], key)[0].encoding == "linear"


def test_each_segmented_capture_says_how_finely_its_cluster_is_imaged(season):
    """``fruitlet_masks`` metadata ``cluster_px_per_mm``: fx over the tag's depth — this season's
    720×540 rig (fx 875 px) at 0.2–0.4 m images 2.2–4.4 px/mm; none for a capture without a tag."""
    import dagster as dg

    from smallcrop_pipelines.runner import open_instance

    _, out, _, _, _ = season
    instance = open_instance(out)
    records = instance.fetch_materializations(dg.AssetKey("fruitlet_masks"), limit=200).records
    seen: dict[str, dict] = {}
    for record in records:
        event = record.asset_materialization
        seen.setdefault(event.metadata["capture"].value, {k: v.value for k, v in event.metadata.items()})
    assert seen
    for capture, meta in seen.items():
        if meta["status"] == "ok":
            assert 875.0 / 400 <= meta["cluster_px_per_mm"] <= 875.0 / 200, capture
        elif "notag" in capture:
            assert "cluster_px_per_mm" not in meta


def test_two_captures_of_a_cluster_on_one_day_share_its_tracks_and_average_its_sizes(tmp_path):
    """CONTRACTS.md §3 allows several captures of a cluster per day: a fruit seen in both of a
    day's captures gets one track, and the growth tables take the mean of its sizes that day."""
    from smallcrop_pipelines.evaluation.fruitlets import load_truth, match_detections

    root, truth_dir = tmp_path / "captures", tmp_path / "truth"
    simulate_fruitlet_season(
        root, truth_dir, n_clusters=2, days=DAYS, seed=5, width=720, height=540, captures_per_cluster=2
    )
    summary, result = run_fruitlets(root, tmp_path / "out", progress=lambda _: None)
    assert result.success and not summary.failed and len(summary.succeeded) == 8
    store = TableStore(tmp_path / "out" / "smallcrop.duckdb")
    sizes, tracks = store.read("fruitlet_sizes"), store.read("fruitlet_tracks")
    truth, _ = load_truth(truth_dir)
    matched = match_detections(sizes, truth, baseline_m=0.06)
    matched = matched[matched["detection_id"].notna() & matched["fruit_id"].notna()]
    matched = matched.assign(day=matched["day"].astype(str), detection_id=matched["detection_id"].astype(int))
    tr = tracks.assign(day=tracks["day"].astype(str).str[:10])
    m = matched.merge(tr, on=["day", "capture", "detection_id"], how="inner")
    same_day = m.groupby(["fruit_id", "day"])["track_id"].agg(["size", "nunique"])
    both = same_day[same_day["size"] == 2]
    assert len(both) >= 6  # fruit found in both captures of a day
    assert (both["nunique"] == 1).mean() >= 0.8  # ... are one track
    growth = store.read("fruitlet_growth", where={"source": "vision"})
    assert not growth.duplicated(["track_id", "start_day", "end_day"]).any()
    s = sizes.merge(tracks, on=["day", "capture", "detection_id"])
    s = s[np.isfinite(s["diameter_mm"].astype(float))]
    for row in growth.head(10).itertuples():
        mine = s[(s["track_id"] == row.track_id) & (s["day"].astype(str).str[:10] == str(row.start_day)[:10])]
        assert row.start_mm == pytest.approx(mine["diameter_mm"].astype(float).mean(), abs=1e-6)
    assert (s.groupby(["track_id", s["day"].astype(str)])["capture"].nunique() == 2).any()
