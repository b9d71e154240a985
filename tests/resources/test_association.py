"""The association resources pass their configuration to the matchers (no weights, no pixels needed)."""

import pytest

from smallcrop_pipelines.association import ANCHOR_GATE_M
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
    "config,gate,mode",
    [
        ({}, 0.0, "fill"),
        ({"anchors": "fill"}, ANCHOR_GATE_M, "fill"),
        ({"anchors": "veto", "anchor_gate_m": 0.003}, 0.003, "veto"),
    ],
)
def test_the_gnn_associator_passes_its_anchor_settings(recording, config, gate, mode):
    assoc = ASSOCIATION_BACKENDS["gnn"](**config)
    assert isinstance(assoc, AttentionalAssociator)
    assoc.match(None, None)
    assert recording.calls[-1]["anchor_gate_m"] == gate and recording.calls[-1]["anchor_mode"] == mode
    info = assoc.describe()
    assert info["anchors"] == config.get("anchors", "off")
    assert ("anchor_gate_m" in info) == (info["anchors"] != "off")


def test_an_unknown_anchor_mode_is_refused():
    with pytest.raises(Exception, match="anchors"):
        AttentionalAssociator(anchors="sometimes")
