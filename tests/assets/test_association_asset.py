"""The association_model asset through Dagster on a tiny simulated set: weights, checksum, curves."""

import dagster as dg

from smallcrop_pipelines.assets.association import ASSOCIATION_ASSETS, association_model
from smallcrop_pipelines.association.train import checksum_path, file_sha256, load_weights
from smallcrop_pipelines.resources.stores import stores_for_out

TINY = {
    "train_sizes": ["480x360:1"],
    "val_sizes": ["480x360:1"],
    "clusters_per_season": 1,
    "days": ["2024-05-18", "2024-05-21"],
    "level_cycle": ["default"],
    "dim": 32,
    "layers": 2,
    "sinkhorn_iters": 10,
    "steps": 4,
    "batch_size": 2,
    "eval_every": 2,
    "device": "cpu",
}


def test_association_model_trains_writes_checked_weights_and_records_curves(tmp_path):
    out = tmp_path / "out"
    result = dg.materialize(
        ASSOCIATION_ASSETS,
        resources=stores_for_out(out),
        run_config={"ops": {"association_model": {"config": TINY}}},
    )
    assert result.success
    meta = result.asset_materializations_for_node("association_model")[0].metadata
    weights = out / "association" / "association_gnn.pt"
    assert meta["weights"].value == str(weights) and weights.is_file()
    assert meta["sha256"].value == file_sha256(weights) == checksum_path(weights).read_text().split()[0]
    curves = meta["curves"].value
    assert (
        curves["step"] == [2, 4] and len(curves["train_loss"]) == 2 and len(curves["val_matching_score"]) == 2
    )
    assert "curves_plot" in meta and meta["parameters"].value > 0
    model, info = load_weights(weights)
    assert model.config.dim == 32 and info["asset_config"]["steps"] == 4 and info["device"] == "cpu"
    # the defaults: the pairwise centre prior, light and realistic detector faults mixed per capture
    assert model.config.centre_prior and info["data"]["detector_faults"] == "mixed"
    # the training set is cached under OUT: a second run simulates nothing new
    cached = sorted((out / "association" / "training_set").glob("*.npz"))
    assert len(cached) == 2
    mtimes = [p.stat().st_mtime_ns for p in cached]
    assert dg.materialize(
        [association_model],
        resources=stores_for_out(out),
        run_config={"ops": {"association_model": {"config": {**TINY, "steps": 2}}}},
    ).success
    assert [p.stat().st_mtime_ns for p in cached] == mtimes
