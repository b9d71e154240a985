"""The attentional graph neural network associator of thesis §5.2.4 (SuperGlue-style), in plain torch.

Nodes are the fruitlet detections and the cluster tag of a capture. Each node carries

* a visual descriptor ``d`` — an RGB crop of its box (with some context), ``3 × V × V``;
* a positional descriptor ``p`` — the box-cropped disparity, segmentation and x, y pixel
  locations, normalised, stacked and resized to ``4 × P × P`` (thesis: 4 × 64 × 64);
* its cluster score ``s`` and tag flag ``t`` (eq. 5.3);
* optionally (``centre_encoder``, an extension of the thesis in SuperGlue's keypoint-encoder
  style) its 3-D centre in the tag frame.

Node initialisation (eq. 5.2): ``x0 = [CNN_denc(d) + CNN_penc(p) (+ MLP_cenc(c)) ‖ s ‖ t]``.
``L`` residual message-passing layers alternate self- and cross-edges (eq. 5.4), with
multi-head scaled dot-product attention (eq. 5.5–5.6) and one MLP per layer; final linear
projections give the matching descriptors (eq. 5.7), inner products the score matrix (eq. 5.8;
tag–fruitlet entries are excluded: a tag never matches a fruitlet), optionally plus a pairwise
geometric prior (``centre_prior``, an extension of the thesis: a learnable, bounded Gaussian
kernel of the distance between the two nodes' tag-frame centres,
:meth:`AttentionalAssociationNet.centre_prior_scores`; attention over node features cannot
compute pairwise distances precisely, and they are what the Hungarian baseline matches on), a
learnable dustbin ``z`` augments it (eq. 5.9) and log-space Sinkhorn iterations solve the partial assignment with the
marginals of eq. 5.10. :func:`assignment_loss` is eq. 5.11 over the
labelled (cluster) fruitlets only; :func:`mutual_matches` extracts matches by mutual best with a
threshold.

Everything is batched: a batch holds ``B`` pairs padded to the largest node counts, with
boolean masks telling the real nodes; padded nodes take part in nothing (no attention, no mass
in the transport).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

#: Log-mass of padded rows and columns: exp of it is 0 in float32, and sums of it stay finite.
_NEG = -1.0e4
#: Initial ``w`` of the pairwise centre prior: softplus(8) ≈ 8 per squared 20 mm unit (σ ≈ 5 mm).
_PRIOR_WEIGHT_INIT = 8.0
#: Initial ``a`` of the pairwise centre prior: softplus(4) ≈ 4, the prior of two equal centres.
_PRIOR_GAIN_INIT = 4.0


@dataclass(frozen=True)
class GNNConfig:
    """Architecture and ablation switches (stored in the weights file).

    Attributes:
        dim: node feature size ``D`` (the encoders give ``D - 2``; score and tag flag make ``D``).
        heads: attention heads (``D`` must divide by it).
        layers: ``L`` message-passing layers, alternating self, cross, self, ...
        visual_size: side ``V`` of the visual crop.
        positional_size: side ``P`` of the positional descriptor.
        visual_context: the visual crop covers the box grown by this factor.
        sinkhorn_iters: ``T``, Sinkhorn iterations.
        use_score, use_tag_flag: ablations iv and iii of thesis Fig. 5.15 (False: the value is
            zeroed, the feature size stays).
        simple_positional: ablation ii: disparity and segmentation channels zeroed (x, y kept).
        centre_encoder: add an MLP encoding of the node's tag-frame 3-D centre (not in the thesis;
            on by default: without it the benchmark's matching score of earlier weights dropped from
            95.8 % to 87.2 % at the default setting and from 87.4 % to 62.1 % in the hard one).
        centre_prior: add to the score matrix (eq. 5.8) the pairwise geometric prior
            ``b + softplus(a) * exp(-softplus(w) * ||c_i - c_j||²)`` (learnable ``a``, ``w``, ``b``;
            ``c`` in units of :data:`~.features.CENTRE_UNIT_M`) for pairs whose two tag-frame
            centres are both valid, 0 otherwise (not in the thesis; see
            :meth:`AttentionalAssociationNet.centre_prior_scores`).
            Weights files written before this switch existed load with it off
            (:meth:`from_dict`).
    """

    dim: int = 64
    heads: int = 4
    layers: int = 6
    visual_size: int = 32
    positional_size: int = 64
    visual_context: float = 1.5
    sinkhorn_iters: int = 50
    use_score: bool = True
    use_tag_flag: bool = True
    simple_positional: bool = False
    centre_encoder: bool = True
    centre_prior: bool = True

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise ValueError(f"dim ({self.dim}) must be a multiple of heads ({self.heads})")
        if self.layers < 1 or self.sinkhorn_iters < 1:
            raise ValueError("layers and sinkhorn_iters must be at least 1")
        if self.visual_size % 8 or self.positional_size % 16:
            raise ValueError("visual_size must be a multiple of 8 and positional_size of 16")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GNNConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown GNNConfig fields {sorted(unknown)}")
        # files written before the pairwise prior existed have no such field: their networks had none
        return cls(**{"centre_prior": False, **data})


@dataclass
class NodeBatch:
    """One side (A or B) of a batch of pairs, padded to ``N`` nodes.

    Attributes:
        visual: (B, N, 3, V, V) float32 in [0, 1].
        positional: (B, N, 4, P, P) float32.
        score: (B, N) cluster score in [0, 1] (1 for the tag).
        tag: (B, N) 1.0 for the tag node, else 0.0.
        centre: (B, N, 4) tag-frame centre (scaled) and a validity flag.
        mask: (B, N) bool, True for real nodes.
    """

    visual: torch.Tensor
    positional: torch.Tensor
    score: torch.Tensor
    tag: torch.Tensor
    centre: torch.Tensor
    mask: torch.Tensor

    def to(self, device: torch.device | str) -> NodeBatch:
        return NodeBatch(*(getattr(self, f.name).to(device) for f in fields(self)))

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.mask.shape)  # type: ignore[return-value]


def _conv(cin: int, cout: int, stride: int, kernel: int = 3) -> nn.Sequential:
    """A convolution and ReLU; ``kernel == stride`` is a patchify layer (no overlap, no padding)."""
    padding = 0 if kernel == stride else kernel // 2
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding), nn.ReLU(inplace=True))


class VisualEncoder(nn.Module):
    """CNN_denc: 3 × V × V crop -> D - 2 features (trained from scratch; no pretrained backbone)."""

    def __init__(self, size: int, out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(_conv(3, 16, 2, kernel=2), _conv(16, 32, 2), _conv(32, 32, 2), nn.Flatten())
        self.head = nn.Linear(32 * (size // 8) ** 2, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.net(x))


class PositionalEncoder(nn.Module):
    """CNN_penc: 4 × P × P (disparity, segmentation, x, y) -> D - 2 features."""

    def __init__(self, size: int, out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(_conv(4, 16, 4, kernel=4), _conv(16, 32, 2), _conv(32, 32, 2), nn.Flatten())
        self.head = nn.Linear(32 * (size // 16) ** 2, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.net(x))


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(1, len(sizes)):
        layers.append(nn.Linear(sizes[k - 1], sizes[k]))
        if k < len(sizes) - 1:
            layers.append(nn.LayerNorm(sizes[k]))
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class AttentionalPropagation(nn.Module):
    """One layer of eq. 5.4: ``x <- x + MLP([x ‖ m])`` with ``m`` multi-head attention (eq. 5.5–5.6)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = _mlp([2 * dim, 2 * dim, dim])
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor, source: torch.Tensor, source_mask: torch.Tensor) -> torch.Tensor:
        """``x`` (B, N, D) attends to ``source`` (B, S, D) whose real nodes are ``source_mask`` (B, S).

        Written for few operator calls (a small graph's time is made of them): the projections of
        one source are one matrix product (``q``, ``k``, ``v`` for self-edges, ``k``, ``v`` for
        cross-edges), the attention is :func:`torch.nn.functional.scaled_dot_product_attention`
        with the padding as an additive ``_NEG`` bias, and the MLP is called op by op."""
        b, n, d = x.shape
        s = source.shape[1]
        h, dh = self.heads, d // self.heads
        linear = nn.functional.linear
        if source is x:
            weight = torch.cat([self.q.weight, self.k.weight, self.v.weight])
            bias = torch.cat([self.q.bias, self.k.bias, self.v.bias])
            q, k, v = linear(x, weight, bias).view(b, n, 3, h, dh).permute(2, 0, 3, 1, 4)
        else:
            q = self.q(x).view(b, n, h, dh).transpose(1, 2)
            weight = torch.cat([self.k.weight, self.v.weight])
            bias = torch.cat([self.k.bias, self.v.bias])
            k, v = linear(source, weight, bias).view(b, s, 2, h, dh).permute(2, 0, 3, 1, 4)
        padding = torch.zeros(b, 1, 1, s, dtype=x.dtype, device=x.device)
        padding = padding.masked_fill(~source_mask[:, None, None, :], _NEG)
        message = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=padding)  # (B, H, N, dh)
        message = message.transpose(1, 2).reshape(b, n, d)
        message = self.merge(message) * source_mask.any(dim=1).to(x.dtype)[:, None, None]
        first, norm, _, last = self.mlp
        y = linear(torch.cat([x, message], dim=-1), first.weight, first.bias)
        y = nn.functional.layer_norm(y, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
        return x + linear(torch.relu(y), last.weight, last.bias)


def log_sinkhorn(
    scores: torch.Tensor,
    dustbin: torch.Tensor,
    iters: int,
    mask_a: torch.Tensor | None = None,
    mask_b: torch.Tensor | None = None,
    *,
    in_numpy: bool = False,
) -> torch.Tensor:
    """Log of the partial assignment ``P̄`` (eq. 5.9–5.10) by log-space Sinkhorn iterations.

    Args:
        scores: (B, M, N) score matrix ``S``.
        dustbin: scalar tensor ``z``, the score of every dustbin entry.
        iters: ``T``.
        mask_a, mask_b: (B, M), (B, N) real rows and columns (default: all real).
        in_numpy: the same iterations in numpy, float64, without gradients (for inference:
            a small graph's time is made of operator calls, and numpy's cost a fraction of
            torch's on a matrix this small). The same ``log P̄`` to float rounding (tests).

    Returns:
        (B, M + 1, N + 1) ``log P̄``: over the real entries, rows sum to 1 and the dustbin row to
        the number of real columns ``N_b``; columns sum to 1 and the dustbin column to ``M_b``.
        Padded rows and columns get (numerically) zero mass.
    """
    b, m, n = scores.shape
    dev, dt = scores.device, scores.dtype
    if mask_a is None:
        mask_a = torch.ones(b, m, dtype=torch.bool, device=dev)
    if mask_b is None:
        mask_b = torch.ones(b, n, dtype=torch.bool, device=dev)
    z = dustbin.to(dt).expand(b, 1, 1)
    couplings = torch.cat(
        [torch.cat([scores, z.expand(b, m, 1)], dim=2), torch.cat([z.expand(b, 1, n), z], dim=2)], dim=1
    )
    ms = mask_a.sum(dim=1).to(dt)
    ns = mask_b.sum(dim=1).to(dt)
    norm = -torch.log((ms + ns).clamp(min=1.0))  # SuperGlue's normalisation: total mass 1
    neg = torch.full_like(ms, _NEG)

    def masses(mask: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        real = torch.where(mask, norm[:, None], torch.full_like(mask, _NEG, dtype=dt))
        bin_ = torch.where(other > 0, torch.log(other.clamp(min=1.0)) + norm, neg)
        return torch.cat([real, bin_[:, None]], dim=1)

    log_mu, log_nu = masses(mask_a, ns), masses(mask_b, ms)
    if in_numpy:
        return _numpy_sinkhorn(couplings, log_mu, log_nu, iters, norm).to(dt)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm[:, None, None]


def _numpy_sinkhorn(
    couplings: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, iters: int, norm: torch.Tensor
) -> torch.Tensor:
    """:func:`log_sinkhorn`'s iterations in numpy, float64, pair by pair (no gradients): on an
    (M + 1) × (N + 1) matrix numpy's calls cost a fraction of torch's.

    Each pair iterates on the scalings ``U = exp(u + r)``, ``V = exp(v)`` of the kernel
    ``K = exp(C - r)``, ``r`` each row's maximum (two matrix-vector products an iteration instead
    of two log-sum-exps; the same updates in exact arithmetic): every row of ``K`` then has a 1,
    and every column one too (the dustbin row is ``z`` throughout), so neither a row nor a column
    of the kernel vanishes however wide the scores spread. Should a scaling still leave float64's
    range (or a mass be 0 where its row is real), that pair is iterated in the log domain.
    """
    out = np.empty(tuple(couplings.shape), dtype=np.float64)
    for k, (C, lm, ln, z) in enumerate(
        zip(
            couplings.detach().double().cpu().numpy(),
            log_mu.detach().double().cpu().numpy(),
            log_nu.detach().double().cpu().numpy(),
            norm.detach().double().cpu().numpy(),
            strict=True,
        )
    ):
        logs = _scaled_sinkhorn(C, lm, ln, iters)
        if not np.isfinite(logs).all():
            logs = _log_domain_sinkhorn(C, lm, ln, iters)
        out[k] = logs - z
    return torch.from_numpy(out).to(device=couplings.device)


def _scaled_sinkhorn(C: np.ndarray, lm: np.ndarray, ln: np.ndarray, iters: int) -> np.ndarray:
    """``C + u + v`` of one pair by iterating on exp-domain scalings (:func:`_numpy_sinkhorn`);
    NaN where a scaling left float64's range."""
    r = C.max(axis=1)
    K = np.exp(C - r[:, None])
    mu, nu = np.exp(lm), np.exp(ln)
    Kt = np.ascontiguousarray(K.T)
    V = np.ones_like(nu)
    with np.errstate(all="ignore"):
        for _ in range(iters):
            U = mu / (K @ V)
            V = nu / (Kt @ U)
        # a vanished scaling where the mass is real (NaN compares False too); an infinite one
        # makes the result non-finite, which the caller checks
        if not ((U[mu > 0] > 0).all() and (V[nu > 0] > 0).all()):
            return np.full_like(C, np.nan)
        # a padded row or column (mass exp(-1e4) = 0) gets the log domain's "no mass", not -inf
        lu = np.maximum(np.log(U), _NEG) - r
        lv = np.maximum(np.log(V), _NEG)
    return C + lu[:, None] + lv[None, :]


def _log_domain_sinkhorn(C: np.ndarray, lm: np.ndarray, ln: np.ndarray, iters: int) -> np.ndarray:
    """``C + u + v`` of one pair by log-sum-exp iterations (the fallback of :func:`_numpy_sinkhorn`)."""
    u, v = np.zeros_like(lm), np.zeros_like(ln)
    for _ in range(iters):
        M = C + v[None, :]
        top = M.max(axis=1)
        u = lm - (top + np.log(np.exp(M - top[:, None]).sum(axis=1)))
        M = C + u[:, None]
        top = M.max(axis=0)
        v = ln - (top + np.log(np.exp(M - top[None, :]).sum(axis=0)))
    return C + u[:, None] + v[None, :]


def _real_nodes(t: torch.Tensor, padding: torch.Tensor | None) -> torch.Tensor:
    """The real nodes of a (B, N, ...) field as (R, ...), in row-major order: ``padding`` is the
    (B, N) mask of real nodes, or None where every node is real (then a view)."""
    return t.flatten(0, 1) if padding is None else t[padding]


class AttentionalAssociationNet(nn.Module):
    """The whole network of thesis Fig. 5.6: two captures' nodes -> ``log P̄``."""

    def __init__(self, config: GNNConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or GNNConfig()
        feat = cfg.dim - 2
        self.denc = VisualEncoder(cfg.visual_size, feat)
        self.penc = PositionalEncoder(cfg.positional_size, feat)
        self.cenc = _mlp([4, 32, feat]) if cfg.centre_encoder else None
        self.gnn = nn.ModuleList(AttentionalPropagation(cfg.dim, cfg.heads) for _ in range(cfg.layers))
        self.final_proj = nn.Linear(cfg.dim, cfg.dim)
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        if cfg.centre_prior:
            # at the start a kernel of σ = 5 mm (about the spread of true matches' centre distances
            # at the default setting) worth 4 score units for equal centres
            self.prior_gain = nn.Parameter(torch.tensor(_PRIOR_GAIN_INIT))
            self.prior_weight = nn.Parameter(torch.tensor(_PRIOR_WEIGHT_INIT))
            self.prior_bias = nn.Parameter(torch.tensor(0.0))

    def centre_prior_scores(self, a: NodeBatch, b: NodeBatch) -> torch.Tensor:
        """(B, M, N) pairwise geometric prior added to eq. 5.8 (``centre_prior``; not in the thesis).

        ``b + softplus(a) * exp(-softplus(w) * ||c_i - c_j||²)`` where both nodes' tag-frame
        centres are valid (their flag is set), 0 where either is unknown or padding: a node without
        a centre is matched on its features alone. Both captures' centres are in the tag frame, so a
        fruit that has not moved between the days gets the largest prior with its own earlier
        detection.

        The kernel is bounded (between ``b`` and ``b + softplus(a)``) on purpose: a few per cent of
        the true matches of the training set have centres more than 20 mm apart (a wrong disparity,
        a split or coarse mask, a fruit blown far), and the unbounded Gaussian log-kernel
        ``b - softplus(w) * ||c_i - c_j||²`` tried first gave those pairs scores the node features
        could not outweigh: its training loss stayed at 1.5–2.5 (MODEL_CARD.md).
        """
        ca, cb = a.centre, b.centre
        valid = (ca[:, :, None, 3] > 0.5) & (cb[:, None, :, 3] > 0.5)
        d2 = (ca[:, :, None, :3] - cb[:, None, :, :3]).square().sum(dim=-1)
        softplus = nn.functional.softplus
        prior = self.prior_bias + softplus(self.prior_gain) * torch.exp(-softplus(self.prior_weight) * d2)
        return torch.where(valid, prior, torch.zeros_like(prior))

    def encode(self, a: NodeBatch, b: NodeBatch, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial node features ``x0`` of eq. 5.2 for both sides as one batch, A's graphs first,
        padded to ``k`` nodes: (2B, k, D) (padded nodes are zeros), and its (2B, k) mask.

        The encoders see every real node of both sides in one call each (a node's features do not
        depend on its graph); padding is never built for the crops."""
        cfg = self.config
        nb_, m, n = a.mask.shape[0], a.mask.shape[1], b.mask.shape[1]
        mask = torch.zeros(2 * nb_, k, dtype=torch.bool, device=a.mask.device)
        mask[:nb_, :m], mask[nb_:, :n] = a.mask, b.mask
        out = torch.zeros(2 * nb_, k, cfg.dim, device=a.mask.device, dtype=a.visual.dtype)
        if not bool(mask.any()):
            return out, mask

        pad_a = None if bool(a.mask.all()) else a.mask
        pad_b = None if bool(b.mask.all()) else b.mask

        def real(name: str) -> torch.Tensor:
            return torch.cat([_real_nodes(getattr(a, name), pad_a), _real_nodes(getattr(b, name), pad_b)])

        positional = real("positional")
        if cfg.simple_positional:
            positional = torch.cat([torch.zeros_like(positional[:, :2]), positional[:, 2:]], dim=1)
        feat = self.denc(real("visual")) + self.penc(positional)
        if self.cenc is not None:
            feat = feat + self.cenc(real("centre"))
        score, tag = real("score"), real("tag")
        score = score if cfg.use_score else torch.zeros_like(score)
        tag = tag if cfg.use_tag_flag else torch.zeros_like(tag)
        out[mask] = torch.cat([feat, score[:, None], tag[:, None]], dim=1)
        return out, mask

    def forward(self, a: NodeBatch, b: NodeBatch) -> torch.Tensor:
        """``log P̄`` (B, M + 1, N + 1) of each pair of the batch (eq. 5.4–5.10)."""
        # both sides run as one batch of 2B graphs padded to the larger node count: the same
        # arithmetic as side by side, half the operator calls (what a small graph's time is made of)
        nb_, m, n = a.mask.shape[0], a.mask.shape[1], b.mask.shape[1]
        x, mask = self.encode(a, b, max(m, n))
        swap_mask = torch.cat([mask[nb_:], mask[:nb_]])
        for i, layer in enumerate(self.gnn):
            if i % 2 == 0:  # self-edges
                x = layer(x, x, mask)
            else:  # cross-edges (both sides updated from the previous features)
                x = layer(x, torch.cat([x[nb_:], x[:nb_]]), swap_mask)
        f = self.final_proj(x)
        fa, fb = f[:nb_, :m], f[nb_:, :n]
        scores = fa @ fb.transpose(1, 2) / self.config.dim**0.5
        if self.config.centre_prior:
            scores = scores + self.centre_prior_scores(a, b)
        # a tag never matches a fruitlet: those entries get no mass (only the dustbins are left
        # to a capture's fruitlets when the other capture has none)
        scores = scores.masked_fill((a.tag[:, :, None] > 0.5) != (b.tag[:, None, :] > 0.5), _NEG)
        # without gradients (inference) the same iterations in numpy: a third of the time
        in_numpy = not torch.is_grad_enabled()
        return log_sinkhorn(
            scores, self.dustbin, self.config.sinkhorn_iters, a.mask, b.mask, in_numpy=in_numpy
        )


@dataclass(frozen=True)
class PairLabels:
    """Truth of one pair, over the labelled (cluster) fruitlet nodes only (eq. 5.11).

    Attributes:
        matches: (i, j) node indices matched in truth.
        unmatched_a: nodes of A whose fruit is not among B's nodes (``I``).
        unmatched_b: nodes of B whose fruit is not among A's nodes (``J``).
    """

    matches: tuple[tuple[int, int], ...]
    unmatched_a: tuple[int, ...]
    unmatched_b: tuple[int, ...]

    @property
    def n_terms(self) -> int:
        return len(self.matches) + len(self.unmatched_a) + len(self.unmatched_b)


def assignment_loss(log_p: torch.Tensor, labels: list[PairLabels]) -> torch.Tensor:
    """Eq. 5.11, the partial-assignment negative log-likelihood, averaged over each pair's terms
    and then over the pairs that have any (nodes without a label contribute nothing).

    Args:
        log_p: (B, M + 1, N + 1) from :class:`AttentionalAssociationNet`; the dustbins are the
            last row and column (padding lies between the real nodes and the dustbins).
        labels: one :class:`PairLabels` per pair.
    """
    bins_a, bins_b = log_p.shape[1] - 1, log_p.shape[2] - 1
    total = log_p.new_zeros(())
    counted = 0
    for k, lab in enumerate(labels):
        if lab.n_terms == 0:
            continue
        rows = [i for i, _ in lab.matches] + list(lab.unmatched_a) + [bins_a] * len(lab.unmatched_b)
        cols = [j for _, j in lab.matches] + [bins_b] * len(lab.unmatched_a) + list(lab.unmatched_b)
        r = torch.as_tensor(rows, device=log_p.device)
        c = torch.as_tensor(cols, device=log_p.device)
        total = total - log_p[k, r, c].mean()
        counted += 1
    return total / max(counted, 1)


def mutual_matches(
    log_p: torch.Tensor, threshold: float, rows: torch.Tensor | None = None, cols: torch.Tensor | None = None
) -> list[tuple[int, int, float]]:
    """Matches of one pair by mutual best with a threshold.

    Args:
        log_p: (M + 1, N + 1) ``log P̄`` of one pair (no padding).
        threshold: a mutual best pair is kept when its ``P`` is above this.
        rows, cols: (M,), (N,) bool: which nodes may be matched (e.g. fruitlets, not the tag);
            the best partner is searched among those only.

    Returns:
        ``(i, j, P_ij)`` for the kept pairs, by row.
    """
    p = log_p[:-1, :-1].exp()
    m, n = p.shape
    if m == 0 or n == 0:
        return []
    if rows is not None:
        p = p * rows.to(p.dtype)[:, None]
    if cols is not None:
        p = p * cols.to(p.dtype)[None, :]
    best_j = p.argmax(dim=1)
    best_i = p.argmax(dim=0)
    out = []
    for i in range(m):
        j = int(best_j[i])
        value = float(p[i, j])
        if int(best_i[j]) == i and value > threshold:
            out.append((i, j, value))
    return out


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
