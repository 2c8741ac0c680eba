"""Welford normalisers (paper §2.4) against numpy, reward scaling without mean-centring, state round trip."""

import numpy as np
import pytest
import torch

from hfrl.training.normalizers import RewardScaler, RunningMeanStd


def test_welford_matches_numpy_over_random_batches():
    rng = np.random.default_rng(0)
    rms = RunningMeanStd((5,))
    chunks = []
    for n in (1, 7, 100, 3, 250):
        x = rng.normal(loc=rng.normal(size=5) * 3, scale=rng.uniform(0.1, 4, size=5), size=(n, 5))
        chunks.append(x)
        rms.update(torch.tensor(x, dtype=torch.float32))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(rms.mean.numpy(), allx.astype(np.float32).astype(np.float64).mean(0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rms.var.numpy(), allx.astype(np.float32).astype(np.float64).var(0), rtol=1e-9)
    assert float(rms.count) == len(allx)
    z = rms.normalize(torch.tensor(allx, dtype=torch.float64))
    np.testing.assert_allclose(z.mean(0).numpy(), 0, atol=1e-6)
    np.testing.assert_allclose(z.std(0, unbiased=False).numpy(), 1, rtol=1e-6)


def test_normalize_clips_and_rejects_bad_shape():
    rms = RunningMeanStd((2,), clip=3.0)
    rms.update(torch.tensor([[0.0, 0.0], [2.0, 2.0]]))
    assert torch.all(rms.normalize(torch.tensor([[100.0, -100.0]])).abs() == 3.0)
    with pytest.raises(ValueError, match="shape"):
        rms.update(torch.zeros(4, 3))


def test_reward_scaler_return_mode_matches_hand_computation_and_keeps_sign():
    gamma = 0.5
    sc = RewardScaler(2, gamma=gamma, mode="return")
    rewards = [torch.tensor([-1.0, -2.0]), torch.tensor([-1.0, -2.0]), torch.tensor([-3.0, -1.0])]
    dones = [torch.tensor([False, True]), torch.tensor([False, False]), torch.tensor([False, False])]
    G, seen = np.zeros(2), []
    for r, d in zip(rewards, dones):
        sc.update(r, d)
        G = gamma * G + r.numpy()
        seen.extend(G.tolist())
        G[d.numpy()] = 0.0
    expect = 1.0 / np.sqrt(np.var(seen) + 1e-8)
    assert float(sc.scale) == pytest.approx(expect, rel=1e-9)
    scaled = sc(torch.tensor([-0.5, 0.25]))
    assert scaled[0] < 0 < scaled[1]  # no mean-centring: signs preserved
    assert torch.allclose(scaled, torch.tensor([-0.5, 0.25]) * expect)


def test_reward_scaler_reward_and_none_modes_and_state():
    sc = RewardScaler(3, mode="reward")
    xs = [torch.tensor([-1.0, -2.0, -4.0]), torch.tensor([-0.5, -3.0, -1.0])]
    for x in xs:
        sc.update(x, torch.zeros(3, dtype=torch.bool))
    allx = torch.cat(xs).double().numpy()
    assert float(sc.scale) == pytest.approx(1 / np.sqrt(allx.var() + 1e-8))
    other = RewardScaler(3, mode="reward")
    other.load_state_dict(sc.state_dict())
    assert float(other.scale) == float(sc.scale)
    assert float(RewardScaler(3, mode="none").scale) == 1.0
    assert float(RewardScaler(3).scale) == 1.0  # before any data
    with pytest.raises(ValueError, match="mode"):
        RewardScaler(3, mode="centred")
