"""Training of the association network: augmentation, batching, the loop, curves, weights files.

:func:`train` fits an :class:`~.gnn.AttentionalAssociationNet` on pairs of
:class:`~.dataset.CaptureRecord` (two captures of one tag on different days) with the loss of
eq. 5.11 and the augmentation of thesis §5.3.1.3 (:class:`TrainConfig`): the same horizontal
flip for both captures of a pair, every box shifted and scaled (aspect ratio not kept), nodes
dropped at random and cluster scores jittered. Everything random comes from ``seed``, so the same
records and configuration give the same weights on the same machine and torch build.

Weights files (:func:`save_weights`, :func:`load_weights`) are ``torch.save`` dictionaries of
plain tensors, numbers and strings — readable with ``torch.load(..., weights_only=True)`` — with
a sha256 checksum beside them (``<file>.sha256``) that loading checks.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from smallcrop_pipelines.association.dataset import CaptureRecord, truth_partners
from smallcrop_pipelines.association.features import Augment, NodeArrays
from smallcrop_pipelines.association.gnn import (
    AttentionalAssociationNet,
    GNNConfig,
    NodeBatch,
    PairLabels,
    assignment_loss,
    count_parameters,
    mutual_matches,
)

WEIGHTS_FORMAT = "smallcrop-association-gnn/1"


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and augmentation settings (stored in the weights file).

    Attributes:
        steps, batch_size, lr, weight_decay, grad_clip: the AdamW optimisation (cosine decay of
            the learning rate to 5 % after ``warmup`` steps of linear warm-up).
        seed: seeds torch and the augmentation.
        augment: False for the "no augmentation" ablation (then no flip, jitter or drop).
        p_flip: probability of the horizontal flip of a pair.
        box_shift_std, box_scale_std: box centre shift (fraction of the box size) and log-scale
            std, per axis.
        max_node_drop: each capture drops each fruitlet node with a probability drawn from
            [0, max_node_drop].
        score_jitter_std: std of the cluster-score jitter.
        p_self_pair: share of pairs made of one capture and itself (independently augmented).
        eval_every: steps between evaluations on the validation pairs.
        eval_threshold: match threshold of the recorded validation metrics.
    """

    steps: int = 1500
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    warmup: int = 50
    seed: int = 0
    augment: bool = True
    p_flip: float = 0.5
    box_shift_std: float = 0.08
    box_scale_std: float = 0.1
    max_node_drop: float = 0.25
    score_jitter_std: float = 0.1
    p_self_pair: float = 0.05
    eval_every: int = 100
    eval_threshold: float = 0.5

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def resolve_device(device: str) -> torch.device:
    """``"auto"``: CUDA when available, else CPU; otherwise the named device."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


# --------------------------------------------------------------------------- samples and batches


@dataclass
class PairSample:
    """One training or validation pair as node arrays, with its labels and truth."""

    a: NodeArrays
    b: NodeArrays
    labels: PairLabels
    fruit_a: np.ndarray  # per node (-1 for the tag)
    fruit_b: np.ndarray
    target_a: np.ndarray  # per node
    target_b: np.ndarray


def _node_truth(rec: CaptureRecord, nodes: NodeArrays) -> tuple[np.ndarray, np.ndarray]:
    det = nodes.detection
    fruit = np.full(len(det), -1, dtype=np.int64)
    target = np.zeros(len(det), dtype=bool)
    real = det >= 0
    fruit[real] = rec.fruit_id[det[real]]
    target[real] = rec.target[det[real]]
    return fruit, target


def _augment_for(rec: CaptureRecord, cfg: TrainConfig, rng: np.random.Generator, flip: bool) -> Augment:
    n = len(rec.scores)
    jitter = np.column_stack(
        [rng.normal(0, cfg.box_shift_std, (n, 2)), rng.normal(0, cfg.box_scale_std, (n, 2))]
    ).reshape(n, 4)
    return Augment(flip=flip, box_jitter=jitter, score_jitter=rng.normal(0, cfg.score_jitter_std, n))


def _dropped(nodes: NodeArrays, cfg: TrainConfig, rng: np.random.Generator) -> NodeArrays:
    p = rng.uniform(0.0, cfg.max_node_drop)
    keep = (nodes.detection < 0) | (rng.random(len(nodes)) >= p)
    return nodes.subset(keep)


def make_sample(
    rec_a: CaptureRecord,
    rec_b: CaptureRecord,
    gnn: GNNConfig,
    cfg: TrainConfig,
    rng: np.random.Generator | None,
) -> PairSample:
    """A pair's nodes and labels; augmented when ``rng`` is given and ``cfg.augment``."""
    if rng is not None and cfg.augment:
        flip = bool(rng.random() < cfg.p_flip)
        na = _dropped(rec_a.nodes(gnn, _augment_for(rec_a, cfg, rng, flip)), cfg, rng)
        nb = _dropped(rec_b.nodes(gnn, _augment_for(rec_b, cfg, rng, flip)), cfg, rng)
    else:
        na, nb = rec_a.nodes(gnn), rec_b.nodes(gnn)
    fa, ta = _node_truth(rec_a, na)
    fb, tb = _node_truth(rec_b, nb)
    matches, ua, ub = truth_partners(fa, ta, fb, tb)
    return PairSample(na, nb, PairLabels(tuple(matches), tuple(ua), tuple(ub)), fa, fb, ta, tb)


