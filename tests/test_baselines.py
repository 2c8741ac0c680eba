"""Baselines (hfrl.physics.baselines): LQR model vs the KS solver, DARE, closed-loop stability, feed-forward
reachability, and the controllers on the real nonlinear env."""

import math

import numpy as np
import pytest
import torch

from hfrl.experiments.evaluation import evaluate_policy
from hfrl.physics.baselines import LQR, RandomActions, Uncontrolled, linear_model, solve_dare, steady_feedforward
from hfrl.physics.env import MU_TRAIN, KSControlEnv


def _env(case, dtype=torch.float64, n=1, **kw):
    return KSControlEnv(num_envs=n, case=case, seed=0, dtype=dtype, **kw)


def test_case1_model_is_the_closed_form_diagonal_flow():
    env = _env(1)
    m = linear_model(env)
    nk, h = env.N // 2, env.dt_ctrl
    lam = torch.cat([env.ks.Lk_modes, env.ks.Lk_modes]).numpy()[m.active]
    assert np.allclose(m.A, np.diag(np.exp(lam * h)), rtol=1e-12, atol=1e-14)
    G = env.ks.to_spectral(env.actuators).numpy()[:, m.active].T
    assert np.allclose(m.B, ((np.exp(lam * h) - 1) / lam)[:, None] * G, rtol=1e-10, atol=1e-14)
    assert np.allclose(m.d0, 0.0) and np.abs(m.d1).max() > 0  # case 1: μ cos(4πx/L) is the only disturbance
    assert m.active.tolist() == [i for i in range(env.N) if i not in (0, nk)]


@pytest.mark.parametrize("mu", [0.0, 0.2])
def test_discrete_model_matches_solver_for_tiny_amplitude(mu):
    """Case 1, float64: one control interval of the nonlinear ETDRK4 solver from a tiny state with tiny action and
    forcing equals A x + B u + d (relative error = O(amplitude))."""
    env = _env(1)
    m = linear_model(env)
    g = torch.Generator().manual_seed(0)
    eps = 1e-8
    v = torch.zeros(3, env.N, dtype=torch.float64)
    v[:, torch.from_numpy(m.active)] = eps * torch.randn(3, len(m.active), generator=g, dtype=torch.float64)
    u = eps * torch.randn(3, 8, generator=g, dtype=torch.float64)
    mus = torch.full((3,), eps * mu, dtype=torch.float64)
    out = env.ks.step_spectral(v, env.forcing_spectral(mus, u), env.substeps, mean=0.0)[:, m.active].numpy()
    pred = v[:, m.active].numpy() @ m.A.T + u.numpy() @ m.B.T + (eps * mu) * m.d1[None]
    rel = np.linalg.norm(out - pred) / np.linalg.norm(out)
    assert rel < 1e-6, rel


