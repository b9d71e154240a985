"""The network's pieces on random inputs: Sinkhorn marginals (eq. 5.10), permutation
equivariance, the loss (eq. 5.11), mutual-best matching, and that a few steps lower the loss."""

from dataclasses import replace as dataclass_replace

import numpy as np
import pytest
import torch

from smallcrop_pipelines.association.gnn import (
    AttentionalAssociationNet,
    GNNConfig,
    NodeBatch,
    PairLabels,
    assignment_loss,
    log_sinkhorn,
    mutual_matches,
)

SMALL = GNNConfig(dim=32, heads=4, layers=4, visual_size=16, positional_size=32, sinkhorn_iters=100)


def random_nodes(n: int, seed: int, cfg: GNNConfig = SMALL, tag: bool = True) -> NodeBatch:
    g = torch.Generator().manual_seed(seed)
    flags = torch.zeros(1, n)
    if tag and n:
        flags[0, 0] = 1.0
    return NodeBatch(
        visual=torch.rand(1, n, 3, cfg.visual_size, cfg.visual_size, generator=g),
        positional=torch.randn(1, n, 4, cfg.positional_size, cfg.positional_size, generator=g),
        score=torch.rand(1, n, generator=g),
        tag=flags,
        centre=torch.randn(1, n, 4, generator=g),
        mask=torch.ones(1, n, dtype=torch.bool),
    )


@pytest.mark.parametrize("m,n", [(5, 7), (1, 1), (6, 2)])
def test_sinkhorn_marginals_hold_on_random_scores(m, n):
    torch.manual_seed(m * 10 + n)
    scores = torch.randn(3, m, n) * 3
    log_p = log_sinkhorn(scores, torch.tensor(0.7), iters=200)
    p = log_p.exp()
    rows, cols = p.sum(dim=2), p.sum(dim=1)
    expected_rows = torch.cat([torch.ones(m), torch.tensor([float(n)])])  # P̄ 1 = [1_M, N]
    expected_cols = torch.cat([torch.ones(n), torch.tensor([float(m)])])  # P̄ᵀ 1 = [1_N, M]
    assert torch.allclose(rows, expected_rows.expand_as(rows), atol=1e-3)
    assert torch.allclose(cols, expected_cols.expand_as(cols), atol=1e-3)


def test_sinkhorn_with_padding_equals_unpadded():
    torch.manual_seed(1)
    s = torch.randn(1, 4, 3)
    ref = log_sinkhorn(s, torch.tensor(1.0), iters=50)
    padded = torch.zeros(1, 6, 5)
    padded[0, :4, :3] = s[0]
    ma = torch.tensor([[True] * 4 + [False] * 2])
    mb = torch.tensor([[True] * 3 + [False] * 2])
    out = log_sinkhorn(padded, torch.tensor(1.0), iters=50, mask_a=ma, mask_b=mb)
    assert torch.allclose(out[0, :4, :3], ref[0, :4, :3], atol=1e-4)
    assert torch.allclose(out[0, :4, -1], ref[0, :4, -1], atol=1e-4)
    assert torch.allclose(out[0, -1, :3], ref[0, -1, :3], atol=1e-4)
    assert out[0, 4:6, :].exp().max() < 1e-6 and out[0, :, 3:5].exp().max() < 1e-6  # padding: no mass


@pytest.mark.parametrize("seed", range(4))
def test_numpy_sinkhorn_gives_the_torch_assignment(seed):
    """The inference form (numpy, float64) against torch's iterations, on scores of any spread
    (the trained network gives spreads over 1000 — too wide for iterating on exp(S)) with
    masked-out entries (a tag against a fruitlet) and padding."""
    g = torch.Generator().manual_seed(seed)
    m, n = 3 + seed, 7 - seed
    s = torch.randn(2, m, n, generator=g) * (1 + 8 * seed) ** 2
    s[0, 0, :] -= 1500.0  # a row far below the others
    s[torch.rand(2, m, n, generator=g) < 0.2] = -1.0e4
    ma, mb = torch.ones(2, m, dtype=torch.bool), torch.ones(2, n, dtype=torch.bool)
    ma[1, -1] = mb[1, -1] = False  # padding in the second pair
    z = torch.tensor(0.3 * seed - 0.5)
    ref = log_sinkhorn(s, z, 50, ma, mb)
    fast = log_sinkhorn(s, z, 50, ma, mb, in_numpy=True)
    assert fast.dtype == ref.dtype and fast.shape == ref.shape
    assert torch.allclose(fast.exp(), ref.exp(), atol=1e-5)
    # where the assignment is not negligible, the logs agree too
    big = ref.exp() > 1e-4
    assert torch.allclose(fast[big], ref[big], atol=1e-3)
    assert fast[1, m - 1, :].exp().max() < 1e-6  # padding: no mass
    assert not torch.isnan(fast).any()