def collate(nodes: Sequence[NodeArrays], device: torch.device | str = "cpu") -> NodeBatch:
    """Pad the nodes of ``B`` captures into one :class:`~.gnn.NodeBatch`."""
    b = len(nodes)
    n = max([len(x) for x in nodes] + [1])
    v = nodes[0].visual.shape[-1]
    p = nodes[0].positional.shape[-1]
    visual = np.zeros((b, n, 3, v, v), np.float32)
    positional = np.zeros((b, n, 4, p, p), np.float32)
    score = np.zeros((b, n), np.float32)
    tag = np.zeros((b, n), np.float32)
    centre = np.zeros((b, n, 4), np.float32)
    mask = np.zeros((b, n), bool)
    for k, x in enumerate(nodes):
        m = len(x)
        visual[k, :m], positional[k, :m] = x.visual, x.positional
        score[k, :m], tag[k, :m], centre[k, :m] = x.score, x.tag, x.centre
        mask[k, :m] = True
    return NodeBatch(*(torch.from_numpy(a) for a in (visual, positional, score, tag, centre, mask))).to(
        device
    )


# --------------------------------------------------------------------------- metrics


@dataclass
class MatchCounts:
    """Counts behind precision, recall and the matching score (thesis §5.3.3).

    Only target-cluster fruitlets are labelled (as in the thesis): precision is over the predicted
    pairs that involve one, recall over the true matches between two of them.
    ``correct_nodes / target_nodes`` per pair is the matching score: a target-cluster fruitlet of
    either capture is correctly associated when its predicted partner is its true one (none
    when its fruit is not in the other capture); the score of a set is the mean over pairs.
    """

    predicted: int = 0
    predicted_correct: int = 0
    true_matches: int = 0
    found: int = 0
    ms_sum: float = 0.0
    pairs: int = 0

    def add(self, other: MatchCounts) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    @property
    def precision(self) -> float:
        return self.predicted_correct / self.predicted if self.predicted else float("nan")

    @property
    def recall(self) -> float:
        return self.found / self.true_matches if self.true_matches else float("nan")

    @property
    def matching_score(self) -> float:
        return self.ms_sum / self.pairs if self.pairs else float("nan")


