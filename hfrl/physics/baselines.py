"""Classical baselines for the forced-KS control task (paper §2.1 eqs. for the controlled KS PDE, the
admissible set |u_i| ≤ 1 and the reward r_k; §2.5 evaluation protocol).

Every baseline has the same interface as a trained policy::

    policy = controller.policy_for(env)   # env: hfrl.physics.env.KSControlEnv (reads env.mu, env.reference, env.case …)
    actions = policy(obs)                 # obs (B, N) physical fields → actions (B, 8) on env.device

* :class:`Uncontrolled` — u = 0.
* :class:`RandomActions` — u ~ U(−1, 1)^8, from a seeded generator on the env's device (reproducible).
* :class:`LQR` — a model-based linear-quadratic regulator built from the project's own operators.

LQR derivation
==============
State. The solver state is the real spectral layout v = [a_0 … a_{N/2−1}, b_0 … b_{N/2−1}]
(:mod:`hfrl.physics.ks`). a_0 (the mean) is pinned by the env (0 in cases 1–2, ``ref_mean`` in case 3) and b_0 ≡ 0, so
the regulated state is the n = N − 2 "active" coordinates x = v_act − v_ref,act (e = y − y_ref in spectral form).

Continuous model. In the layout the controlled PDE (paper §2.1) reads

    v_t = Λ v + 𝒩(v) + μ ĉ + Ĝᵀ u,     Λ = diag(k² − k⁴),  𝒩(v) = −½∂_x(y²) (3/2-rule de-aliased),

with ĉ the coefficients of cos(4πx/L) and Ĝ (8 × N) those of the Gaussian actuators. Writing v = v_ref + x and
keeping first order in x,

    x_t = M x + B_c u + d(μ),   M = Λ + J,   J = ∂𝒩/∂v |_{v_ref}  (= −∂_x(y_ref ·) in physical space),
                                d(μ) = Λ v_ref + 𝒩(v_ref) + μ ĉ          (restricted to the active rows).

J is taken *from the solver's own* de-aliased nonlinear term: 𝒩 is quadratic, so the central difference
(𝒩(v_ref + e_j) − 𝒩(v_ref − e_j))/2 is its exact Jacobian column. Case 1 (y_ref = 0): J = 0 and M = Λ is
diagonal; the forcing μ cos(4πx/L) enters as the constant disturbance d = μ ĉ. Cases 2–3: J is the advection by
y_ref (case 3: y_ref contains the pinned mean, so J includes the mean advection −ȳ ∂_x), and d also contains the
reference's own steady imbalance Λ v_ref + 𝒩(v_ref), i.e. −(y_ref y_ref,x + y_ref,xx + y_ref,xxxx).
**μ enters only through d**, so A, B and the gain K below do not depend on μ; only the steady target does
(affinely), which makes per-env μ free at act time.

Discrete model over one control interval Δt_ctrl = substeps·dt (the action is held constant, zero-order hold):
the exact flow of the linear ODE, by Van Loan's block exponential (torch.linalg.matrix_exp, float64),

    exp([[M, B_c, d], [0, 0, 0], [0, 0, 0]] Δt) = [[A, B, d_d], [0, I, 0], [0, 0, 1]],
    A = e^{MΔt},  B = ∫₀^{Δt} e^{Ms} ds B_c,  d_d = ∫₀^{Δt} e^{Ms} ds d.

(Case 1 is diagonal: A = e^{ΛΔt}, B = (e^{ΛΔt} − 1)/Λ · Ĝᵀ, which is also what ETDRK4 gives for a linear ODE with
constant forcing, f1 + 4 f2 + f3 = (e^{hΛ} − 1)/Λ.)

Cost (matches the reward, paper §2.1): r_k = −(1/(2T_max)) (Δx Σ_j e_j² + α Δx Σ_i u_i²). By Parseval on the
truncated grid, Δx Σ_j y_j² = L·(a_0² + 2 Σ_{n≥1} (a_n² + b_n²)), so the stage cost is x'Qx + u'Ru with
Q = 2L·I (active coordinates; the pinned mean carries no error) and R = αΔx·I_8. (The reward pairs u_k with
x_{k+1}; over an infinite horizon this is the same problem up to the initial term.)

Gain. The discrete algebraic Riccati equation X = A'XA − A'XB(R + B'XB)⁻¹B'XA + Q is solved in numpy by the
structured doubling algorithm (Chu, Fan & Lin 2005; quadratically convergent, no scipy needed), and
K = (R + B'XB)⁻¹ B'XA.

Steady target / feed-forward. With the constant disturbance d_d the optimal infinite-horizon (average-cost)
controller is u = u_s − K(x − x_s), where (x_s, u_s) minimise the stage cost among equilibria of the discrete
model, x_s = A x_s + B u_s + d_d (a small equality-constrained least squares, solved by its KKT system) —
``target="optimal"`` (the default). ``target="feedforward"`` instead uses x_s = 0 and the least-squares
feed-forward of :func:`steady_feedforward`: u_ss = argmin ‖Σ_i u_i g_i + d‖_{L²} — in case 1 the actuator
combination that best cancels μ cos(4πx/L), in cases 2–3 the one that best holds y_ref, i.e.
Σ u_i g_i ≈ y_ref y_ref,x + y_ref,xx + y_ref,xxxx − μ cos(4πx/L) (eight Gaussians cannot produce that field exactly;
the L² residual is reported). Both targets are affine in μ and are evaluated per env from env.mu.

Discount (``gamma`` < 1). The RL policies maximise the *discounted* return Σ_k γ^k r_k, whose optimum is not
the average-cost law above: its gain solves the DARE of (√γ A, √γ B) and its affine term is not the steady
pair. Since r_k pairs u_k with x_{k+1}, Σ_k γ^k r_k is, up to the constant initial term, the standard discounted
problem with stage cost x'(Q/γ)x + u'Ru. For V(x) = x'Xx + 2p'x + c the Bellman equation gives
u = −Kx + k with K = γ(R + γB'XB)⁻¹B'XA and, per disturbance d, the linear system

    (I − γA')p − γA'XB k = γA'X d,     γB'p + (R + γB'XB) k = −γB'X d,

solved for d0 and d1 (k is affine in μ). ``LQR(gamma=0.99)`` is therefore the exact optimum of the objective
our critics learn, for the linear model: how far its closed-loop fixed point lies from the steady pair tells
whether the discount alone could explain a trained policy's steady-state offset (it moves the steady action
by ≈ 7·10⁻⁴ at μ = 0.225, 40–70 × less than the trained policies' offsets; README).

Saturation. The linear law is clipped to the admissible set [−1, 1]^8 (paper §2.1); the env clips too.

It is a linearisation about y_ref: from a chaotic initial state the saturated law relies on the (slow, growth
rates ≤ 0.22) linear instability being dominated by the actuators once the nonlinear transient decays; the tests
measure that on the real nonlinear env. In case 3 at |μ| ≳ 0.2 the optimal target itself asks for |u_s| > 1
(≈ 1.23 at μ = 0.225) and is saturated; the least-squares feed-forward stays below 1 (max ≈ 0.96 over
|μ| ≤ 0.25).

Measured (hfrl.experiments.evaluation.final_test, seed TEST_SEED, 5 episodes per μ, 250 steps; case 1):
uncontrolled −15.3 (μ = 0) … −25.5 (μ = −0.25); LQR −0.22 … −0.62 — far better than the paper's trained policies'
test returns ([−2.8, −0.9], reference-facts). Cases 2 / 3 at μ = 0: uncontrolled −15.8 / −17.2, LQR −0.28 / −0.35.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from hfrl.physics.ks import KuramotoSivashinsky

Policy = Callable[[torch.Tensor], torch.Tensor]

__all__ = ["Uncontrolled", "RandomActions", "LQR", "LQRDesign", "linear_model", "solve_dare",
           "steady_feedforward", "BASELINES"]


def _n_act(env) -> int:
    return int(env.actuators.shape[0])


class Uncontrolled:
    """u = 0 (the uncontrolled forced KS flow)."""

    name = "uncontrolled"

    def policy_for(self, env) -> Policy:
        n, dev, dt = _n_act(env), env.device, env.ks.dtype

        def policy(obs: torch.Tensor) -> torch.Tensor:
            return torch.zeros(obs.shape[0], n, dtype=dt, device=dev)

        return policy


class RandomActions:
    """u ~ U(−1, 1)^8 i.i.d. per step and env; each ``policy_for`` call restarts the seeded stream, so every
    evaluation of this baseline sees the same action sequence."""

    name = "random"

    def __init__(self, seed: int = 0):
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.seed = int(seed)

    def policy_for(self, env) -> Policy:
        n, dev, dt = _n_act(env), env.device, env.ks.dtype
        gen = torch.Generator(device=dev)
        gen.manual_seed(self.seed)

        def policy(obs: torch.Tensor) -> torch.Tensor:
            return torch.rand(obs.shape[0], n, generator=gen, device=dev, dtype=dt) * 2.0 - 1.0

        return policy


# ---------------------------------------------------------------------------------------------- linear model
@dataclass(frozen=True)
class LinearModel:
    """Linearised KS model about the env's reference, in the active spectral coordinates (float64 numpy).

    x_{k+1} = A x_k + B u_k + d0 + μ d1,  continuous generator M, B_c, disturbance dc0 + μ dc1.
    """

    active: np.ndarray  # indices of the active coordinates in the (N,) layout
    v_ref: np.ndarray  # (N,) reference in the layout (mean included)
    M: np.ndarray
    Bc: np.ndarray
    dc0: np.ndarray
    dc1: np.ndarray
    A: np.ndarray
    B: np.ndarray
    d0: np.ndarray
    d1: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    dt_ctrl: float
    weight: float  # Parseval weight: Δx Σ y² = weight · Σ x² over active coordinates (= 2L)


def _ks64(env) -> KuramotoSivashinsky:
    return KuramotoSivashinsky(L=env.L, N=env.N, dt=env.ks.dt, dtype=torch.float64, device="cpu", backend="fft")


def linear_model(env) -> LinearModel:
    """Build the discrete linear model of the module docstring from ``env``'s own operators (float64)."""
    ks = _ks64(env)
    N, nk = env.N, env.N // 2
    active = np.array([i for i in range(N) if i not in (0, nk)])
    f64 = dict(dtype=torch.float64, device="cpu")
    v_ref = ks.to_spectral(env.reference.to(**f64))
    v_ref[0] = float(env.mean)  # the pinned k = 0 value (case 3: ref_mean)
    G = ks.to_spectral(env.actuators.to(**f64))  # (n_act, N)
    c = ks.to_spectral(env.mu_profile.to(**f64))  # (N,)
    lam = torch.cat([ks.Lk_modes, ks.Lk_modes]).to(torch.float64)
    # Exact Jacobian of the quadratic, de-aliased 𝒩 at v_ref by central differences of unit steps.
    E = torch.eye(N, dtype=torch.float64)
    J = ((ks.nonlinear(v_ref + E) - ks.nonlinear(v_ref - E)) / 2.0).T  # column j = ∂𝒩/∂v_j
    M_full = torch.diag(lam) + J
    d_full = lam * v_ref + ks.nonlinear(v_ref[None])[0]
    a = torch.from_numpy(active)
    M = M_full[a][:, a]
    Bc = G[:, a].T.contiguous()
    dc0, dc1 = d_full[a], c[a]
    n, m = len(active), Bc.shape[1]
    h = float(env.dt_ctrl)
    big = torch.zeros(n + m + 2, n + m + 2, dtype=torch.float64)
    big[:n, :n] = M
    big[:n, n:n + m] = Bc
    big[:n, n + m] = dc0
    big[:n, n + m + 1] = dc1
    Phi = torch.linalg.matrix_exp(big * h)
    A, B, d0, d1 = Phi[:n, :n], Phi[:n, n:n + m], Phi[:n, n + m], Phi[:n, n + m + 1]
    weight = 2.0 * env.L
    np_ = lambda t: t.numpy().copy()  # noqa: E731
    return LinearModel(active=active, v_ref=np_(v_ref), M=np_(M), Bc=np_(Bc), dc0=np_(dc0), dc1=np_(dc1),
                       A=np_(A), B=np_(B), d0=np_(d0), d1=np_(d1), Q=weight * np.eye(n),
                       R=env.alpha * env.dx * np.eye(m), dt_ctrl=h, weight=weight)


