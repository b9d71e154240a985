"""A rendered simulated capture as the gnn associator sees it (640×480, rendered once per session)."""

import pytest


@pytest.fixture(scope="session")
def labelled_captures():
    """Two labelled captures of one cluster on two days (seed 4242, never used for training)."""
    from smallcrop_pipelines.association.dataset import SeasonSpec, labelled_season

    spec = SeasonSpec(seed=4242, n_clusters=1, days=("2024-05-18", "2024-05-21"), width=640, height=480)
    caps = list(labelled_season(spec))
    assert len(caps) == 2
    return caps