def pair_counts(
    predicted: Sequence[tuple[int, int]],
    fruit_a: np.ndarray,
    target_a: np.ndarray,
    fruit_b: np.ndarray,
    target_b: np.ndarray,
) -> MatchCounts:
    """Counts of one pair. ``predicted`` pairs index the truth arrays (detections or nodes)."""
    matches, ua, ub = truth_partners(fruit_a, target_a, fruit_b, target_b)
    truth = set(matches)
    pred = {(int(i), int(j)) for i, j in predicted}
    pa = {i: j for i, j in pred}
    pb = {j: i for i, j in pred}
    scored = [(i, j) for i, j in pred if target_a[i] or target_b[j]]
    correct = sum(1 for i, j in scored if fruit_a[i] == fruit_b[j])
    ok_nodes = 0
    for i, j in matches:
        ok_nodes += (pa.get(i) == j) + (pb.get(j) == i)
    ok_nodes += sum(1 for i in ua if i not in pa) + sum(1 for j in ub if j not in pb)
    n_nodes = 2 * len(matches) + len(ua) + len(ub)
    return MatchCounts(
        predicted=len(scored),
        predicted_correct=correct,
        true_matches=len(truth),
        found=len(truth & pred),
        ms_sum=ok_nodes / n_nodes if n_nodes else 0.0,
        pairs=1 if n_nodes else 0,
    )


def sample_matches(log_p: torch.Tensor, s: PairSample, threshold: float) -> list[tuple[int, int]]:
    """Node pairs predicted for one sample of a (padded) batch: mutual best fruitlet pairs above
    ``threshold`` with at least one in-cluster detection (the gnn matcher's default rule)."""
    m, n = len(s.a), len(s.b)
    lp = torch.full((m + 1, n + 1), float(log_p[-1, -1]), dtype=log_p.dtype, device=log_p.device)
    lp[:m, :n] = log_p[:m, :n]
    rows = torch.as_tensor(s.a.detection >= 0, device=log_p.device)
    cols = torch.as_tensor(s.b.detection >= 0, device=log_p.device)
    return [
        (i, j)
        for i, j, _ in mutual_matches(lp, threshold, rows, cols)
        if s.a.in_cluster[i] or s.b.in_cluster[j]
    ]


# --------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    model: AttentionalAssociationNet
    curves: dict[str, list[float]]
    final: dict[str, float]
    seconds: float


def evaluate(
    model: AttentionalAssociationNet,
    samples: Sequence[PairSample],
    device: torch.device,
    threshold: float,
    batch_size: int = 32,
) -> dict[str, float]:
    """Loss, precision, recall and matching score of fixed (unaugmented) samples."""
    model.eval()
    counts = MatchCounts()
    losses = []
    with torch.no_grad():
        for k in range(0, len(samples), batch_size):
            chunk = samples[k : k + batch_size]
            a = collate([s.a for s in chunk], device)
            b = collate([s.b for s in chunk], device)
            log_p = model(a, b)
            losses.append(float(assignment_loss(log_p, [s.labels for s in chunk])) * len(chunk))
            for q, s in enumerate(chunk):
                pred = sample_matches(log_p[q], s, threshold)
                counts.add(pair_counts(pred, s.fruit_a, s.target_a, s.fruit_b, s.target_b))
    model.train()
    return {
        "loss": sum(losses) / max(len(samples), 1),
        "precision": counts.precision,
        "recall": counts.recall,
        "matching_score": counts.matching_score,
    }