def solve_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-13,
               max_iter: int = 100) -> np.ndarray:
    """Stabilising solution X of X = A'XA − A'XB(R + B'XB)⁻¹B'XA + Q by the structured doubling algorithm
    (numpy only). Raises ``RuntimeError`` if it does not converge (e.g. (A, B) not stabilisable)."""
    A, B, Q, R = (np.asarray(z, dtype=np.float64) for z in (A, B, Q, R))
    n = A.shape[0]
    if A.shape != (n, n) or B.shape[0] != n or Q.shape != (n, n) or R.shape != (B.shape[1],) * 2:
        raise ValueError(f"solve_dare: inconsistent shapes A {A.shape}, B {B.shape}, Q {Q.shape}, R {R.shape}")
    Ak, Gk, Hk = A.copy(), B @ np.linalg.solve(R, B.T), Q.copy()
    Gk, Hk = 0.5 * (Gk + Gk.T), 0.5 * (Hk + Hk.T)
    I = np.eye(n)
    for _ in range(max_iter):
        W = I + Gk @ Hk
        WA = np.linalg.solve(W, Ak)  # W⁻¹A
        WG = np.linalg.solve(W, Gk)  # W⁻¹G
        H_new = Hk + Ak.T @ Hk @ WA
        Gk = Gk + Ak @ WG @ Ak.T
        Ak = Ak @ WA
        Gk, H_new = 0.5 * (Gk + Gk.T), 0.5 * (H_new + H_new.T)
        delta = np.abs(H_new - Hk).max() / max(1.0, np.abs(H_new).max())
        Hk = H_new
        if delta < tol:
            return Hk
    raise RuntimeError(f"solve_dare: structured doubling did not converge in {max_iter} iterations")


