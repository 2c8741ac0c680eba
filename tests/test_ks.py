"""Physics checks of the KS solver (hfrl.physics.ks) against independent computations and known facts.

Reference values: ../shared/reference-facts.md (L = 22 attractor statistics, Lyapunov exponent,
linear growth rates, fourth-order ETDRK4 with forcing inside the stages).
"""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from hfrl.physics.env import periodic_gaussian_actuators
from hfrl.physics.etdrk4 import etdrk4_coefficients
from hfrl.physics.ks import KuramotoSivashinsky, leading_lyapunov_exponent, random_fields, random_spectral

L, N = 22.0, 64


def _forcing(x):
    G = periodic_gaussian_actuators(torch.as_tensor(x), L).numpy()
    return 0.2 * np.cos(4 * np.pi * x / L) + np.array([0.5, -0.3, 0.8, 0.0, 0.0, 0.1, -1.0, 0.2]) @ G


def _reference_solution(y0, f, T):
    """Independent numpy Fourier–Galerkin ODE (modes |n| < N/2, 3/2 de-aliasing, mean zero), DOP853."""
    n = np.arange(N // 2)
    k = 2 * np.pi * n / L
    M = 3 * N // 2
    spec = lambda y: np.fft.rfft(y)[: N // 2] / N  # noqa: E731
    fh = spec(f)

    def rhs(t, c):
        c = c[: N // 2] + 1j * c[N // 2:]
        cp = np.zeros(M // 2 + 1, complex)
        cp[: N // 2] = c
        u = np.fft.irfft(cp, n=M) * M
        w = np.fft.rfft(u * u)[: N // 2] / M
        d = (k**2 - k**4) * c - 0.5j * k * w + fh
        d[0] = 0.0
        return np.concatenate([d.real, d.imag])

    c0 = spec(y0)
    c0[0] = 0.0
    sol = solve_ivp(rhs, (0, T), np.concatenate([c0.real, c0.imag]), method="DOP853", rtol=1e-12, atol=1e-14)
    r = sol.y[:, -1]
    return r[: N // 2] + 1j * r[N // 2:]


@pytest.mark.parametrize("backend", ["matmul", "fft", "split"])
def test_fourth_order_convergence_with_forcing(backend):
    x = np.arange(N) * L / N
    y0 = np.cos(2 * np.pi * x / L) * (1 + np.sin(2 * np.pi * x / L)) + 0.5 * np.sin(6 * np.pi * x / L + 1)
    f = _forcing(x)  # has a non-zero mean (Gaussian actuators): the pinned mean must not feel it
    T = 0.5
    ref = _reference_solution(y0, f, T)
    errs = []
    hs = [0.05, 0.025, 0.0125, 0.00625]
    for h in hs:
        ks = KuramotoSivashinsky(L=L, N=N, dt=h, dtype=torch.float64, backend=backend)
        v = ks.step_spectral(ks.to_spectral(torch.tensor(y0)[None]), ks.forcing_to_spectral(torch.tensor(f)),
                             round(T / h), mean=0.0)[0].numpy()
        errs.append(np.abs(v[: N // 2] + 1j * v[N // 2:] - ref).max())
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    # ETDRK4 approaches 16 per halving from below on this stiff problem (13-15 measured); a first-order
    # forcing treatment gives 2, a second-order one 4.
    assert order > 3.6, (errs, ratios)
    assert ratios.min() > 11.0, ratios


def test_backends_agree_float64():
    k1 = KuramotoSivashinsky(dtype=torch.float64, backend="fft")
    k2 = KuramotoSivashinsky(dtype=torch.float64, backend="matmul")
    y0 = random_fields(k1, 5, generator=torch.Generator().manual_seed(1))
    f = 0.2 * torch.cos(4 * math.pi * k1.x / L)
    a, b = k1.step(y0, f, 200, mean=0.0), k2.step(y0, f, 200, mean=0.0)
    assert (a - b).abs().max() < 1e-11
    k3 = KuramotoSivashinsky(dtype=torch.float64, backend="split")  # the radix-2 split of the padded transforms
    for mean in (0.0, None, torch.linspace(-0.5, 0.5, 5, dtype=torch.float64)):
        a, c = k1.step(y0, f, 200, mean=mean), k3.step(y0, f, 200, mean=mean)
        assert (a - c).abs().max() < 1e-11


@pytest.mark.parametrize("backend", ["matmul", "split"])
def test_row_blocking_is_bit_for_bit_the_unblocked_solve(backend):
    """Cache blocking (``chunk_rows``) steps blocks of rows one after another; every op is row-wise, so float32
    results must be identical, not just close, to one solve of the whole batch (the committed runs' bits)."""
    whole = KuramotoSivashinsky(backend=backend, chunk_rows=None)
    blocked = KuramotoSivashinsky(backend=backend, chunk_rows=64)
    assert blocked._row_blocks(300) == [(0, 75), (75, 150), (150, 225), (225, 300)]  # 64 ≤ size < 128
    v = random_spectral(whole, 300, generator=torch.Generator().manual_seed(4))
    f = 0.1 * torch.randn(300, N, generator=torch.Generator().manual_seed(5))
    for mean in (0.0, None, torch.linspace(0, 1, 300)):
        assert torch.equal(whole.step_spectral(v, f, 12, mean=mean), blocked.step_spectral(v, f, 12, mean=mean))
    with pytest.raises(ValueError, match="chunk_rows"):
        KuramotoSivashinsky(chunk_rows=8)


def test_float32_tracks_float64():
    k64 = KuramotoSivashinsky(dtype=torch.float64)
    k32 = KuramotoSivashinsky(dtype=torch.float32)
    y0 = random_fields(k64, 8, generator=torch.Generator().manual_seed(2))
    a = k64.step(y0, None, 40, mean=0.0)  # 2 time units: chaos amplifies rounding only by ~e^0.1
    b = k32.step(y0.float(), None, 40, mean=0.0).double()
    assert (a - b).abs().max() / a.abs().max() < 1e-4


def test_mean_pinned_or_drifts_exactly():
    ks = KuramotoSivashinsky(dtype=torch.float64)
    x = ks.x
    f = 0.3 + 0.5 * torch.cos(2 * math.pi * x / L)  # forcing with mean 0.3
    y0 = random_fields(ks, 3, generator=torch.Generator().manual_seed(3))
    assert ks.step(y0, f, 50, mean=0.0).mean(-1).abs().max() < 1e-12
    pinned = ks.step(y0, f, 50, mean=torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)).mean(-1)
    assert torch.allclose(pinned, torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64), atol=1e-12)
    # Free mean: d⟨y⟩/dt = ⟨f⟩ exactly (the mean has L_0 = 0 and no nonlinear flux).
    free = ks.step(y0 - y0.mean(-1, keepdim=True), f, 50, mean=None).mean(-1)
    assert torch.allclose(free, torch.full((3,), 0.3 * 50 * ks.dt, dtype=torch.float64), atol=1e-12)


@pytest.mark.parametrize("n,unstable", [(1, True), (2, True), (3, True), (4, False)])
def test_linear_growth_rates(n, unstable):
    ks = KuramotoSivashinsky(dtype=torch.float64)
    k = 2 * math.pi * n / L
    eps, T = 1e-9, 10.0
    y0 = (eps * torch.cos(k * ks.x))[None]
    y = ks.step(y0, None, round(T / ks.dt), mean=0.0)
    amp = y.abs().max().item()
    rate = math.log(amp / eps) / T
    assert abs(rate - (k**2 - k**4)) < 1e-6
    assert (rate > 0) == unstable


def test_etdrk4_coefficients_match_direct_formula_where_it_is_accurate():
    Lk = np.array([-2.0, -5.0, -40.0, -300.0])  # |hL| >= 1 here, so the direct formula is well conditioned
    h = 0.5
    c = etdrk4_coefficients(Lk, h)
    z = h * Lk
    f1 = h * (-4 - z + np.exp(z) * (4 - 3 * z + z**2)) / z**3
    f2 = h * (2 + z + np.exp(z) * (z - 2)) / z**3
    f3 = h * (-4 - 3 * z - z**2 + np.exp(z) * (4 - z)) / z**3
    Q = h * (np.exp(z / 2) - 1) / z
    for ours, direct in ((c.f1, f1), (c.f2, f2), (c.f3, f3), (c.Q, Q)):
        np.testing.assert_allclose(ours.numpy(), direct, rtol=1e-12)
    # and the small-|hL| limits (f1, f2, f3 → h/6, Q → h/2) without cancellation
    c0 = etdrk4_coefficients(np.array([0.0, -1e-9]), h)
    np.testing.assert_allclose(c0.f1.numpy(), h / 6, rtol=1e-8)
    np.testing.assert_allclose(c0.Q.numpy(), h / 2, rtol=1e-8)


@pytest.mark.slow
def test_attractor_statistics_L22():
    ks = KuramotoSivashinsky(dtype=torch.float64)
    v = ks.to_spectral(random_fields(ks, 16, generator=torch.Generator().manual_seed(0)))
    v = ks.step_spectral(v, None, 2000, mean=0.0)  # 100 time units of transient
    e, mx = [], 0.0
    for _ in range(500):  # 500 time units × 16 trajectories
        v = ks.step_spectral(v, None, 20, mean=0.0)
        e.append(ks.energy(v))
        mx = max(mx, ks.to_physical(v).abs().max().item())
    mean_sq = torch.stack(e).mean().item()
    # reference-facts: 1.34–1.37 (±0.05). This solver and an independent numpy ETDRK4 both give ≈ 1.405.
    assert 1.29 <= mean_sq <= 1.42, mean_sq
    assert 2.6 < mx < 3.8, mx


@pytest.mark.slow
def test_leading_lyapunov_exponent():
    ks = KuramotoSivashinsky(dtype=torch.float64)
    y0 = random_fields(ks, 16, generator=torch.Generator().manual_seed(5))
    lam = leading_lyapunov_exponent(ks, y0, t_transient=50.0, t_total=400.0)
    assert 0.040 < lam.mean().item() < 0.056, lam  # reference ≈ 0.048


def test_kassam_trefethen_case_runs_stable():
    ks = KuramotoSivashinsky(L=32 * math.pi, N=128, dt=0.25, dtype=torch.float64)
    x = ks.x
    y0 = (torch.cos(x / 16) * (1 + torch.sin(x / 16)))[None]
    traj = ks.simulate(y0, 600, record_every=20)  # t = 150, their figure
    assert torch.isfinite(traj).all()
    assert traj.abs().max() < 4.0  # their solution stays within about ±3
    assert traj[-1].std() > 0.5  # and has developed chaotic cells rather than decayed


def test_bad_inputs():
    with pytest.raises(ValueError, match="N"):
        KuramotoSivashinsky(N=63)
    with pytest.raises(ValueError, match="dt"):
        KuramotoSivashinsky(dt=-0.1)
    with pytest.raises(ValueError, match="dtype"):
        KuramotoSivashinsky(dtype=torch.float16)
    with pytest.raises(ValueError, match="backend"):
        KuramotoSivashinsky(backend="cuda")
    ks = KuramotoSivashinsky()
    with pytest.raises(ValueError, match="last dimension"):
        ks.step(torch.zeros(2, 32))