def train(
    records: Sequence[CaptureRecord],
    pairs: Sequence[tuple[int, int]],
    gnn: GNNConfig,
    cfg: TrainConfig,
    *,
    val_records: Sequence[CaptureRecord] = (),
    val_pairs: Sequence[tuple[int, int]] = (),
    device: str = "auto",
    threads: int | None = 1,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train a network from scratch on ``pairs`` of ``records``.

    Args:
        threads: torch CPU threads during training (None: leave torch's setting). One thread is
            the fastest on a small, shared machine: the tensors are tiny and extra threads
            mostly wait for each other.

    Returns:
        The model (in eval mode, on the CPU), the curves (``step``, ``train_loss`` — the mean of
        the batches since the last evaluation — and the validation ``val_*`` metrics at every
        ``eval_every`` steps), the final validation metrics and the wall time.
    """
    if not pairs:
        raise ValueError("no training pairs")
    dev = resolve_device(device)
    saved_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _train(records, pairs, gnn, cfg, val_records, val_pairs, dev, log)
    finally:
        torch.set_num_threads(saved_threads)


def _train(records, pairs, gnn, cfg, val_records, val_pairs, dev, log) -> TrainResult:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 11])
    model = AttentionalAssociationNet(gnn).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def lr_at(step: int) -> float:
        if step < cfg.warmup:
            return (step + 1) / cfg.warmup
        t = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    val = [make_sample(val_records[a], val_records[b], gnn, cfg, None) for a, b in val_pairs]
    curves: dict[str, list[float]] = {
        k: [] for k in ("step", "train_loss", "val_loss", "val_precision", "val_recall", "val_matching_score")
    }
    start = time.perf_counter()
    running: list[float] = []
    model.train()
    for step in range(1, cfg.steps + 1):
        idx = rng.integers(0, len(pairs), cfg.batch_size)
        samples = []
        for k in idx:
            a, b = pairs[int(k)]
            if cfg.augment and rng.random() < cfg.p_self_pair:
                b = a
            samples.append(make_sample(records[a], records[b], gnn, cfg, rng))
        A = collate([s.a for s in samples], dev)
        B = collate([s.b for s in samples], dev)
        log_p = model(A, B)
        loss = assignment_loss(log_p, [s.labels for s in samples])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        running.append(float(loss.detach()))
        if step % cfg.eval_every == 0 or step == cfg.steps:
            curves["step"].append(step)
            curves["train_loss"].append(float(np.mean(running)))
            running = []
            metrics = evaluate(model, val, dev, cfg.eval_threshold) if val else {}
            for key in ("loss", "precision", "recall", "matching_score"):
                curves[f"val_{key}"].append(float(metrics.get(key, float("nan"))))
            if log is not None:
                text = ", ".join(f"{k} {v:.4f}" for k, v in metrics.items())
                log(
                    f"step {step}/{cfg.steps}: train loss {curves['train_loss'][-1]:.4f}; val {text} "
                    f"({time.perf_counter() - start:.0f} s)"
                )
    seconds = time.perf_counter() - start
    model = model.cpu().eval()
    final = {k[4:]: v[-1] for k, v in curves.items() if k.startswith("val_") and v}
    return TrainResult(model, curves, final, seconds)


# --------------------------------------------------------------------------- weights files


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def checksum_path(path: str | Path) -> Path:
    return Path(f"{path}.sha256")


def save_weights(
    path: str | Path, model: AttentionalAssociationNet, info: dict[str, Any] | None = None
) -> str:
    """Write a weights file and its ``.sha256`` beside it; returns the checksum.

    The file holds ``format``, ``config`` (the :class:`~.gnn.GNNConfig`), ``state_dict`` and
    ``info`` (JSON-able training facts: data, seeds, metrics).
    """
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": WEIGHTS_FORMAT,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
        "info_json": json.dumps(info or {}, sort_keys=True),
        "parameters": count_parameters(model),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    digest = file_sha256(path)
    checksum_path(path).write_text(f"{digest}  {path.name}\n", encoding="utf-8")
    return digest


class WeightsError(ValueError):
    """A weights file that is missing, altered (checksum) or not an association network."""


def load_weights(
    path: str | Path, device: str = "cpu", *, check: bool = True
) -> tuple[AttentionalAssociationNet, dict[str, Any]]:
    """Load a weights file written by :func:`save_weights` (``torch.load(weights_only=True)``).

    Raises:
        WeightsError: the file or its checksum is missing, the checksum differs, or the format
            is not this network's.
    """
    import json

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: association weights not found")
    if check:
        side = checksum_path(path)
        if not side.is_file():
            raise WeightsError(f"{side}: checksum file missing (refusing unchecked weights)")
        expected = side.read_text(encoding="utf-8").split()[0].strip().lower()
        actual = file_sha256(path)
        if actual != expected:
            raise WeightsError(f"{path}: sha256 {actual} differs from {side} ({expected})")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: not a {WEIGHTS_FORMAT} file")
    model = AttentionalAssociationNet(GNNConfig.from_dict(dict(payload["config"])))
    model.load_state_dict(payload["state_dict"])
    model.eval().to(resolve_device(device))
    return model, json.loads(payload.get("info_json") or "{}")