@dataclass(frozen=True)
class LQRDesign:
    """Everything the LQR law needs for one env configuration (float64 numpy)."""

    model: LinearModel
    X: np.ndarray  # DARE solution
    K: np.ndarray  # (m, n) gain, u = u_s − K (x − x_s)
    x_s0: np.ndarray
    x_s1: np.ndarray  # steady target x_s(μ) = x_s0 + μ x_s1
    u_s0: np.ndarray
    u_s1: np.ndarray  # u_s(μ) = u_s0 + μ u_s1
    target: str

    @property
    def closed_loop_spectral_radius(self) -> float:
        m = self.model
        return float(np.abs(np.linalg.eigvals(m.A - m.B @ self.K)).max())


def _feedforward_affine(model: LinearModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares u minimising ‖B_c u + d(μ)‖ in the physical L² norm (Parseval: a uniform weight on the
    active coordinates, so ordinary least squares); returns the pseudo-inverse P with u(μ) = −P (dc0 + μ dc1)."""
    P = np.linalg.pinv(model.Bc)
    return P, -P @ model.dc0, -P @ model.dc1


def _optimal_target_affine(model: LinearModel):
    """min x'Qx + u'Ru s.t. (A − I)x + Bu + d = 0, via the KKT system, for d = d0 and d = d1 (linearity)."""
    n, m = model.B.shape
    C = np.hstack([model.A - np.eye(n), model.B])
    H = np.zeros((n + m, n + m))
    H[:n, :n], H[n:, n:] = 2 * model.Q, 2 * model.R
    KKT = np.block([[H, C.T], [C, np.zeros((n, n))]])
    rhs = np.zeros((2 * n + m, 2))
    rhs[n + m:, 0], rhs[n + m:, 1] = -model.d0, -model.d1
    sol = np.linalg.solve(KKT, rhs)
    return sol[:n, 0], sol[:n, 1], sol[n:n + m, 0], sol[n:n + m, 1]


def _env_key(env) -> tuple:
    return (env.case, env.N, env.L, float(env.ks.dt), float(env.dt_ctrl), float(env.alpha), float(env.mean),
            tuple(np.round(env.reference.detach().cpu().double().numpy(), 12)),
            tuple(np.round(env.actuators.detach().cpu().double().numpy().ravel(), 12)),
            tuple(np.round(env.mu_profile.detach().cpu().double().numpy(), 12)))


def steady_feedforward(env, mu):
    """Least-squares steady feed-forward that holds env's reference under forcing μ (module docstring):

        u_ss = argmin_u ‖Σ_i u_i g_i − (y_ref y_ref,x + y_ref,xx + y_ref,xxxx − μ cos(4πx/L))‖_{L²}

    (mean excluded — the k = 0 mode is pinned). ``mu``: a number or a sequence. Returns ``(u_ss, residual)``
    as float64 numpy arrays, shapes (8,) and () for a scalar μ, (M, 8) and (M,) for M values; ``residual`` is
    the L² norm √(Δx Σ r²) of what the actuators cannot produce.
    """
    mu_arr = np.asarray(mu, dtype=np.float64)
    if mu_arr.ndim > 1 or not np.all(np.isfinite(mu_arr)):
        raise ValueError(f"mu must be a finite number or a 1-d sequence of finite numbers, got {mu!r}")
    model = linear_model(env)
    P, u0, u1 = _feedforward_affine(model)
    mus = np.atleast_1d(mu_arr)
    u = u0[None] + mus[:, None] * u1[None]
    r = (u @ model.Bc.T) + model.dc0[None] + mus[:, None] * model.dc1[None]
    res = np.sqrt(model.weight * (r * r).sum(-1))
    return (u[0], res[0]) if mu_arr.ndim == 0 else (u, res)


def _discounted_design(model: LinearModel, Q: np.ndarray, R: np.ndarray, gamma: float) -> LQRDesign:
    """The optimum of the discounted return (module docstring, "Discount") as an LQRDesign with x_s = 0 and
    u_s = the affine term k(μ) = k0 + μ k1, so that u = u_s − K(x − x_s) = k − Kx."""
    A, B, n = model.A, model.B, model.A.shape[0]
    Qg = Q / gamma  # r_k pairs u_k with x_{k+1}
    X = solve_dare(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Qg, R)
    S = R + gamma * B.T @ X @ B
    K = gamma * np.linalg.solve(S, B.T @ X @ A)
    lhs = np.block([[np.eye(n) - gamma * A.T, -gamma * A.T @ X @ B], [gamma * B.T, S]])
    rhs = np.stack([np.concatenate([gamma * A.T @ X @ d, -gamma * B.T @ X @ d]) for d in (model.d0, model.d1)], 1)
    k0, k1 = np.linalg.solve(lhs, rhs)[n:].T
    zero = np.zeros(n)
    return LQRDesign(model=model, X=X, K=K, x_s0=zero, x_s1=zero, u_s0=k0, u_s1=k1, target=f"discounted {gamma:g}")


class LQR:
    """Saturated discrete-time LQR about the env's reference (derivation in the module docstring).

    Parameters
    ----------
    target : "optimal" (cost-optimal steady pair (x_s, u_s) of the linear model, default) or "feedforward"
        (x_s = 0, u_s = least-squares feed-forward :func:`steady_feedforward`).
    q_scale, r_scale : multipliers of the reward-matched Q and R (1, 1 = exactly the reward's weights).
    gamma : discount in (0, 1]: 1 (default) the average-cost regulator; < 1 the optimum of the discounted
        return Σ γ^k r_k (module docstring, "Discount"), whose affine term replaces ``target``'s steady pair.

    The design (A, B, X, K, targets) is computed once per env configuration in float64 and cached; μ only
    shifts the target, so envs with different μ share K and the law is evaluated batched from env.mu.
    """

    name = "lqr"

    def __init__(self, target: str = "optimal", q_scale: float = 1.0, r_scale: float = 1.0, gamma: float = 1.0):
        if target not in ("optimal", "feedforward"):
            raise ValueError(f"target must be 'optimal' or 'feedforward', got {target!r}")
        for nm, v in (("q_scale", q_scale), ("r_scale", r_scale)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{nm} must be a positive finite number, got {v!r}")
        if not (isinstance(gamma, (int, float)) and not isinstance(gamma, bool) and 0 < gamma <= 1):
            raise ValueError(f"gamma must be a number in (0, 1] (1: the undiscounted regulator), got {gamma!r}")
        self.target, self.q_scale, self.r_scale, self.gamma = target, float(q_scale), float(r_scale), float(gamma)
        self._cache: dict[tuple, LQRDesign] = {}

    def design(self, env) -> LQRDesign:
        key = _env_key(env)
        if key not in self._cache:
            model = linear_model(env)
            Q, R = self.q_scale * model.Q, self.r_scale * model.R
            if self.gamma < 1:
                self._cache[key] = _discounted_design(model, Q, R, self.gamma)
                return self._cache[key]
            X = solve_dare(model.A, model.B, Q, R)
            K = np.linalg.solve(R + model.B.T @ X @ model.B, model.B.T @ X @ model.A)
            if self.target == "optimal":
                x0, x1, u0, u1 = _optimal_target_affine(model)
            else:
                _, u0, u1 = _feedforward_affine(model)
                x0 = x1 = np.zeros(model.A.shape[0])
            self._cache[key] = LQRDesign(model=model, X=X, K=K, x_s0=x0, x_s1=x1, u_s0=u0, u_s1=u1, target=self.target)
        return self._cache[key]

    def policy_for(self, env) -> Policy:
        d = self.design(env)
        opts = dict(dtype=env.ks.dtype, device=env.device)
        t = lambda a: torch.as_tensor(a, dtype=torch.float64).to(**opts)  # noqa: E731
        active = torch.as_tensor(d.model.active, device=env.device)
        KT = t(d.K.T)  # (n, m)
        # u = u_s0 + μ u_s1 − K (x − x_s0 − μ x_s1) = c0 + μ c1 − K x, with x = v_act − v_ref,act
        c0 = t(d.u_s0 + d.K @ (d.x_s0 + d.model.v_ref[d.model.active]))
        c1 = t(d.u_s1 + d.K @ d.x_s1)
        ks = env.ks

        def policy(obs: torch.Tensor) -> torch.Tensor:
            v = ks.to_spectral(obs).index_select(-1, active)
            mu = env.mu.to(**opts)[:, None]
            u = torch.addmm(c0 + mu * c1, v, KT, alpha=-1.0)
            return u.clamp(-1.0, 1.0)

        return policy


BASELINES = {"uncontrolled": Uncontrolled, "random": RandomActions, "lqr": LQR}
