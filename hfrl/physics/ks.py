"""Batched Kuramoto–Sivashinsky solver (paper §2.1 "CFD Process", Appendix A).

PDE, periodic on [0, L):

    y_t + y y_x + y_xx + y_xxxx = f(x, t)

Discretisation
--------------
* Fourier–Galerkin in space with N grid points. The state is kept in a **real spectral layout** of
  shape (B, N): ``[a_0 … a_{N/2−1}, b_0 … b_{N/2−1}]`` with ŷ_n = a_n + i b_n the ``norm="forward"``
  rFFT coefficients (so y(x) = a_0 + 2 Σ_{n≥1} (a_n cos k_n x − b_n sin k_n x), k_n = 2πn/L).
  The Nyquist mode n = N/2 is held at zero (its linear decay over one step, e^{−h k⁴} with
  k⁴ ≈ 6.9e3 at L = 22, N = 64, is below float64 resolution anyway, and its derivative is ambiguous).
  b_0 is identically zero.
* Linear part L_k = k² − k⁴, treated exactly by ETDRK4 (Cox–Matthews) with Kassam–Trefethen
  contour coefficients (:mod:`hfrl.physics.etdrk4`), 32 points, float64 → working dtype.
* Nonlinear part −½ ∂_x(y²) + f, with y² de-aliased by the 3/2 rule: the coefficients are synthesised
  on a 3N/2 grid (zero padding), squared there, analysed and truncated back to |n| < N/2. The forcing
  is part of the nonlinear term of every ETDRK4 stage, which keeps the scheme fourth order (adding
  ``dt·f`` outside the stages would make it first order, see reference-facts).
* The k = 0 coefficient (spatial mean) is controlled: ``mean=None`` leaves it free, a number or a (B,)
  tensor pins it after every step (paper: zeroed for cases 1–2, pinned to the offset in case 3).

Two interchangeable transform back-ends give the same result to rounding:
``"fft"`` (``torch.fft.rfft/irfft``, the reference) and ``"matmul"`` (the same truncated DFTs as
dense (N × 3N/2) matrices, with −½∂_x and the ETDRK4 weights folded in; for N = 64 this is a few
small GEMMs per step and is the fast path on CPU). ``"auto"`` picks ``matmul`` for N ≤ 256.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

from hfrl.physics.devices import resolve_device
from hfrl.physics.etdrk4 import etdrk4_coefficients

_DTYPES = (torch.float32, torch.float64)


def _check_dtype(dtype: torch.dtype) -> torch.dtype:
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def _rows(t, i: int, j: int, like: torch.Tensor):
    """Rows i:j of a per-row tensor (one with ``like``'s number of rows); anything else (a scalar, a broadcast
    row, None) as it is."""
    if isinstance(t, torch.Tensor) and t.ndim >= 1 and t.shape[0] == like.shape[0] and (t.ndim == like.ndim or
                                                                                      t.ndim == 1):
        return t[i:j]
    return t


class KuramotoSivashinsky:
    """ETDRK4 stepper for the (forced) KS equation on a batch of periodic fields.

    Parameters
    ----------
    L, N : domain length and number of grid points (N even, ≥ 8).
    dt : solver time step (paper default 0.05; the env holds each action for 4 steps → 0.2).
    dtype : torch.float32 or torch.float64 (coefficients are always computed in float64 first).
    device : any torch device name (resolved by :func:`hfrl.physics.devices.resolve_device`).
    backend : "auto" | "fft" | "matmul" (see module docstring).
    n_contour : contour points for the ETDRK4 coefficients (paper: 32).
    compile : torch.compile the matmul back-end's step loop (see docs/performance.md for when it pays).
    """

    def __init__(
        self,
        L: float = 22.0,
        N: int = 64,
        dt: float = 0.05,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        backend: str = "auto",
        n_contour: int = 32,
        compile: bool = False,
        chunk_rows: int | None = 1024,
    ):
        if not (chunk_rows is None or (isinstance(chunk_rows, int) and not isinstance(chunk_rows, bool)
                                       and chunk_rows >= 64)):
            raise ValueError(f"chunk_rows must be None or an integer >= 64, got {chunk_rows!r}")
        self.chunk_rows = chunk_rows
        if not (isinstance(L, (int, float)) and math.isfinite(L) and L > 0):
            raise ValueError(f"L must be a positive finite domain length, got {L!r}")
        if not (isinstance(N, int) and N >= 8 and N % 2 == 0):
            raise ValueError(f"N must be an even integer >= 8, got {N!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite time step, got {dt!r}")
        if backend not in ("auto", "fft", "matmul", "split"):
            raise ValueError(f"backend must be 'auto', 'fft', 'matmul' or 'split', got {backend!r}")
        self.L, self.N, self.dt = float(L), N, float(dt)
        self.dtype = _check_dtype(dtype)
        self.device = resolve_device(device)  # the form tensors made there report ("cpu:0" → cpu, "cuda" → cuda:0)
        self.backend = ("matmul" if N <= 256 else "fft") if backend == "auto" else backend
        self.nk = N // 2  # retained modes n = 0 … N/2−1
        self.M = 3 * N // 2  # 3/2-rule padded grid

        n = np.arange(self.nk)
        k = 2.0 * np.pi * n / self.L
        self._k64 = k
        Lk = k**2 - k**4
        self.Lk_modes = torch.from_numpy(Lk)  # float64, per mode (for LQR / analysis)
        lin = np.concatenate([Lk, Lk])  # same for real and imaginary parts
        co = etdrk4_coefficients(lin, self.dt, n_contour).to(self.dtype, self.device)
        self.coef = co

        opts = dict(dtype=self.dtype, device=self.device)
        self.x = torch.arange(N, dtype=torch.float64) * (self.L / N)
        self.k = torch.from_numpy(np.concatenate([k, k])).to(**opts)
        # Dense transforms (float64 built, cast once).
        self._S_N = self._synthesis(N).to(**opts)  # (N, N): spectral layout → grid N
        self._A_N = self._analysis(N).to(**opts)  # (N, N): grid N → spectral layout
        S_M = self._synthesis(self.M)  # (N, M)
        D = self._half_dx()  # (N, N): layout → layout of −½∂_x
        nl = self._analysis(self.M) @ D  # (M, N): y² on padded grid → −½∂_x(y²) coefficients
        self._S_M = S_M.to(**opts)
        self._NL = nl.to(**opts)
        c64 = etdrk4_coefficients(lin, self.dt, n_contour)
        # ETDRK4 weights folded into the nonlinear matrix (columns scale per output mode).
        self._NL_Q = (nl * c64.Q).to(**opts)
        self._NL_Q2 = (nl * (2 * c64.Q)).to(**opts)
        self._NL_f1 = (nl * c64.f1).to(**opts)
        self._NL_2f2 = (nl * (2 * c64.f2)).to(**opts)
        self._NL_f3 = (nl * c64.f3).to(**opts)
        self._f_total = (c64.f1 + 4 * c64.f2 + c64.f3).to(**opts)  # weight of a constant forcing
        self._half_k = (0.5 * torch.from_numpy(k)).to(**opts)
        self._split_setup(S_M, nl, c64)
        # Optional torch.compile of the matmul step (fuses the element-wise ops; shapes are fixed per call site).
        self._loop = torch.compile(self._loop_matmul, dynamic=False) if compile else self._loop_matmul

    def _split_setup(self, S_M: torch.Tensor, nl: torch.Tensor, c64) -> None:
        """Matrices of the ``"split"`` back-end: one radix-2 step of the padded transforms in real arithmetic.

        On the M = 3N/2 grid, x_{j+M/2} = x_j + L/2, so an even mode n takes the same value at j and j + M/2 and
        an odd one the opposite: y_j = E_j + O_j, y_{j+M/2} = E_j − O_j (E from the even modes, O from the odd
        ones, j < M/2). The square's even-mode coefficients then need only y_j² + y_{j+M/2}² = 2(E² + O²), the
        odd ones y_j² − y_{j+M/2}² = 4EO: half the GEMM work of ``"matmul"``, the same 3/2 de-aliasing."""
        nk, h = self.nk, self.M // 2
        n = np.arange(2 * nk) % nk  # mode of each layout column
        self._even = torch.from_numpy(np.flatnonzero(n % 2 == 0))
        self._odd = torch.from_numpy(np.flatnonzero(n % 2 == 1))
        self._perm = torch.cat([self._even, self._odd])
        self._iperm = torch.argsort(self._perm)
        e, o = self._even, self._odd
        opts = dict(dtype=self.dtype, device=self.device)
        self._S_e, self._S_o = S_M[e, :h].to(**opts), S_M[o, :h].to(**opts)
        A_e, A_o = 2.0 * nl[:h][:, e], 4.0 * nl[:h][:, o]  # (M/2, N/2) each, −½∂_x folded in
        w = {"Q": c64.Q, "Q2": 2 * c64.Q, "f1": c64.f1, "2f2": 2 * c64.f2, "f3": c64.f3}
        self._split_w = {k: ((A_e * c[e]).to(**opts), (A_o * c[o]).to(**opts)) for k, c in w.items()}
        self._split_E2 = (self.coef.E2[e.to(self.device)], self.coef.E2[o.to(self.device)])
        self._split_E = (self.coef.E[e.to(self.device)], self.coef.E[o.to(self.device)])

    # ------------------------------------------------------------------ transforms
    def _synthesis(self, M: int) -> torch.Tensor:
        """(N, M) matrix: real spectral layout → values on an M-point grid of [0, L)."""
        n = np.arange(self.nk)[:, None]
        j = np.arange(M)[None, :]
        ang = 2.0 * np.pi * n * j / M
        c = np.where(n == 0, 1.0, 2.0)
        return torch.from_numpy(np.concatenate([c * np.cos(ang), -c * np.sin(ang)], axis=0))

    def _analysis(self, M: int) -> torch.Tensor:
        """(M, N) matrix: values on an M-point grid → real spectral layout (modes |n| < N/2)."""
        n = np.arange(self.nk)[None, :]
        j = np.arange(M)[:, None]
        ang = 2.0 * np.pi * n * j / M
        return torch.from_numpy(np.concatenate([np.cos(ang), -np.sin(ang)], axis=1) / M)

    def _half_dx(self) -> torch.Tensor:
        """(N, N) matrix applying −½∂_x in the real layout: (a + ib)·(−½ik) = ½k b − ½ik a."""
        nk = self.nk
        D = np.zeros((2 * nk, 2 * nk))
        hk = 0.5 * self._k64
        D[nk + np.arange(nk), np.arange(nk)] = hk  # Re_out += ½k · Im_in
        D[np.arange(nk), nk + np.arange(nk)] = -hk  # Im_out += −½k · Re_in
        return torch.from_numpy(D)

    def _check_field(self, y: torch.Tensor, name: str) -> torch.Tensor:
        if not isinstance(y, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (B, {self.N}), got {type(y).__name__}")
        if y.shape[-1] != self.N:
            raise ValueError(f"{name} must have last dimension N={self.N}, got shape {tuple(y.shape)}")
        return y.to(dtype=self.dtype, device=self.device)

    def to_spectral(self, y: torch.Tensor) -> torch.Tensor:
        """Physical grid values (…, N) → real spectral layout (…, N) (Nyquist content dropped)."""
        y = self._check_field(y, "y")
        if self.backend in ("matmul", "split"):
            return y @ self._A_N
        c = torch.fft.rfft(y, norm="forward")[..., : self.nk]
        return torch.cat([c.real, c.imag], dim=-1)

    def to_physical(self, v: torch.Tensor) -> torch.Tensor:
        """Real spectral layout (…, N) → physical grid values (…, N)."""
        if self.backend in ("matmul", "split"):
            return v @ self._S_N
        return self._synth_fft(v, self.N)

    def _synth_fft(self, v: torch.Tensor, M: int) -> torch.Tensor:
        nk = self.nk
        c = torch.complex(v[..., :nk], v[..., nk:])
        c = torch.nn.functional.pad(c, (0, M // 2 + 1 - nk))
        return torch.fft.irfft(c, n=M, norm="forward")

    def nonlinear(self, v: torch.Tensor) -> torch.Tensor:
        """−½∂_x(y²) in the spectral layout, de-aliased by the 3/2 rule (forcing excluded)."""
        if self.backend in ("matmul", "split"):
            w = v @ self._S_M
            return (w * w) @ self._NL
        w = self._synth_fft(v, self.M)
        c = torch.fft.rfft(w * w, norm="forward")[..., : self.nk]
        hk = self._half_k
        return torch.cat([hk * c.imag, -hk * c.real], dim=-1)

    # ------------------------------------------------------------------ time stepping
    def forcing_to_spectral(self, forcing) -> torch.Tensor | None:
        """Physical forcing (broadcastable to (B, N)) → spectral layout; None/0 → None."""
        if forcing is None:
            return None
        if not isinstance(forcing, torch.Tensor):
            forcing = torch.as_tensor(forcing, dtype=self.dtype, device=self.device)
        if forcing.ndim == 0:
            forcing = forcing.expand(self.N)
        return self.to_spectral(self._check_field(forcing, "forcing"))

    def _pin(self, v: torch.Tensor, mean) -> torch.Tensor:
        """Pin the k = 0 coefficient in place (``v`` is always a tensor this class created)."""
        if mean is None:
            return v
        if isinstance(mean, torch.Tensor):
            v[..., 0] = mean.to(dtype=v.dtype, device=v.device)
        else:
            v[..., 0] = float(mean)
        return v

    def step_spectral(self, v: torch.Tensor, f_hat: torch.Tensor | None = None, n_steps: int = 1,
                      mean=None) -> torch.Tensor:
        """Advance spectral state ``v`` (B, N) by ``n_steps`` ETDRK4 steps with constant forcing ``f_hat``.

        ``mean``: None (free k = 0 mode) or a value / (B,) tensor the k = 0 mode is pinned to.
        Returns a new tensor; ``v`` is not modified.
        """
        co = self.coef
        v = self._pin(v.clone(), mean)
        if mean is not None and f_hat is not None:
            # A pinned mean must not feel the forcing's mean either, not even inside the stages:
            # an O(h) mean in the stage values would advect the field (−m y_x) and make the scheme
            # first order.
            f_hat = f_hat.clone()
            f_hat[..., 0] = 0.0
        if self.backend == "matmul":
            return self._step_matmul(v, f_hat, n_steps, mean)
        if self.backend == "split":
            return self._step_split(v, f_hat, n_steps, mean)
        for _ in range(n_steps):
            Nv = self.nonlinear(v) if f_hat is None else self.nonlinear(v) + f_hat
            a = co.E2 * v + co.Q * Nv
            Na = self.nonlinear(a) if f_hat is None else self.nonlinear(a) + f_hat
            b = co.E2 * v + co.Q * Na
            Nb = self.nonlinear(b) if f_hat is None else self.nonlinear(b) + f_hat
            c = co.E2 * a + co.Q * (2.0 * Nb - Nv)
            Nc = self.nonlinear(c) if f_hat is None else self.nonlinear(c) + f_hat
            v = co.E * v + co.f1 * Nv + 2.0 * co.f2 * (Na + Nb) + co.f3 * Nc
            v = self._pin(v, mean)
        return v

    def _step_matmul(self, v: torch.Tensor, f_hat, n_steps: int, mean) -> torch.Tensor:
        """The same ETDRK4 step with the −½∂_x/3⁄2-rule/ETDRK4 weights folded into dense matrices, so a
        step is 10 small GEMMs (fused with the adds via addmm) and 9 element-wise ops."""
        co = self.coef
        shape = v.shape
        v = v.reshape(-1, self.N)
        if f_hat is None:
            Qf = torch.zeros((), dtype=self.dtype, device=self.device)
            Ff = Qf
        else:
            f_hat = f_hat.reshape(-1, self.N) if f_hat.ndim > 1 else f_hat
            Qf, Ff = co.Q * f_hat, self._f_total * f_hat
        blocks = self._row_blocks(v.shape[0])
        if len(blocks) == 1:
            return self._loop(v, Qf, Ff, n_steps, mean).reshape(shape)
        # Cache blocking: all n_steps for one block of rows at a time, so the ~15 intermediates stay in cache
        # instead of streaming B·N-sized tensors through memory 20 times a step. Every op is row-wise, and MKL's
        # GEMM gives a row the same bits in any block of >= 12 rows, so the result is bit for bit the unblocked one.
        out = torch.empty_like(v)
        for i, j in blocks:
            out[i:j] = self._loop(v[i:j], _rows(Qf, i, j, v), _rows(Ff, i, j, v), n_steps, _rows(mean, i, j, v))
        return out.reshape(shape)

    def _row_blocks(self, rows: int) -> list[tuple[int, int]]:
        """Row blocks of between ``chunk_rows`` and 2·``chunk_rows`` rows (one block if ``chunk_rows`` is None)."""
        c = self.chunk_rows
        n = 1 if c is None else max(1, rows // c)
        cuts = [round(k * rows / n) for k in range(n + 1)]
        return list(zip(cuts[:-1], cuts[1:]))

    def _loop_matmul(self, v: torch.Tensor, Qf: torch.Tensor, Ff: torch.Tensor, n_steps: int, mean) -> torch.Tensor:
        co = self.coef
        S, NQ, NQ2, F1, F2, F3 = self._S_M, self._NL_Q, self._NL_Q2, self._NL_f1, self._NL_2f2, self._NL_f3
        for _ in range(n_steps):
            sv = torch.square(v @ S)
            base = torch.addcmul(Qf, co.E2, v).expand_as(v)
            a = torch.addmm(base, sv, NQ)
            sa = torch.square(a @ S)
            b = torch.addmm(base, sa, NQ)
            sb = torch.square(b @ S)
            # c = E2 a + Q f + (2 sb − sv) NQ, as one GEMM on (sb − sv/2) with 2Q folded in
            c = torch.addmm(torch.addcmul(Qf, co.E2, a).expand_as(v), torch.add(sb, sv, alpha=-0.5), NQ2)
            sc = torch.square(c @ S)
            w = torch.addcmul(Ff, co.E, v).expand_as(v)
            w = torch.addmm(torch.addmm(w, sv, F1), sa.add_(sb), F2)  # sa is not needed after this
            v = torch.addmm(w, sc, F3)
            v = self._pin(v, mean)
        return v

    def _step_split(self, v: torch.Tensor, f_hat, n_steps: int, mean) -> torch.Tensor:
        """The ETDRK4 step of ``"matmul"`` with the radix-2 split transforms (:meth:`_split_setup`): the state is
        carried as its even-mode and odd-mode halves (each (B, N/2), contiguous) and reassembled at the end."""
        shape = v.shape
        v = v.reshape(-1, self.N)
        e, o = self._even.to(v.device), self._odd.to(v.device)
        ve, vo = v[:, e], v[:, o]
        if f_hat is None:
            z = torch.zeros((), dtype=self.dtype, device=self.device)
            Qf = Ff = (z, z)
        else:
            f = f_hat.reshape(-1, self.N) if f_hat.ndim > 1 else f_hat
            Q, F = self.coef.Q * f, self._f_total * f
            Qf, Ff = (Q[..., e], Q[..., o]), (F[..., e], F[..., o])
        out_e, out_o = torch.empty_like(ve), torch.empty_like(vo)
        for i, j in self._row_blocks(ve.shape[0]):  # cache blocking, as in _step_matmul
            out_e[i:j], out_o[i:j] = self._loop_split(ve[i:j], vo[i:j], tuple(_rows(t, i, j, ve) for t in Qf),
                                                      tuple(_rows(t, i, j, ve) for t in Ff), n_steps,
                                                      _rows(mean, i, j, ve))
        return torch.cat([out_e, out_o], dim=-1)[:, self._iperm.to(v.device)].reshape(shape)

    def _loop_split(self, ve, vo, Qf, Ff, n_steps: int, mean):
        Se, So = self._S_e, self._S_o
        W = self._split_w
        (E2e, E2o), (Ee, Eo) = self._split_E2, self._split_E

        def sq(xe, xo):  # the even/odd parts of the squared field on the padded grid (factors 2, 4 folded in W)
            ye, yo = xe @ Se, xo @ So
            return torch.addcmul(ye * ye, yo, yo), ye.mul_(yo)

        for _ in range(n_steps):
            pv, mv = sq(ve, vo)
            be, bo = torch.addcmul(Qf[0], E2e, ve), torch.addcmul(Qf[1], E2o, vo)
            ae, ao = torch.addmm(be.expand_as(ve), pv, W["Q"][0]), torch.addmm(bo.expand_as(vo), mv, W["Q"][1])
            pa, ma = sq(ae, ao)
            bbe, bbo = torch.addmm(be.expand_as(ve), pa, W["Q"][0]), torch.addmm(bo.expand_as(vo), ma, W["Q"][1])
            pb, mb = sq(bbe, bbo)
            ce = torch.addmm(torch.addcmul(Qf[0], E2e, ae).expand_as(ve), torch.add(pb, pv, alpha=-0.5), W["Q2"][0])
            co = torch.addmm(torch.addcmul(Qf[1], E2o, ao).expand_as(vo), torch.add(mb, mv, alpha=-0.5), W["Q2"][1])
            pc, mc = sq(ce, co)
            we = torch.addmm(torch.addmm(torch.addcmul(Ff[0], Ee, ve).expand_as(ve), pv, W["f1"][0]), pa.add_(pb),
                             W["2f2"][0])
            wo = torch.addmm(torch.addmm(torch.addcmul(Ff[1], Eo, vo).expand_as(vo), mv, W["f1"][1]), ma.add_(mb),
                             W["2f2"][1])
            ve, vo = torch.addmm(we, pc, W["f3"][0]), torch.addmm(wo, mc, W["f3"][1])
            ve = self._pin(ve, mean)  # the k = 0 mode is the first even column
        return ve, vo

    def step(self, y: torch.Tensor, forcing=None, n_steps: int = 1, mean=None) -> torch.Tensor:
        """Advance physical fields ``y`` (B, N) by ``n_steps`` solver steps; returns physical fields.

        ``forcing``: None or a field broadcastable to (B, N), held constant over the call.
        """
        v = self.to_spectral(y)
        return self.to_physical(self.step_spectral(v, self.forcing_to_spectral(forcing), n_steps, mean))

    def simulate(self, y0: torch.Tensor, n_steps: int, forcing=None, record_every: int = 1, mean=None) -> torch.Tensor:
        """Trajectory (T+1, B, N) sampled every ``record_every`` steps, starting with ``y0``."""
        if record_every < 1 or n_steps < 0:
            raise ValueError("record_every must be >= 1 and n_steps >= 0")
        f_hat = self.forcing_to_spectral(forcing)
        v = self.to_spectral(y0)
        out = [self.to_physical(v)]
        for _ in range(n_steps // record_every):
            v = self.step_spectral(v, f_hat, record_every, mean)
            out.append(self.to_physical(v))
        return torch.stack(out)

    def energy(self, v: torch.Tensor) -> torch.Tensor:
        """Spatial mean of y² from the spectral layout (Parseval): a_0² + 2 Σ_{n≥1}(a_n² + b_n²)."""
        w = torch.full((self.N,), 2.0, dtype=v.dtype, device=v.device)
        w[0] = 1.0
        return (v * v) @ w


def random_spectral(ks: KuramotoSivashinsky, batch: int, n_modes: int = 8, mean_square: float = 1.0,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Random superpositions Σ_{m=1}^{n_modes} A_m sin(2πm x/L + φ_m), A ~ U(0,1), φ ~ U(0,2π), rescaled to
    a spatial mean of y² equal to ``mean_square`` (paper §2.1 "CFD Process": 8 modes, fixed energy), built
    directly in the spectral layout: A sin(k x + φ) has ŷ_m = (A/2)(sin φ − i cos φ). Mean zero.
    Returns (batch, N) on ``ks``'s device and dtype."""
    if not (1 <= n_modes < ks.nk):
        raise ValueError(f"n_modes must be in [1, {ks.nk - 1}], got {n_modes!r}")
    dev = generator.device if generator is not None else torch.device("cpu")
    amp = torch.rand(batch, n_modes, generator=generator, device=dev, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(batch, n_modes, generator=generator, device=dev, dtype=torch.float64)
    v = torch.zeros(batch, ks.N, dtype=torch.float64, device=dev)
    v[:, 1:n_modes + 1] = 0.5 * amp * torch.sin(phase)
    v[:, ks.nk + 1:ks.nk + n_modes + 1] = -0.5 * amp * torch.cos(phase)
    v = v * torch.sqrt(mean_square / (2.0 * (v * v).sum(-1, keepdim=True)))  # Parseval: mean of y²
    return v.to(dtype=ks.dtype, device=ks.device)


def random_fields(ks: KuramotoSivashinsky, batch: int, n_modes: int = 8, mean_square: float = 1.0,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """The fields of :func:`random_spectral` on the physical grid, (batch, N)."""
    return ks.to_physical(random_spectral(ks, batch, n_modes, mean_square, generator))


def leading_lyapunov_exponent(ks: KuramotoSivashinsky, y0: torch.Tensor, t_transient: float = 100.0,
                              t_total: float = 1000.0, renorm_time: float = 1.0, eps: float = 1e-7,
                              forcing=None, seed: int = 0, progress: Callable | None = None) -> torch.Tensor:
    """Benettin estimate of the leading Lyapunov exponent, one value per trajectory in ``y0`` (B, N).

    A twin trajectory starts ``eps`` away along a random mean-free direction; every ``renorm_time`` the
    separation (Euclidean norm of the spectral layout) is measured, its log growth accumulated, and the
    twin pulled back to distance ``eps``. Use float64 (``eps`` below float32 resolution is meaningless).
    """
    steps_r = max(1, round(renorm_time / ks.dt))
    f_hat = ks.forcing_to_spectral(forcing)
    v = ks.step_spectral(ks.to_spectral(y0), f_hat, round(t_transient / ks.dt), mean=0.0)
    g = torch.Generator(device="cpu").manual_seed(seed)
    d = torch.randn(v.shape, generator=g, dtype=torch.float64).to(v)
    d[..., 0] = 0.0
    d[..., ks.nk] = 0.0
    d = eps * d / d.norm(dim=-1, keepdim=True)
    w = v + d
    n_r = max(1, round(t_total / (steps_r * ks.dt)))
    log_sum = torch.zeros(v.shape[0], dtype=torch.float64, device=v.device)
    it = range(n_r) if progress is None else progress(range(n_r))
    for _ in it:
        vw = ks.step_spectral(torch.cat([v, w]), None if f_hat is None else f_hat, steps_r, mean=0.0)
        v, w = vw[: v.shape[0]], vw[v.shape[0]:]
        sep = (w - v).norm(dim=-1, keepdim=True)
        log_sum += torch.log(sep[:, 0] / eps).to(torch.float64)
        w = v + (w - v) * (eps / sep)
    return log_sum / (n_r * steps_r * ks.dt)


def attractor_statistics(ks: KuramotoSivashinsky, batch: int = 16, t_transient: float = 100.0,
                         t_total: float = 500.0, sample_every: float = 1.0, forcing=None, seed: int = 0) -> dict:
    """Space–time statistics of the (forced) attractor from ``batch`` random initial fields.

    Returns mean of y², y_rms, max|y| and the per-trajectory means of y² (their spread is a
    finite-time error bar)."""
    f_hat = ks.forcing_to_spectral(forcing)
    g = torch.Generator().manual_seed(seed)
    v = ks.step_spectral(ks.to_spectral(random_fields(ks, batch, generator=g)), f_hat, round(t_transient / ks.dt),
                         mean=0.0)
    k = max(1, round(sample_every / ks.dt))
    e, mx = [], torch.zeros((), dtype=torch.float64)
    for _ in range(max(1, round(t_total / (k * ks.dt)))):
        v = ks.step_spectral(v, f_hat, k, mean=0.0)
        e.append(ks.energy(v).double())
        mx = torch.maximum(mx, ks.to_physical(v).abs().max().double().cpu())
    per = torch.stack(e).mean(0).cpu()
    return {"mean_sq": per.mean().item(), "rms": per.mean().sqrt().item(), "max_abs": mx.item(),
            "per_trajectory_mean_sq": per.tolist()}


def self_convergence(y0: torch.Tensor, forcing, T: float, dts, L: float = 22.0, N: int = 64, refine: int = 16,
                     mean=0.0) -> list[float]:
    """Max spectral error at time T for each dt against the same scheme run at min(dts)/``refine``.

    (The test suite checks against an independent DOP853 solution instead; this self-convergence
    study is what notebook 01 plots.)"""
    def run(h):
        ks = KuramotoSivashinsky(L=L, N=N, dt=h, dtype=torch.float64)
        return ks.step_spectral(ks.to_spectral(y0.double()), ks.forcing_to_spectral(forcing), round(T / h), mean=mean)
    ref = run(min(dts) / refine)
    return [(run(h) - ref).abs().max().item() for h in dts]
