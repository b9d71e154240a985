"""The segmentation_model asset: trains from an exported COCO set, writes checksummed weights, reports the loss curve."""

import hashlib

import dagster as dg
import numpy as np
import pytest

from smallcrop_pipelines.assets.segmentation import SEGMENTATION_ASSETS, loss_curve, segmentation_model
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.resources.stores import stores_for_out
from smallcrop_pipelines.segmentation.maskrcnn import load_weights
from smallcrop_pipelines.sim.coco import export_fruitlet_coco


@pytest.fixture(scope="module")
def coco(tmp_path_factory):
    out = tmp_path_factory.mktemp("coco")
    return export_fruitlet_coco(out, n_clusters=2, days=["2024-05-01"], seed=1, width=160, height=120)


def run_config(**config):
    return dg.RunConfig(ops={"segmentation_model": {"config": config}})


def test_materialise_trains_writes_weights_and_reports_the_loss_curve(tmp_path, coco):
    assert SEGMENTATION_ASSETS == [segmentation_model]
    out = tmp_path / "out"
    cfg = {
        "coco_dir": str(coco.annotations_path.parent),
        "steps": 4,
        "batch_size": 1,
        "min_size": 120,
        "max_size": 160,
        "val_coco_dir": str(coco.annotations_path.parent),
        "val_score_threshold": 0.0,
    }
    result = dg.materialize(SEGMENTATION_ASSETS, resources=stores_for_out(out), run_config=run_config(**cfg))
    assert result.success
    md = {
        k: v.value
        for k, v in result.asset_materializations_for_node("segmentation_model")[0].metadata.items()
    }
    curve = md["loss_curve"]
    assert curve["step"] == [1, 2, 3, 4] and len(curve["loss"]) == 4
    assert all(np.isfinite(curve["loss"])) and md["first_loss"] == pytest.approx(curve["loss"][0], abs=1e-4)
    assert md["final_loss"] == pytest.approx(curve["loss"][-1], abs=1e-4)  # mean of the last 10 % = 1 step
    assert md["steps"] == 4 and md["n_images"] == coco.n_images == 2
    assert md["n_instances"] == coco.n_annotations
    assert (md["n_fruitlet_cluster"], md["n_fruitlet_other"]) == (coco.n_cluster, coco.n_other)
    assert md["train_s"] > 0 and md["device"] in ("cpu", "cuda")
    assert "loss_objectness" in md["loss_table"]
    path = out / "models" / "segmentation_model.pt"
    assert md["weights_path"] == str(path)
    assert md["weights_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    loaded = load_weights(path)
    assert loaded.arch.min_size == 120 and loaded.extra["settings"]["steps"] == 4
    assert md["val_images"] == 2 and 0.0 <= md["val_recall"] <= 1.0 and 0.0 <= md["val_precision"] <= 1.0


def test_epochs_and_output_path(tmp_path, coco):
    weights = tmp_path / "mine" / "w.pt"
    cfg = {
        "coco_dir": str(coco.annotations_path),
        "epochs": 1,
        "batch_size": 2,
        "min_size": 120,
        "max_size": 160,
        "output_path": str(weights),
    }
    result = dg.materialize(
        SEGMENTATION_ASSETS, resources=stores_for_out(tmp_path / "out"), run_config=run_config(**cfg)
    )
    md = result.asset_materializations_for_node("segmentation_model")[0].metadata
    assert md["steps"].value == 1 and weights.is_file()  # 1 epoch of 2 images, 2 per step
    assert not (tmp_path / "out" / "models").exists()


def test_a_bad_dataset_fails_naming_the_file(tmp_path):
    bad = tmp_path / "coco"
    bad.mkdir()
    (bad / "annotations.json").write_text('{"images": [], "annotations": []}')
    with pytest.raises(InputError, match="categories"):
        dg.materialize(
            SEGMENTATION_ASSETS,
            resources=stores_for_out(tmp_path / "out"),
            run_config=run_config(coco_dir=str(bad), steps=1),
        )


def test_loss_curve_bins_long_runs():
    assert loss_curve([3.0, 2.0]) == {"step": [1, 2], "loss": [3.0, 2.0]}
    curve = loss_curve(list(range(1000)), points=10)
    assert curve["step"] == list(range(100, 1001, 100)) and curve["loss"][0] == pytest.approx(49.5)