@pytest.mark.parametrize("case", [2, 3])
def test_linearisation_about_reference(case):
    env = _env(case)
    m = linear_model(env)
    ks, a = env.ks, torch.from_numpy(m.active)
    v_ref = torch.from_numpy(m.v_ref)
    assert abs(m.v_ref[0] - env.mean) < 1e-15
    g = torch.Generator().manual_seed(1)
    x = torch.zeros(env.N, dtype=torch.float64)
    x[a] = torch.randn(len(a), generator=g, dtype=torch.float64)
    # 𝒩 is quadratic: the central difference is exact, for any step size.
    fd = ((ks.nonlinear(v_ref + x) - ks.nonlinear(v_ref - x)) / 2)[a].numpy()
    lam = torch.cat([ks.Lk_modes, ks.Lk_modes]).numpy()[m.active]
    assert np.allclose(m.M @ x[a].numpy(), lam * x[a].numpy() + fd, atol=1e-11)
    # Independent physical formula: −∂x(y_ref e) (Galerkin-projected), y_ref including the pinned mean.
    y_ref, e = ks.to_physical(v_ref), ks.to_physical(x)
    M2 = 4 * env.N  # fine grid: y_ref·e is resolved exactly
    coef = lambda w: torch.fft.rfft(w, norm="forward")  # noqa: E731
    up = lambda y: torch.fft.irfft(  # noqa: E731
        torch.nn.functional.pad(coef(y), (0, M2 // 2 + 1 - (env.N // 2 + 1))), n=M2, norm="forward")
    p = coef(up(y_ref) * up(e))[: env.N // 2]
    kk = 2 * math.pi * torch.arange(env.N // 2, dtype=torch.float64) / env.L
    dp = -1j * kk * p
    adv = torch.cat([dp.real, dp.imag])[a].numpy()
    assert np.allclose(fd, adv, atol=1e-11)
    # Exact flow: A x0 + B u + d_d against an eigendecomposition solution of x' = M x + B_c u + d.
    u = torch.randn(8, generator=g, dtype=torch.float64).numpy()
    w, V = np.linalg.eig(m.M)
    z0 = np.linalg.solve(V, x[a].numpy() + 0j)
    f = np.linalg.solve(V, m.Bc @ u + m.dc0 + 0.1 * m.dc1 + 0j)
    h = env.dt_ctrl
    phi = np.where(np.abs(w) > 1e-12, np.expm1(w * h) / np.where(w == 0, 1, w), h)
    exact = (V @ (np.exp(w * h) * z0 + phi * f)).real
    pred = m.A @ x[a].numpy() + m.B @ u + m.d0 + 0.1 * m.d1
    assert np.linalg.norm(pred - exact) / np.linalg.norm(exact) < 1e-9


@pytest.mark.parametrize("case", [1, 2, 3])
def test_dare_and_closed_loop(case):
    ctrl = LQR()
    d = ctrl.design(_env(case, dtype=torch.float32))
    A, B, Q, R, X = d.model.A, d.model.B, d.model.Q, d.model.R, d.X
    def residual(X):
        return np.abs(A.T @ X @ A - A.T @ X @ B @ np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A) + Q - X).max()

    assert residual(X) < 1e-11 * np.abs(X).max()
    assert np.allclose(X, X.T) and np.linalg.eigvalsh(X).min() > 0
    assert d.closed_loop_spectral_radius < 1.0
    # The open loop is unstable (modes n = 1, 2, 3 grow) — the gain is doing the work.
    assert np.abs(np.linalg.eigvals(A)).max() > 1.0
    scipy_linalg = pytest.importorskip("scipy.linalg")
    Xs = scipy_linalg.solve_discrete_are(A, B, Q, R)
    # scipy's generalised-Schur solver is *less* accurate here (A has entries down to e^{−1240}: its Riccati
    # residual is ~1e-6 relative, doubling's ~1e-16), so compare loosely and check who is closer.
    assert np.abs(X - Xs).max() < 1e-4 * np.abs(Xs).max()
    assert residual(X) <= residual(Xs) + 1e-12


def test_optimal_target_is_an_equilibrium_and_cheaper_than_feedforward():
    env = _env(2)
    d_opt, d_ff = LQR("optimal").design(env), LQR("feedforward").design(env)
    m = d_opt.model
    for mu in (0.0, 0.2):
        xs, us = d_opt.x_s0 + mu * d_opt.x_s1, d_opt.u_s0 + mu * d_opt.u_s1
        assert np.allclose(m.A @ xs + m.B @ us + m.d0 + mu * m.d1, xs, atol=1e-12)
        # cost of the feed-forward's equilibrium of the linear model, x = (I − A)⁻¹ (B u_ff + d)
        uf = d_ff.u_s0 + mu * d_ff.u_s1
        xf = np.linalg.solve(np.eye(len(xs)) - m.A, m.B @ uf + m.d0 + mu * m.d1)
        cost = lambda x, u: x @ m.Q @ x + u @ m.R @ u  # noqa: E731
        assert cost(xs, us) <= cost(xf, uf) + 1e-12


@pytest.mark.parametrize("case", [1, 2])
def test_discounted_lqr_is_the_limit_of_the_finite_horizon_recursion(case):
    """LQR(gamma) against an independent computation: the discounted finite-horizon Riccati recursion with the
    affine term, iterated backwards from V = 0 until it converges, gives the same gain K and affine term k(μ)
    (stage cost x'(Q/γ)x + u'Ru: the reward pairs u_k with x_{k+1}). Case 2 has a non-zero d0 (the
    reference's own imbalance) besides μ d1."""
    g, mu = 0.95, 0.1
    env = _env(case)
    d = LQR(gamma=g).design(env)
    m = d.model
    A, B, Q, R = m.A, m.B, m.Q / g, m.R
    dist = m.d0 + mu * m.d1
    P, p = np.zeros_like(A), np.zeros(A.shape[0])
    for _ in range(2000):
        S = R + g * B.T @ P @ B
        K = g * np.linalg.solve(S, B.T @ P @ A)
        k = -g * np.linalg.solve(S, B.T @ (P @ dist + p))
        Acl = A - B @ K
        P, p = Q + K.T @ R @ K + g * Acl.T @ P @ Acl, -K.T @ R @ k + g * Acl.T @ (P @ (B @ k + dist) + p)
    assert np.abs(K - d.K).max() < 1e-9 * np.abs(K).max()
    assert np.abs(k - (d.u_s0 + mu * d.u_s1)).max() < 1e-9 * np.abs(k).max()
    assert not np.allclose(d.K, LQR().design(env).K)  # the discount changes the gain


def test_discounted_lqr_fixed_point_approaches_the_steady_pair_as_gamma_goes_to_one():
    """The closed-loop fixed point of the discounted optimum costs more per step than the steady pair (which
    minimises the stage cost among equilibria) and moves towards it ∝ (1 − γ); γ = 1 is the default design."""
    env = _env(1)
    ref = LQR().design(env)
    m, mu = ref.model, 0.225
    us = ref.u_s0 + mu * ref.u_s1
    offsets = []
    for g in (0.99, 0.995):
        d = LQR(gamma=g).design(env)
        k = d.u_s0 + mu * d.u_s1
        x = np.linalg.solve(np.eye(len(m.A)) - m.A + m.B @ d.K, m.B @ k + m.d0 + mu * m.d1)
        u = k - d.K @ x
        xs = ref.x_s0 + mu * ref.x_s1
        assert x @ m.Q @ x + u @ m.R @ u > xs @ m.Q @ xs + us @ m.R @ us
        offsets.append(np.linalg.norm(u - us))
    assert 0.4 < offsets[1] / offsets[0] < 0.6
    one = LQR(gamma=1.0).design(env)
    assert np.array_equal(one.K, ref.K) and np.array_equal(one.u_s1, ref.u_s1)
    for bad in (0.0, 1.5, -0.1, True, "0.9"):
        with pytest.raises(ValueError, match="gamma"):
            LQR(gamma=bad)


def test_solve_dare_rejects_bad_shapes():
    with pytest.raises(ValueError, match="shapes"):
        solve_dare(np.eye(3), np.ones((2, 1)), np.eye(3), np.eye(1))


@pytest.mark.parametrize("case", [2, 3])
def test_default_reference_is_reachable_with_unsaturated_feedforward(case):
    env = _env(case, dtype=torch.float32)
    u, res = steady_feedforward(env, list(MU_TRAIN))
    assert u.shape == (19, 8) and res.shape == (19,)
    assert np.abs(u).max() < 1.0, np.abs(u).max()
    assert np.all(np.isfinite(res))
    u0, r0 = steady_feedforward(env, 0.0)
    assert u0.shape == (8,) and np.ndim(r0) == 0


def test_feedforward_case1_cancels_forcing_by_least_squares():
    env = _env(1)
    u0, r0 = steady_feedforward(env, 0.0)
    assert np.allclose(u0, 0) and r0 == 0
    u, r = steady_feedforward(env, 0.2)
    m = linear_model(env)
    # normal equations: the residual is orthogonal to the actuator span
    resid = m.Bc @ u + 0.2 * m.dc1
    assert np.abs(m.Bc.T @ resid).max() < 1e-12
    assert r < 0.2 * math.sqrt(env.L / 2)  # better than doing nothing (‖0.2 cos‖ = 0.2 √(L/2))
    with pytest.raises(ValueError, match="mu"):
        steady_feedforward(env, float("nan"))


def test_lqr_batched_law_uses_each_envs_mu():
    ctrl = LQR()
    env = KSControlEnv(num_envs=3, case=3, mu=[-0.2, 0.0, 0.2], seed=0)
    obs, _ = env.reset()
    same = obs[:1].expand(3, -1).contiguous()
    a = ctrl.policy_for(env)(same)
    for i, mu in enumerate([-0.2, 0.0, 0.2]):
        e1 = KSControlEnv(num_envs=1, case=3, mu=mu, seed=0)
        e1.reset()
        assert torch.allclose(ctrl.policy_for(e1)(same[:1]), a[i:i + 1], atol=1e-6)
    assert not torch.allclose(a[0], a[2])
    assert a.abs().max() <= 1.0 and a.dtype == env.ks.dtype
    assert len(ctrl._cache) == 1  # one design shared by all μ


def test_uncontrolled_and_random():
    env = KSControlEnv(num_envs=4, seed=0)
    obs, _ = env.reset()
    assert torch.equal(Uncontrolled().policy_for(env)(obs), torch.zeros(4, 8))
    p1, p2, p3 = RandomActions(3).policy_for(env), RandomActions(3).policy_for(env), RandomActions(4).policy_for(env)
    a1, a2, a3 = p1(obs), p2(obs), p3(obs)
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)
    assert a1.shape == (4, 8) and a1.abs().max() <= 1.0 and a1.min() < 0 < a1.max()
    assert not torch.equal(p1(obs), a1)  # a stream, not a constant
    with pytest.raises(ValueError, match="seed"):
        RandomActions("x")
    with pytest.raises(ValueError, match="target"):
        LQR(target="mpc")
    with pytest.raises(ValueError, match="r_scale"):
        LQR(r_scale=0.0)


def test_lqr_massively_beats_uncontrolled_on_the_nonlinear_env():
    """Measured (seed 12345, 250 steps): uncontrolled ≈ −15 (μ = 0) and ≈ −24 (μ = 0.225), LQR ≈ −0.25 and
    ≈ −0.6 per episode (ratio ≈ 0.02); cases 2–3 at μ = 0: uncontrolled ≈ −17, LQR ≈ −0.35. Asserted with a 5×
    slack: LQR return > 0.1 × uncontrolled return for every episode."""
    mus = [0.0, 0.225]
    ctrl = LQR()
    for case, mu_values in ((1, mus), (2, [0.0]), (3, [0.0])):
        kw = dict(case=case, mu_values=mu_values, episodes_per_mu=2, seed=12345)
        unc = evaluate_policy(Uncontrolled().policy_for, **kw)["returns"]
        lqr = evaluate_policy(ctrl.policy_for, **kw)
        assert lqr["terminated"] == 0
        assert (lqr["returns"] > 0.1 * unc).all(), (case, lqr["returns"], unc)
        if case == 1:
            assert (unc[0] < -8).all() and (unc[1] < -12).all()  # the chaotic flow really is being controlled
        assert (lqr["returns"] > -2.0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_lqr_on_cuda_matches_cpu():
    ctrl = LQR()
    e_cpu = KSControlEnv(num_envs=2, case=3, mu=0.1, seed=0)
    e_gpu = KSControlEnv(num_envs=2, case=3, mu=0.1, seed=0, device="cuda")
    obs, _ = e_cpu.reset()
    e_gpu.reset()
    a_gpu = ctrl.policy_for(e_gpu)(obs.cuda())
    assert a_gpu.device.type == "cuda"
    assert torch.allclose(a_gpu.cpu(), ctrl.policy_for(e_cpu)(obs), atol=1e-4)
