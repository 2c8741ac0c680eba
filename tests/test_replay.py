"""n-step replay (paper §2.4): hand-computed returns, no boundary crossing, γ^n_eff, finiteness, resume."""

import math

import pytest
import torch

from hfrl.training.replay import NStepReplay

G = 0.9


def _fill(buf, rewards, term, trunc):
    """One env; obs at step t is t, next_obs is 100 + t (so the bootstrap slot is identifiable)."""
    for t, (r, te, tr) in enumerate(zip(rewards, term, trunc)):
        buf.add(torch.full((1, 2), float(t)), torch.full((1, 1), float(t)), torch.tensor([r]),
                torch.full((1, 2), 100.0 + t), torch.tensor([te]), torch.tensor([tr]), torch.tensor([0.5]))


def _all_windows(buf):
    out = {}
    s = buf.sample(4000, torch.Generator().manual_seed(0))
    for i in range(4000):
        out[int(s["obs"][i, 0])] = (float(s["reward_n"][i]), float(s["discount"][i]), int(s["n_eff"][i]),
                                    float(s["next_obs"][i, 0]))
    return out


def test_nstep_hand_computation_with_termination_and_truncation():
    # steps:     0    1    2     3    4    5    6    7
    r =        [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    term =     [0,   0,   1,   0,   0,   0,   0,   0]   # step 2 terminates (instability)
    trunc =    [0,   0,   0,   0,   1,   0,   0,   0]   # step 4 is a time-limit end
    buf = NStepReplay(16, 1, obs_dim=2, act_dim=1, n_step=3, gamma=G)
    _fill(buf, r, [bool(x) for x in term], [bool(x) for x in trunc])
    w = _all_windows(buf)
    assert sorted(w) == [0, 1, 2, 3, 4, 5]  # only complete windows (6, 7 need future steps)
    exp = {
        0: (1 + G * 2 + G * G * 3, 0.0, 3, 102.0),  # ends with the termination: no bootstrap
        1: (2 + G * 3, 0.0, 2, 102.0),
        2: (3.0, 0.0, 1, 102.0),
        3: (4 + G * 5, G ** 2, 2, 104.0),  # truncation: bootstrap from the terminal obs with γ^2
        4: (5.0, G, 1, 104.0),
        5: (6 + G * 7 + G * G * 8, G ** 3, 3, 107.0),  # full window
    }
    for k, (R, d, n, nxt) in exp.items():
        assert w[k][0] == pytest.approx(R, rel=1e-6), k
        assert w[k][1] == pytest.approx(d, rel=1e-6), k
        assert w[k][2] == n and w[k][3] == nxt, k


def test_ring_wraparound_and_per_env_independence():
    buf = NStepReplay(5, 2, obs_dim=1, act_dim=1, n_step=2, gamma=G)
    for t in range(12):
        buf.add(torch.tensor([[t], [1000 + t]], dtype=torch.float32), torch.zeros(2, 1),
                torch.tensor([float(t), 10.0 * t]), torch.tensor([[t + 0.5], [1000 + t + 0.5]]),
                torch.tensor([False, t == 9]), torch.zeros(2, dtype=torch.bool), torch.tensor([1.0, 2.0]))
    assert len(buf) == 10 and buf.num_sampleable == 8
    s = buf.sample(2000, torch.Generator().manual_seed(1))
    o = s["obs"][:, 0]
    env1 = o >= 1000
    t = torch.where(env1, o - 1000, o)
    assert set(t.long().tolist()) == {7, 8, 9, 10}  # oldest kept 7..11, windows of 2 start at 7..10
    # env 0 never terminates: R = r_t + γ r_{t+1}
    assert torch.allclose(s["reward_n"][~env1], t[~env1] + G * (t[~env1] + 1))
    # env 1 terminates at t = 9: window starting at 8 stops there, no bootstrap; window at 9 is one step
    for tt, R, d in ((8, 80 + G * 90, 0.0), (9, 90.0, 0.0), (10, 100 + G * 110, G ** 2)):
        m = env1 & (t == tt)
        assert m.any()
        assert torch.allclose(s["reward_n"][m], torch.tensor(R)), tt
        assert torch.allclose(s["discount"][m], torch.tensor(d)), tt
    assert torch.all(s["mu"][env1] == 2.0) and torch.all(s["mu"][~env1] == 1.0)


def test_effective_gamma_power_matches_steps_used():
    buf = NStepReplay(8, 1, obs_dim=1, act_dim=1, n_step=3, gamma=G)
    _fill_one = [(1.0, False, False), (1.0, True, False), (1.0, False, False), (1.0, False, False)]
    for t, (r, te, tr) in enumerate(_fill_one):
        buf.add(torch.tensor([[float(t)]]), torch.zeros(1, 1), torch.tensor([r]), torch.tensor([[t + 0.5]]),
                torch.tensor([te]), torch.tensor([tr]), torch.zeros(1))
    s = buf.sample(500, torch.Generator().manual_seed(0))
    for i in range(500):
        n = int(s["n_eff"][i])
        assert math.isclose(float(s["reward_n"][i]), sum(G ** k for k in range(n)), rel_tol=1e-6)
    assert set(s["n_eff"].long().tolist()) == {1, 2}


def test_non_finite_values_are_refused_and_never_stored():
    buf = NStepReplay(4, 2, obs_dim=3, act_dim=1, n_step=1)
    obs = torch.zeros(2, 3)
    obs[1, 2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        buf.add(obs, torch.zeros(2, 1), torch.zeros(2), torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool),
                torch.zeros(2, dtype=torch.bool), torch.zeros(2))
    assert torch.isfinite(buf.obs).all()
    with pytest.raises(ValueError, match="reward"):
        buf.add(torch.zeros(2, 3), torch.zeros(2, 1), torch.zeros(3), torch.zeros(2, 3),
                torch.zeros(2, dtype=torch.bool), torch.zeros(2, dtype=torch.bool), torch.zeros(2))


def test_sample_before_enough_data_and_bad_args():
    buf = NStepReplay(4, 1, obs_dim=1, act_dim=1, n_step=3)
    with pytest.raises(ValueError, match="n_step"):
        buf.sample(2)
    with pytest.raises(ValueError, match="capacity_per_env"):
        NStepReplay(2, 1, n_step=3)
    with pytest.raises(ValueError, match="gamma"):
        NStepReplay(4, 1, gamma=1.5)


def test_state_dict_round_trip_gives_identical_samples():
    a = NStepReplay(6, 3, obs_dim=2, act_dim=1, n_step=3)
    g = torch.Generator().manual_seed(3)
    for t in range(9):
        a.add(torch.randn(3, 2, generator=g), torch.randn(3, 1, generator=g), torch.randn(3, generator=g),
              torch.randn(3, 2, generator=g), torch.rand(3, generator=g) < 0.2, torch.rand(3, generator=g) < 0.2,
              torch.randn(3, generator=g))
    b = NStepReplay(6, 3, obs_dim=2, act_dim=1, n_step=3)
    b.load_state_dict(a.state_dict())
    sa, sb = a.sample(64, torch.Generator().manual_seed(9)), b.sample(64, torch.Generator().manual_seed(9))
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_sample_with_given_envs_draws_exactly_those_envs():
    """Stratified sampling: ``envs`` fixes each sample's env; windows stay uniform within it."""
    E = 5
    buf = NStepReplay(16, E, obs_dim=2, act_dim=1, n_step=2, gamma=0.9)
    env_id = torch.arange(E, dtype=torch.float32)
    for t in range(10):  # obs[:, 0] = env index, obs[:, 1] = step; mu = env index / 10
        obs = torch.stack([env_id, torch.full((E,), float(t))], 1)
        buf.add(obs, torch.zeros(E, 1), torch.zeros(E), obs, torch.zeros(E, dtype=torch.bool),
                torch.zeros(E, dtype=torch.bool), env_id / 10)
    envs = torch.tensor([3, 3, 0, 4, 4, 4])
    s = buf.sample(6, torch.Generator().manual_seed(1), envs=envs)
    assert torch.equal(s["obs"][:, 0].long(), envs) and torch.allclose(s["mu"], envs / 10)
    steps = buf.sample(600, torch.Generator().manual_seed(2), envs=torch.full((600,), 2))["obs"][:, 1]
    assert set(steps.long().tolist()) == set(range(9))  # every complete 2-step window of env 2 is drawn
    with pytest.raises(ValueError, match="envs must be a torch.long tensor"):
        buf.sample(6, envs=envs.float())
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        buf.sample(4, envs=envs)
