"""A rendered simulated capture as the gnn associator sees it (640×480, rendered once per session)."""

import pytest


@pytest.fixture(scope="session")
def labelled_captures():
    """Two labelled captures of one cluster on two days (seed 4242, never used for training), with
    the SGBM band the shipped weights were trained on (the tests check the resource's wiring and
    the weights' basic behaviour; their accuracy on the pipeline's band is the benchmark's: on this
    cluster, at 640 px width where most fruit get hardly any valid disparity, the network alone
    pairs one target fruit wrongly there)."""
    from smallcrop_pipelines.association.dataset import LEGACY_SGBM_BAND, SeasonSpec, labelled_season

    spec = SeasonSpec(
        seed=4242,
        n_clusters=1,
        days=("2024-05-18", "2024-05-21"),
        width=640,
        height=480,
        sgbm_band=LEGACY_SGBM_BAND,
    )
    caps = list(labelled_season(spec))
    assert len(caps) == 2
    return caps
