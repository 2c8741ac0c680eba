"""Tests for hfrl.agents.critics against hand-worked examples (TQC truncation, asymmetric Huber, TD3, n-step)."""

import numpy as np
import pytest
import torch

from hfrl.agents.critics import (actor_loss, huber, nstep_returns, quantile_huber_loss, smoothed_target_action,
                                 td3_loss, td3_target, tqc_target)


def test_tqc_target_pools_sorts_and_drops_top_d():
    # 2 samples, M = 3, d = 1 (worked by hand)
    z = torch.tensor([[[1.0, 4.0, 2.0], [-1.0, -3.0, 2.0]],  # critic 1
                      [[3.0, 0.0, 5.0], [7.0, 0.0, 0.0]]])  # critic 2
    y = tqc_target(z, torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.0]), top_drop=1)
    # sample 0: pooled sorted [0,1,2,3,4,5], drop 5 → 1 + 0.5·[0,1,2,3,4]; sample 1: terminal → r only
    torch.testing.assert_close(y, torch.tensor([[1.0, 1.5, 2.0, 2.5, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0]]))
    y2 = tqc_target(z, torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0]), top_drop=2)
    torch.testing.assert_close(y2, torch.tensor([[0.0, 1.0, 2.0, 3.0], [-3.0, -1.0, 0.0, 0.0]]))
    assert not y2.requires_grad
    with pytest.raises(ValueError, match="top_drop"):
        tqc_target(z, torch.zeros(2), torch.ones(2), top_drop=6)
    with pytest.raises(ValueError, match="next_quantiles"):
        tqc_target(z[0], torch.zeros(2), torch.ones(2))


def test_tqc_target_paper_sizes():
    z = torch.randn(2, 7, 25)
    y = tqc_target(z, torch.zeros(7), torch.ones(7), top_drop=5)
    assert y.shape == (7, 45)
    pooled = np.sort(z.permute(1, 0, 2).reshape(7, 50).numpy(), axis=1)[:, :45]
    np.testing.assert_allclose(y.numpy(), pooled)


def test_huber_pieces():
    d = torch.tensor([-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 3.0])
    torch.testing.assert_close(huber(d), torch.tensor([2.5, 0.5, 0.125, 0.0, 0.125, 0.5, 2.5]))
    torch.testing.assert_close(huber(torch.tensor([3.0]), kappa=2.0), torch.tensor([4.0]))


def test_quantile_huber_hand_example_and_gradient_sign():
    # M = 2 → τ̂ = (0.25, 0.75); pred [0, 1]; targets [0.5, 3]
    pred = torch.tensor([[0.0, 1.0]], requires_grad=True)
    target = torch.tensor([[0.5, 3.0]])
    loss = quantile_huber_loss(pred, target)
    # m=1: δ = (0.5, 3) ≥ 0 → 0.25·(0.125 + 2.5); m=2: δ = (−0.5, 2) → 0.25·0.125 + 0.75·1.5
    torch.testing.assert_close(loss, torch.tensor(0.65625 + 1.15625))
    loss.backward()
    torch.testing.assert_close(pred.grad, torch.tensor([[-0.375, -0.625]]))
    assert (pred.grad < 0).all()  # both quantiles lie (mostly) below the targets → move up
    torch.testing.assert_close(quantile_huber_loss(pred, target, reduction="mean"), torch.tensor(1.8125 / 4))


def test_quantile_huber_asymmetry_above_target():
    # a quantile above every target is pushed down with weight (1 − τ̂): gradient +(1 − τ̂)·Σ huber'
    pred = torch.tensor([[5.0, 5.0]], requires_grad=True)
    quantile_huber_loss(pred, torch.tensor([[0.0]])).backward()
    torch.testing.assert_close(pred.grad, torch.tensor([[0.75, 0.25]]))


def test_quantile_huber_two_critics_batch_mean():
    torch.manual_seed(0)
    p = torch.randn(2, 4, 3)
    t = torch.randn(4, 5)
    total = quantile_huber_loss(p, t)
    torch.testing.assert_close(total, quantile_huber_loss(p[0], t) + quantile_huber_loss(p[1], t))
    # batch mean: duplicating the batch leaves the loss unchanged
    torch.testing.assert_close(quantile_huber_loss(p[0], t),
                               quantile_huber_loss(torch.cat([p[0], p[0]]), torch.cat([t, t])))


def test_quantile_regression_minimiser_is_the_quantile():
    """Minimising the loss over M free quantiles recovers the empirical τ̂_m-quantiles of the targets."""
    torch.manual_seed(1)
    targets = torch.linspace(0, 100, 201)[None]  # wide spread: Huber region negligible
    q = torch.zeros(1, 4, requires_grad=True)
    opt = torch.optim.Adam([q], lr=1.0)
    for _ in range(600):
        opt.zero_grad()
        quantile_huber_loss(q, targets, reduction="mean").backward()
        opt.step()
    expected = torch.tensor([[12.5, 37.5, 62.5, 87.5]])  # τ̂ = 0.125, 0.375, 0.625, 0.875 of U[0, 100]
    assert (q.detach() - expected).abs().max() < 1.5


def test_quantile_huber_validation():
    with pytest.raises(ValueError, match="pred"):
        quantile_huber_loss(torch.zeros(3, 2), torch.zeros(4, 5))
    with pytest.raises(ValueError, match="reduction"):
        quantile_huber_loss(torch.zeros(4, 2), torch.zeros(4, 5), reduction="sum")


