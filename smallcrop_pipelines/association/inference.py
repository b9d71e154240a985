"""The pairwise matcher of the ``gnn`` associator: observations in, detection pairs out.

:class:`GNNMatcher` wraps a trained :class:`~.gnn.AttentionalAssociationNet`: the local
features of each capture (:func:`~.features.observation_nodes`) are computed once per
observation and kept while the observation lives (a capture is matched against several earlier
ones by :func:`~smallcrop_pipelines.fruitlets.association.build_tracks`); matches are mutual
best pairs of fruitlets with ``P`` above the threshold whose tag-frame centres are not absurdly far
apart, kept by the :data:`PAIR_RULES` rule: by default when at least one of the two detections is
in the cluster (the network is trained on cluster fruitlets only, so it has no opinion on pairs of
two others).

Geometric anchors (``anchor_gate_m > 0``; ``gnn+anchors`` in the benchmark): the Hungarian
baseline (:func:`~smallcrop_pipelines.fruitlets.association.hungarian_match`, the one
implementation) run with a tight gate (:data:`~smallcrop_pipelines.association.ANCHOR_GATE_M`,
derived there) gives pairs whose two centres are so close that they can only be one fruit; with
``anchor_mode`` ``"fill"`` (:data:`ANCHOR_MODES`) these are accepted first and the network's mutual
best pairs are searched among the remaining detections only; with ``"veto"`` the network's pairs
are kept unless they contradict an anchor (no anchor is added). The ``gnn`` associator's default
(``baseline+gnn``) gives the anchors the baseline's own gate and its reprojection stage, so the
network decides only what the baseline leaves (:meth:`GNNMatcher.pairs` has the order of the stages).

:func:`matcher_for` caches one matcher per (weights file, checksum, device) in the process.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from smallcrop_pipelines.association import DEFAULT_MATCH_THRESHOLD, DEFAULT_PAIR_RULE
from smallcrop_pipelines.association.features import NodeArrays, observation_nodes
from smallcrop_pipelines.association.gnn import AttentionalAssociationNet, mutual_matches
from smallcrop_pipelines.association.train import collate, file_sha256, load_weights, resolve_device
from smallcrop_pipelines.fruitlets.association import (
    CaptureObservation,
    hungarian_match,
    ray_match,
    reprojection_match,
)

#: Which mutual-best pairs are kept: "all" (any class, the default: a detector's cluster class is
#: often wrong — the classical segmenter puts ~16 % of the cluster's fruit out of it — and the
#: network is trained with such faults), "either" (at least one detection in the cluster), "both"
#: (both in the cluster: the thesis's rule — a fruitlet whose class is wrong on one day then
#: cannot be tracked across it). "all" scored at least as well as "either" on every development
#: set (seeds 300–303: truth masks at the default and hard settings, classical detections).
PAIR_RULES = ("either", "both", "all")
#: Pairs whose tag-frame centres are farther apart than this are never matched (a loose sanity
#: gate: the Hungarian baseline's is 8 mm; fruit hang 1–2 cm apart and move a few mm a day).
DEFAULT_GATE_M = 0.03

#: How anchors and network pairs combine: "fill" (anchors first, the network's mutual best among
#: the rest) or "veto" (the network's pairs, minus those that contradict an anchor).
ANCHOR_MODES = ("fill", "veto")


def select_pairs(
    log_p: np.ndarray,
    na: NodeArrays,
    nb: NodeArrays,
    centres_a: np.ndarray | None,
    centres_b: np.ndarray | None,
    *,
    threshold: float,
    rule: str = DEFAULT_PAIR_RULE,
    gate_m: float = DEFAULT_GATE_M,
    anchors: Sequence[tuple[int, int]] | None = None,
    anchor_mode: str = "fill",
    known_centres_only: bool = False,
) -> list[tuple[int, int]]:
    """Detection pairs from ``log P̄``: mutual best fruitlet nodes above ``threshold`` kept by
    ``rule`` (:data:`PAIR_RULES`) whose centres, when known, are within ``gate_m`` (``<= 0``: no gate).

    Args:
        anchors: one-to-one detection pairs that hold whatever the network says (the tight-gate
            Hungarian pairs); None or empty: the network alone.
        anchor_mode: :data:`ANCHOR_MODES`. ``"fill"``: the anchors, then the network's mutual best
            pairs among the detections no anchor holds. ``"veto"``: the network's pairs except
            those that pair an anchored detection with another than its anchor partner.
        known_centres_only: drop the network's pairs (not the anchors) in which either centre is
            unknown — when the Hungarian baseline's later stages, which pair such detections by
            where they are seen, run too (:meth:`GNNMatcher.pairs`).
    """
    if rule not in PAIR_RULES:
        raise ValueError(f"rule must be one of {PAIR_RULES} (got {rule!r})")
    if anchor_mode not in ANCHOR_MODES:
        raise ValueError(f"anchor_mode must be one of {ANCHOR_MODES} (got {anchor_mode!r})")
    anchors = [(int(a), int(b)) for a, b in anchors or ()]
    partner_a, partner_b = dict(anchors), {b: a for a, b in anchors}
    if len(partner_a) != len(anchors) or len(partner_b) != len(anchors):
        raise ValueError("anchors must be one-to-one")
    rows, cols = na.detection >= 0, nb.detection >= 0
    if anchors and anchor_mode == "fill":
        rows = rows & ~np.isin(na.detection, list(partner_a))
        cols = cols & ~np.isin(nb.detection, list(partner_b))
    found = mutual_matches(
        torch.from_numpy(np.asarray(log_p)), threshold, torch.from_numpy(rows), torch.from_numpy(cols)
    )
    out = sorted(anchors) if anchor_mode == "fill" else []
    for i, j, _ in found:
        ia, ib = bool(na.in_cluster[i]), bool(nb.in_cluster[j])
        if (rule == "both" and not (ia and ib)) or (rule == "either" and not (ia or ib)):
            continue
        da, db = int(na.detection[i]), int(nb.detection[j])
        if partner_a.get(da, db) != db or partner_b.get(db, da) != da:
            continue  # contradicts an anchor ("veto"; in "fill" anchored nodes are masked out)
        if centres_a is not None and centres_b is not None:
            ca, cb = np.asarray(centres_a[da]), np.asarray(centres_b[db])
            known = bool(np.all(np.isfinite(ca)) and np.all(np.isfinite(cb)))
            if known_centres_only and not known:
                continue
            if gate_m > 0 and known and np.linalg.norm(ca - cb) > gate_m:
                continue
        out.append((da, db))
    return out


#: Default of :meth:`GNNMatcher.settings`'s ``reprojection_tolerance``: the matcher's own setting
#: (None there means "no reprojection stage").
MATCHER_SETTING = object()


@dataclass(frozen=True)
class MatchSettings:
    """How :meth:`GNNMatcher.pairs` turns ``log P̄`` into pairs (:meth:`GNNMatcher.settings` fills
    what a call leaves out from the matcher's own settings)."""

    threshold: float
    rule: str
    gate_m: float
    anchor_gate_m: float
    anchor_mode: str
    reprojection_tolerance: float | None

    @property
    def reprojects_with_anchors(self) -> bool:
        """The reprojection stage runs with the anchors (``"fill"`` anchors and a tolerance),
        before the network; otherwise after the network's pairs."""
        return (
            self.reprojection_tolerance is not None and self.anchor_gate_m > 0 and self.anchor_mode == "fill"
        )


class GNNMatcher:
    """A trained network as a :data:`~smallcrop_pipelines.fruitlets.association.Matcher`."""

    def __init__(
        self,
        model: AttentionalAssociationNet,
        *,
        threshold: float = DEFAULT_MATCH_THRESHOLD,
        rule: str = DEFAULT_PAIR_RULE,
        gate_m: float = DEFAULT_GATE_M,
        anchor_gate_m: float = 0.0,
        anchor_mode: str = "fill",
        reprojection_tolerance: float | None = None,
        device: str = "cpu",
        info: dict | None = None,
        sha256: str | None = None,
        threads: int | None = 1,
    ) -> None:
        """Args:
        anchor_gate_m: gate of the geometric anchors (tight-gate Hungarian pairs, metres; 0: none;
            :data:`~smallcrop_pipelines.association.ANCHOR_GATE_M` is the derived value);
            ``anchor_mode``: :data:`ANCHOR_MODES`.
        reprojection_tolerance: when set, the detections left unmatched are then paired by the
            Hungarian baseline's reprojection stage
            (:func:`~smallcrop_pipelines.fruitlets.association.reprojection_match`) with this
            tolerance and by its last stage (:func:`~smallcrop_pipelines.fruitlets.association.ray_match`,
            after the network); None: neither.
        threads: torch CPU threads for one forward pass (None: torch's setting). The graphs are
            tiny: one thread is the fastest, and on a shared machine extra threads mostly wait
            (measured: ~15 ms per pair with one thread, 10–30× more with two under load).
        """
        self.device = resolve_device(device)
        self.model = model.eval().to(self.device)
        self.threshold = float(threshold)
        if rule not in PAIR_RULES:
            raise ValueError(f"rule must be one of {PAIR_RULES} (got {rule!r})")
        self.rule = rule
        self.gate_m = float(gate_m)
        if anchor_mode not in ANCHOR_MODES:
            raise ValueError(f"anchor_mode must be one of {ANCHOR_MODES} (got {anchor_mode!r})")
        self.anchor_gate_m = float(anchor_gate_m)
        self.anchor_mode = anchor_mode
        self.reprojection_tolerance = reprojection_tolerance
        self.threads = threads
        self.info = info or {}
        self.sha256 = sha256
        self._nodes: weakref.WeakKeyDictionary[CaptureObservation, NodeArrays] = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    @classmethod
    def load(
        cls, path: str | Path, *, device: str = "auto", threshold: float = DEFAULT_MATCH_THRESHOLD
    ) -> GNNMatcher:
        """From a weights file (checksum checked; ``torch.load(weights_only=True)``)."""
        model, info = load_weights(path, device="cpu")
        return cls(model, threshold=threshold, device=device, info=info, sha256=file_sha256(path))

    def nodes(self, obs: CaptureObservation) -> NodeArrays:
        """The observation's nodes (computed once per observation object)."""
        with self._lock:
            cached = self._nodes.get(obs)
        if cached is None:
            cached = observation_nodes(obs, config=self.model.config)
            with self._lock:
                self._nodes[obs] = cached
        return cached

    def log_assignment(
        self, previous: CaptureObservation, current: CaptureObservation
    ) -> tuple[np.ndarray, NodeArrays, NodeArrays]:
        """``log P̄`` ((M + 1) × (N + 1), dustbins last) over the two captures' nodes, and the nodes."""
        na, nb = self.nodes(previous), self.nodes(current)
        saved = torch.get_num_threads()
        if self.threads and self.device.type == "cpu":
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                log_p = self.model(collate([na], self.device), collate([nb], self.device))[0]
        finally:
            torch.set_num_threads(saved)
        m, n = len(na), len(nb)
        out = np.empty((m + 1, n + 1), dtype=np.float64)
        lp = log_p.double().cpu().numpy()
        out[:m, :n], out[:m, n], out[m, :n], out[m, n] = lp[:m, :n], lp[:m, -1], lp[-1, :n], lp[-1, -1]
        return out, na, nb

    def settings(
        self,
        *,
        threshold: float | None = None,
        rule: str | None = None,
        gate_m: float | None = None,
        anchor_gate_m: float | None = None,
        anchor_mode: str | None = None,
        reprojection_tolerance: float | None | object = MATCHER_SETTING,
    ) -> MatchSettings:
        """The settings of one call: those given, the matcher's own for the rest."""
        tol = (
            self.reprojection_tolerance
            if reprojection_tolerance is MATCHER_SETTING
            else reprojection_tolerance
        )
        return MatchSettings(
            threshold=self.threshold if threshold is None else float(threshold),
            rule=self.rule if rule is None else rule,
            gate_m=self.gate_m if gate_m is None else float(gate_m),
            anchor_gate_m=self.anchor_gate_m if anchor_gate_m is None else float(anchor_gate_m),
            anchor_mode=self.anchor_mode if anchor_mode is None else anchor_mode,
            reprojection_tolerance=None if tol is None else float(tol),
        )

    def match(
        self, previous: CaptureObservation, current: CaptureObservation, **overrides
    ) -> list[tuple[int, int]]:
        """Pairs (detection id in ``previous``, detection id in ``current``).

        Mutual best pairs of fruitlet nodes with ``P`` above the threshold, kept by ``rule``
        (:data:`PAIR_RULES`), whose tag-frame centres, where both are known, are at most ``gate_m``
        apart; with ``anchor_gate_m > 0`` combined with the Hungarian pairs within that gate as
        ``anchor_mode`` says (:func:`select_pairs`); with a ``reprojection_tolerance`` the
        Hungarian baseline's reprojection stage pairs more (:meth:`pairs` says when).
        ``overrides``: keywords of :meth:`settings` (left out: the matcher's settings).
        """
        settings = self.settings(**overrides)
        # the fruitlet nodes are the detections: decide from them whether the network (and the
        # features, most of its cost) is needed at all
        ina = [bool(d.in_cluster) for d in previous.detections]
        inb = [bool(d.in_cluster) for d in current.detections]
        has_fruit = bool(ina) and bool(inb)
        if settings.rule == "both":
            has_fruit = has_fruit and any(ina) and any(inb)
        elif settings.rule == "either":
            has_fruit = has_fruit and (any(ina) or any(inb))
        cache: dict = {}
        if has_fruit and settings.anchor_mode == "fill":
            # the network only pairs what the anchors leave: nothing to do when they hold every
            # detection of one of the two captures
            anchors = self._anchors(previous, current, settings, cache)
            has_fruit = len(anchors) < min(len(ina), len(inb))
        log_p, na, nb = self.log_assignment(previous, current) if has_fruit else (None, None, None)
        return self.pairs(previous, current, log_p, na, nb, settings, anchor_cache=cache)

    def pairs(
        self,
        previous: CaptureObservation,
        current: CaptureObservation,
        log_p: np.ndarray | None,
        na: NodeArrays | None,
        nb: NodeArrays | None,
        settings: MatchSettings,
        *,
        anchor_cache: dict | None = None,
    ) -> list[tuple[int, int]]:
        """:meth:`match` from a :meth:`log_assignment` already computed (``log_p`` None: the
        network has nothing to pair, ``na`` and ``nb`` are then not needed; the anchors and the
        reprojection stage still run).

        The order of the stages: with ``"fill"`` anchors the reprojection stage runs with them,
        before the network (the anchors are then the Hungarian baseline with the anchor gate, both
        stages), so the network only decides what geometry could not; without anchors, or with
        ``"veto"``, it pairs what the network left (:attr:`MatchSettings.reprojects_with_anchors`).
        With a reprojection tolerance the baseline's last stage
        (:func:`~smallcrop_pipelines.fruitlets.association.ray_match`: both depths weak) runs
        last, after the network, on what is still unpaired; and the network then pairs only
        detections whose centres are known (``known_centres_only`` of :func:`select_pairs`): one
        without a centre is left to the two stages that pair it by where it is seen — the network
        had paired such a detection with a neighbour whose own partner was gone (development
        seasons 300–305, 2026-12-22, baseline+gnn: classical detections 98.8 → 99.4 %, truth masks
        99.3 % unchanged; 302–307 at the hard levels 95.8 → 96.1 %).
        ``anchor_cache``: a dict in which the anchors are kept per setting (for callers that try
        many settings on one pair).
        """
        s = settings
        anchors = self._anchors(previous, current, s, anchor_cache)
        if log_p is None:
            pairs = list(anchors) if s.anchor_mode == "fill" else []
        else:
            pairs = select_pairs(
                log_p,
                na,
                nb,
                previous.centres_tag_m,
                current.centres_tag_m,
                threshold=s.threshold,
                rule=s.rule,
                gate_m=s.gate_m,
                anchors=anchors,
                anchor_mode=s.anchor_mode,
                known_centres_only=s.reprojection_tolerance is not None,
            )
        if s.reprojection_tolerance is None:
            return pairs
        in_cluster_only = s.rule == "both"
        if not s.reprojects_with_anchors:
            pairs = pairs + reprojection_match(
                previous, current, pairs, tolerance=s.reprojection_tolerance, in_cluster_only=in_cluster_only
            )
        return pairs + ray_match(previous, current, pairs, in_cluster_only=in_cluster_only)

    def _anchors(
        self, previous: CaptureObservation, current: CaptureObservation, s: MatchSettings, cache: dict | None
    ) -> list[tuple[int, int]]:
        """The anchors of these settings (kept in ``cache`` when one is given)."""
        key = (s.anchor_gate_m, s.reprojection_tolerance if s.reprojects_with_anchors else None)
        if cache is not None and key in cache:
            return cache[key]
        anchors = self.anchors(previous, current, *key)
        if cache is not None:
            cache[key] = anchors
        return anchors

    @staticmethod
    def anchors(
        previous: CaptureObservation,
        current: CaptureObservation,
        gate_m: float,
        reprojection_tolerance: float | None = None,
    ) -> list[tuple[int, int]]:
        """The geometric anchors: the Hungarian baseline's 3-D pairs within ``gate_m`` (none when
        ``<= 0``), then, with a ``reprojection_tolerance``, its reprojection stage."""
        if gate_m <= 0:
            return []
        return hungarian_match(
            previous, current, gate_m=gate_m, reprojection_tolerance=reprojection_tolerance, rays=False
        )

    __call__ = match


@lru_cache(maxsize=4)
def _cached(path: str, stamp: tuple[int, int], device: str) -> GNNMatcher:
    del stamp  # part of the key: a changed file loads (and is checked) again
    return GNNMatcher.load(path, device=device)


def matcher_for(path: str | Path, device: str = "auto") -> GNNMatcher:
    """The process's matcher for a weights file (loaded and checksum-checked once per file
    version — modification time and size — and device)."""
    resolved = Path(path).resolve()
    try:
        st = resolved.stat()
    except OSError:
        return GNNMatcher.load(resolved, device=device)  # raises the WeightsError naming the file
    return _cached(str(resolved), (st.st_mtime_ns, st.st_size), device)
