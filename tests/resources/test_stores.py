"""Store resources: built from an output root, usable from a Dagster asset."""

# No `from __future__ import annotations` here: Dagster reads the asset's parameter annotations
# at definition time to find its context and resources.

import uuid

import dagster as dg
import fsspec
import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.resources.stores import ArrayStoreResource, TableStoreResource, stores_for_out
from smallcrop_pipelines.storage.arrays import ArrayStore
from smallcrop_pipelines.storage.tables import TableStore


def test_stores_for_out_names_the_contract_files(tmp_path):
    resources = stores_for_out(tmp_path / "OUT")
    assert set(resources) == {"arrays", "tables"}
    assert isinstance(resources["arrays"], ArrayStoreResource)
    assert isinstance(resources["tables"], TableStoreResource)
    assert resources["arrays"].url == str(tmp_path / "OUT" / "smallcrop.zarr")
    assert resources["tables"].path == str(tmp_path / "OUT" / "smallcrop.duckdb")
    assert isinstance(resources["arrays"].store, ArrayStore)
    assert isinstance(resources["tables"].store, TableStore)


def test_stores_for_out_with_an_object_store_root():
    resources = stores_for_out("memory://bucket/OUT")
    assert resources["arrays"].url == "memory://bucket/OUT/smallcrop.zarr"
    assert resources["tables"].path == "memory://bucket/OUT/smallcrop.tables"  # Parquet, not a DuckDB file
    assert resources["tables"].store.backend == "parquet"
    assert stores_for_out("relative/OUT")["tables"].store.backend == "duckdb"
    s3 = stores_for_out("s3://bucket/out")  # nothing is opened: s3fs need not be installed
    assert s3["tables"].path == "s3://bucket/out/smallcrop.tables"
    assert s3["arrays"].url == "s3://bucket/out/smallcrop.zarr"


@pytest.fixture(params=["local", "memory"])
def out(request, tmp_path):
    """An output root: a local folder, or a memory:// URL (removed afterwards)."""
    if request.param == "local":
        yield tmp_path
        return
    bucket = f"test-{uuid.uuid4().hex}"
    yield f"memory://{bucket}/OUT"
    fs = fsspec.filesystem("memory")
    if fs.exists(f"/{bucket}"):
        fs.rm(f"/{bucket}", recursive=True)


def test_resources_work_inside_a_materialisation(out):
    @dg.asset(partitions_def=dg.StaticPartitionsDefinition(["c1"]))
    def disparity(context: dg.AssetExecutionContext, arrays: ArrayStoreResource, tables: TableStoreResource):
        key = context.partition_key
        location = arrays.write("disparity", key, {"disparity_px": np.full((4, 5), np.nan, np.float32)})
        rows = pd.DataFrame({"image": [key], "seed_count": [7]})
        tables.replace_partition("seed_scan_counts", rows, {"image": key})
        return dg.MaterializeResult(metadata={"path": location})

    resources = stores_for_out(out)
    for _ in range(2):  # a re-run replaces, never duplicates
        result = dg.materialize([disparity], resources=resources, partition_key="c1")
        assert result.success
    arrays, tables = resources["arrays"], resources["tables"]
    assert arrays.partitions("disparity") == ["c1"]
    assert np.isnan(arrays.read_array("disparity", "c1", "disparity_px")).all()
    assert arrays.exists("disparity", "c1") and arrays.attrs("disparity", "c1") == {}
    assert tables.read("seed_scan_counts").to_dict("list") == {"image": ["c1"], "seed_count": [7]}
    assert tables.tables() == ["seed_scan_counts"]
    assert len(tables.query("SELECT * FROM seed_scan_counts WHERE seed_count = ?", [7])) == 1
    arrays.delete("disparity", "c1")
    assert not arrays.exists("disparity", "c1")