def test_td3_target_and_loss():
    nq = torch.tensor([[[1.0], [5.0]], [[2.0], [3.0]]])  # (2, B=2, 1)
    y = td3_target(nq, torch.tensor([1.0, -1.0]), torch.tensor([0.5, 1.0]))
    torch.testing.assert_close(y, torch.tensor([1.5, 2.0]))
    q = torch.tensor([[1.0, 2.0], [0.0, 4.0]], requires_grad=True)
    loss = td3_loss(q, y)
    torch.testing.assert_close(loss, torch.tensor(((0.5 ** 2 + 0.0) + (1.5 ** 2 + 2.0 ** 2)) / 2))
    loss.backward()
    torch.testing.assert_close(q.grad, torch.tensor([[-0.5, 0.0], [-1.5, 2.0]]))  # 2(q − y)/B


def test_actor_loss_uses_critic_one_only():
    q = torch.randn(2, 3, 4, requires_grad=True)
    loss = actor_loss(q)
    torch.testing.assert_close(loss, -q[0].mean())
    loss.backward()
    assert torch.all(q.grad[0] == -1.0 / 12) and torch.all(q.grad[1] == 0)
    torch.testing.assert_close(actor_loss(q[0]), -q[0].mean())


def test_nstep_returns():
    r = torch.ones(4, 3)
    term = torch.tensor([[0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 0]])
    trunc = torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0]])
    R, disc, n_eff = nstep_returns(r, term, 0.5, truncated=trunc)
    torch.testing.assert_close(R, torch.tensor([1.75, 1.5, 1.0, 1.5]))
    torch.testing.assert_close(disc, torch.tensor([0.125, 0.0, 0.0, 0.25]))  # truncation still bootstraps
    torch.testing.assert_close(n_eff, torch.tensor([3.0, 2.0, 1.0, 2.0]))
    R, disc, _ = nstep_returns(torch.tensor([[1.0, 2.0, 4.0]]), torch.zeros(1, 3), 0.9)
    torch.testing.assert_close(R, torch.tensor([1 + 0.9 * 2 + 0.81 * 4]))
    torch.testing.assert_close(disc, torch.tensor([0.729]))


def test_smoothed_target_action_bounds():
    g = torch.Generator().manual_seed(0)
    a = torch.full((1000, 8), 0.9)
    out = smoothed_target_action(a, 0.2, 0.5, generator=g)
    assert out.max() <= 1.0 and out.min() >= 0.4 - 1e-6
    assert (out - a).abs().max() <= 0.5 + 1e-6


def _dense_reference(pred, target, kappa=1.0):
    """Direct transcription of the paper's equation: (1/B) Σ_i Σ_m Σ_j |τ̂_m − 1[δ<0]| L_κ(δ)."""
    M = pred.shape[-1]
    tau = (torch.arange(M, dtype=pred.dtype) + 0.5) / M
    total = 0.0
    for c in range(pred.shape[0]):
        d = target[:, None, :] - pred[c][:, :, None]
        w = (tau[None, :, None] - (d < 0).to(pred.dtype)).abs()
        h = torch.where(d.abs() <= kappa, 0.5 * d ** 2, kappa * (d.abs() - 0.5 * kappa))
        total = total + (w * h).sum() / pred.shape[1]
    return total


@pytest.mark.parametrize("kappa", [1.0, 0.3])
def test_quantile_huber_matches_dense_reference_with_ties(kappa):
    torch.manual_seed(2)
    pred = (torch.randn(2, 9, 5, dtype=torch.float64) * 2).round(decimals=1)
    target = (torch.randn(9, 7, dtype=torch.float64) * 2).round(decimals=1)  # ties with pred and κ edges
    target[0, :3] = pred[0, 0, 0]
    target[1, 0] = pred[1, 1, 2] + kappa
    target[2, 0] = pred[0, 2, 1] - kappa
    target = target[:, torch.randperm(7)]  # unsorted input is allowed
    p1 = pred.clone().requires_grad_(True)
    p2 = pred.clone().requires_grad_(True)
    l1 = quantile_huber_loss(p1, target, kappa=kappa)
    l2 = _dense_reference(p2, target, kappa)
    torch.testing.assert_close(l1, l2, rtol=1e-12, atol=1e-12)
    l1.backward()
    l2.backward()
    torch.testing.assert_close(p1.grad, p2.grad, rtol=1e-12, atol=1e-12)
    # target_sorted=True (the trainer's TQC targets) skips the check and gives the same loss on sorted rows
    p3 = pred.clone().requires_grad_(True)
    l3 = quantile_huber_loss(p3, target.sort(1).values, kappa=kappa, target_sorted=True)
    torch.testing.assert_close(l3, l2, rtol=1e-12, atol=1e-12)
    l3.backward()
    torch.testing.assert_close(p3.grad, p2.grad, rtol=1e-12, atol=1e-12)


def test_quantile_huber_float32_large_offsets():
    torch.manual_seed(3)
    pred = (torch.randn(2, 64, 25) - 300.0)  # return-scale offsets: no cancellation error in float32
    target = torch.randn(64, 45) - 300.0
    dense = _dense_reference(pred.double(), target.double()).float()
    torch.testing.assert_close(quantile_huber_loss(pred, target), dense, rtol=1e-5, atol=1e-4)


def test_quantile_huber_float32_wide_targets():
    torch.manual_seed(4)
    pred = torch.randn(2, 64, 25) * 30 - 100
    target = torch.randn(64, 45) * 30 - 100  # spread 30 around −100
    ref = _dense_reference(pred.double(), target.double())
    torch.testing.assert_close(quantile_huber_loss(pred, target).double(), ref, rtol=1e-5, atol=1e-3)
    p = pred.clone().requires_grad_(True)
    quantile_huber_loss(p, target).backward()
    p2 = pred.double().requires_grad_(True)
    _dense_reference(p2, target.double()).backward()
    torch.testing.assert_close(p.grad.double(), p2.grad, rtol=1e-4, atol=1e-5)
