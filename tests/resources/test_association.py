"""The association resources pass their configuration to the matchers (no weights, no pixels needed)."""

import pytest

from smallcrop_pipelines.association import ANCHOR_GATE_M, FILL_GATE_M
from smallcrop_pipelines.fruitlets.association import DEFAULT_GATE_M, REPROJECTION_TOLERANCE
from smallcrop_pipelines.resources.association import ASSOCIATION_BACKENDS, AttentionalAssociator


class RecordingMatcher:
    sha256 = "0" * 64
    device = "cpu"

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def match(self, previous, current, **kwargs):
        self.calls.append(kwargs)
        return []


@pytest.fixture()
def recording(monkeypatch):
    import smallcrop_pipelines.association.inference as inference

    matcher = RecordingMatcher()
    monkeypatch.setattr(inference, "matcher_for", lambda path, device="auto": matcher)
    return matcher


@pytest.mark.parametrize(
    "config,gate,mode,tolerance,fill_gate",
    [
        # the defaults: the baseline (its gate, its reprojection stage), then the network
        ({}, DEFAULT_GATE_M, "fill", REPROJECTION_TOLERANCE, FILL_GATE_M),
        # the network alone
        ({"anchors": "off", "reprojection_tolerance": None, "gate_m": 0.03}, 0.0, "fill", None, 0.03),
        (
            {"anchors": "veto", "anchor_gate_m": ANCHOR_GATE_M},
            ANCHOR_GATE_M,
            "veto",
            REPROJECTION_TOLERANCE,
            FILL_GATE_M,
        ),
    ],
)
def test_the_gnn_associator_passes_its_anchor_and_reprojection_settings(
    recording, config, gate, mode, tolerance, fill_gate
):
    assoc = ASSOCIATION_BACKENDS["gnn"](**config)
    assert isinstance(assoc, AttentionalAssociator)
    assoc.match(None, None)
    call = recording.calls[-1]
    assert call["anchor_gate_m"] == gate and call["anchor_mode"] == mode
    assert call["reprojection_tolerance"] == tolerance and call["gate_m"] == fill_gate
    info = assoc.describe()
    assert info["anchors"] == config.get("anchors", "fill")
    assert ("anchor_gate_m" in info) == (info["anchors"] != "off")
    assert info["reprojection_tolerance"] == tolerance


def test_the_hungarian_associator_passes_its_reprojection_tolerance(monkeypatch):
    import smallcrop_pipelines.resources.association as module

    calls = []
    monkeypatch.setattr(module, "hungarian_match", lambda a, b, **kw: calls.append(kw) or [])
    ASSOCIATION_BACKENDS["hungarian"]().match(None, None)
    ASSOCIATION_BACKENDS["hungarian"](reprojection_tolerance=None).match(None, None)
    assert [c["reprojection_tolerance"] for c in calls] == [REPROJECTION_TOLERANCE, None]


def test_an_unknown_anchor_mode_is_refused():
    with pytest.raises(Exception, match="anchors"):
        AttentionalAssociator(anchors="sometimes")