def test_the_network_uses_numpy_sinkhorn_without_gradients_only():
    torch.manual_seed(3)
    model = AttentionalAssociationNet(SMALL).eval()
    a, b = random_nodes(5, 1), random_nodes(4, 2)
    with torch.no_grad():
        fast = model(a, b)
    slow = model(a, b)  # gradients on: the log domain
    assert slow.requires_grad and not fast.requires_grad
    assert torch.allclose(fast.exp(), slow.detach().exp(), atol=1e-5)


def test_permuting_input_nodes_permutes_the_assignment():
    torch.manual_seed(0)
    model = AttentionalAssociationNet(SMALL).eval()
    a, b = random_nodes(6, 1), random_nodes(5, 2)
    perm_a, perm_b = torch.tensor([3, 0, 5, 1, 4, 2]), torch.tensor([4, 2, 0, 3, 1])

    def permuted(x: NodeBatch, perm: torch.Tensor) -> NodeBatch:
        return NodeBatch(
            x.visual[:, perm],
            x.positional[:, perm],
            x.score[:, perm],
            x.tag[:, perm],
            x.centre[:, perm],
            x.mask,
        )

    with torch.no_grad():
        ref = model(a, b)[0]
        out = model(permuted(a, perm_a), permuted(b, perm_b))[0]
    assert torch.allclose(out[:-1, :-1], ref[:-1, :-1][perm_a][:, perm_b], atol=1e-4)
    assert torch.allclose(out[:-1, -1], ref[:-1, -1][perm_a], atol=1e-4)
    assert torch.allclose(out[-1, :-1], ref[-1, :-1][perm_b], atol=1e-4)


def test_against_an_empty_capture_every_fruitlet_goes_to_the_dustbin():
    model = AttentionalAssociationNet(SMALL).eval()
    a = random_nodes(5, 3)
    for b in (random_nodes(1, 4), random_nodes(0, 5, tag=False)):  # tag only; nothing at all
        with torch.no_grad():
            p = model(a, b)[0].exp()
        fruit = a.tag[0] < 0.5
        assert torch.allclose(p[:-1][fruit, -1], torch.ones(int(fruit.sum())), atol=1e-4)
        assert mutual_matches(p.log(), 0.0, rows=fruit) == []


def test_loss_is_eq_5_11_over_labelled_nodes_only():
    log_p = torch.log(torch.full((1, 4, 3), 0.5))
    log_p[0, 0, 0] = np.log(0.25)
    labels = [PairLabels(matches=((0, 0),), unmatched_a=(1,), unmatched_b=(1,))]
    loss = assignment_loss(log_p, labels)
    expected = -(np.log(0.25) + np.log(0.5) + np.log(0.5)) / 3
    assert float(loss) == pytest.approx(expected)
    assert float(assignment_loss(log_p, [PairLabels((), (), ())])) == 0.0


def test_mutual_best_with_threshold():
    p = torch.tensor([[0.8, 0.1, 0.1], [0.6, 0.3, 0.1], [0.05, 0.05, 0.9]])
    log_p = torch.log(p)
    assert mutual_matches(log_p, 0.2) == [(0, 0, pytest.approx(0.8))]  # row 1's best is taken by row 0
    assert mutual_matches(log_p, 0.9) == []


def test_a_few_steps_on_a_tiny_set_lower_the_loss():
    torch.manual_seed(0)
    model = AttentionalAssociationNet(SMALL)
    a = random_nodes(5, 10)
    # B = A's nodes shuffled, the last fruitlet of A missing: node k of B is node order[k] of A
    order = torch.tensor([0, 3, 1, 2])
    b = NodeBatch(
        a.visual[:, order],
        a.positional[:, order],
        a.score[:, order],
        a.tag[:, order],
        a.centre[:, order],
        torch.ones(1, 4, dtype=torch.bool),
    )
    labels = [PairLabels(matches=((1, 2), (2, 3), (3, 1)), unmatched_a=(4,), unmatched_b=())]
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = assignment_loss(model(a, b), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


def _with_centres(x: NodeBatch, centre: torch.Tensor) -> NodeBatch:
    return NodeBatch(x.visual, x.positional, x.score, x.tag, centre, x.mask)


def test_centre_prior_is_a_bounded_gaussian_kernel_of_valid_centres_and_zero_otherwise():
    model = AttentionalAssociationNet(SMALL).eval()
    with torch.no_grad():
        model.prior_bias.fill_(0.3)
    ca = torch.tensor([[[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0], [5.0, 5.0, 5.0, 0.0]]])
    cb = torch.tensor([[[0.0, 0.5, 0.0, 1.0], [9.0, 9.0, 9.0, 0.0]]])
    a = _with_centres(random_nodes(3, 1), ca)
    b = _with_centres(random_nodes(2, 2), cb)
    with torch.no_grad():
        prior = model.centre_prior_scores(a, b)[0]
    w = float(torch.nn.functional.softplus(model.prior_weight.detach()))
    gain = float(torch.nn.functional.softplus(model.prior_gain.detach()))
    assert prior[0, 0] == pytest.approx(0.3 + gain * np.exp(-w * 0.25), rel=1e-5)
    assert prior[1, 0] == pytest.approx(0.3 + gain * np.exp(-w * 1.25), rel=1e-5)
    assert 0.3 < float(prior[1, 0]) < float(prior[0, 0]) < 0.3 + gain  # bounded, nearer is higher
    # a node without a valid centre: no contribution, whatever its (meaningless) coordinates
    assert torch.all(prior[2] == 0) and torch.all(prior[:, 1] == 0)
    # ... and the invalid nodes' coordinates do not change the assignment
    moved_a = _with_centres(a, ca.clone().index_put_((torch.tensor([0]), torch.tensor([2])), torch.zeros(4)))
    moved_b = _with_centres(b, torch.tensor([[[0.0, 0.5, 0.0, 1.0], [-3.0, 2.0, 1.0, 0.0]]]))
    off = AttentionalAssociationNet(dataclass_replace(SMALL, centre_encoder=False)).eval()
    with torch.no_grad():
        assert torch.allclose(off(a, b), off(moved_a, moved_b), atol=1e-5)


def test_centre_prior_pulls_nearby_centres_together():
    """With everything else equal (the same node features on both sides), the prior alone decides."""
    cfg = dataclass_replace(SMALL, centre_encoder=False)
    model = AttentionalAssociationNet(cfg).eval()
    a = random_nodes(4, 7, cfg, tag=False)
    a = NodeBatch(
        a.visual[:, :1].expand_as(a.visual).clone(),
        a.positional[:, :1].expand_as(a.positional).clone(),
        torch.full_like(a.score, 0.8),
        a.tag,
        torch.tensor(
            [[[0.0, 0.0, 0.0, 1.0], [2.0, 0.0, 0.0, 1.0], [0.0, 2.0, 0.0, 1.0], [2.0, 2.0, 0.0, 1.0]]]
        ),
        a.mask,
    )
    order = torch.tensor([2, 0, 3, 1])
    b = _with_centres(a, a.centre[:, order] + 0.05)
    with torch.no_grad():
        log_p = model(a, b)[0]
    found = {(i, j) for i, j, _ in mutual_matches(log_p, 0.2)}
    assert found == {(int(order[j]), j) for j in range(4)}
    without = AttentionalAssociationNet(dataclass_replace(cfg, centre_prior=False)).eval()
    with torch.no_grad():
        flat = without(a, b)[0][:-1, :-1].exp()
    assert torch.allclose(flat, flat[0, 0].expand_as(flat), atol=1e-4)  # no geometry: no preference


def test_a_config_without_centre_prior_loads_with_the_prior_off(tmp_path):
    from smallcrop_pipelines.association.train import load_weights, save_weights

    old = SMALL.to_dict()
    del old["centre_prior"]
    assert GNNConfig.from_dict(old).centre_prior is False
    assert GNNConfig.from_dict(SMALL.to_dict()) == SMALL and SMALL.centre_prior
    model = AttentionalAssociationNet(GNNConfig.from_dict(old))
    assert not any("prior" in k for k in model.state_dict())
    # a weights file as written before the switch existed
    path = tmp_path / "old.pt"
    save_weights(path, model)
    payload = torch.load(path, weights_only=True)
    del payload["config"]["centre_prior"]
    torch.save(payload, path)
    loaded, _ = load_weights(path, check=False)
    assert loaded.config.centre_prior is False
    with pytest.raises(ValueError, match="unknown GNNConfig"):
        GNNConfig.from_dict({**old, "centre_priors": True})


def test_scaled_sinkhorn_is_the_log_domain_one_and_falls_back_to_it(monkeypatch):
    """The exp-domain scalings (inference) against the log-sum-exp iterations on scores that spread
    over thousands (a row and a column far below the rest, masked entries); a pair whose scalings
    leave float64's range is iterated in the log domain."""
    from smallcrop_pipelines.association import gnn

    rng = np.random.default_rng(5)
    C = rng.normal(size=(6, 8)) * 300.0
    C[0, :] -= 2500.0
    C[:, 2] -= 2500.0
    C[rng.random(C.shape) < 0.2] = -1.0e4
    C[-1, :] = C[:, -1] = 0.4  # the dustbins
    lm = np.log(np.r_[np.full(5, 1 / 12), 7 / 12])
    ln = np.log(np.r_[np.full(7, 1 / 12), 5 / 12])
    scaled = gnn._scaled_sinkhorn(C, lm, ln, 50)
    logs = gnn._log_domain_sinkhorn(C, lm, ln, 50)
    assert np.isfinite(scaled).all()
    assert np.allclose(np.exp(scaled), np.exp(logs), atol=1e-9)
    big = np.exp(logs) > 1e-6
    assert np.allclose(scaled[big], logs[big], atol=1e-6)

    calls = []
    monkeypatch.setattr(
        gnn, "_scaled_sinkhorn", lambda C, lm, ln, it: calls.append(1) or np.full_like(C, np.nan)
    )
    s = torch.randn(1, 3, 4, dtype=torch.float64)
    fallback = log_sinkhorn(s, torch.tensor(0.5), 50, in_numpy=True)
    assert calls and torch.allclose(fallback, log_sinkhorn(s, torch.tensor(0.5), 50), atol=1e-9)
