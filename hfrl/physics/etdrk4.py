"""ETDRK4 coefficients (Cox & Matthews 2002) by the Kassam–Trefethen contour integral (2005).

For a diagonal linear operator ``Lk`` and step ``h`` the scheme needs

    E = exp(hL),  E2 = exp(hL/2),
    Q  = h·φ₁(hL/2)/2-type weight      (mean over the contour of (e^{z/2} − 1)/z),
    f1 = h·mean((−4 − z + e^z (4 − 3z + z²)) / z³),
    f2 = h·mean((2 + z + e^z (z − 2)) / z³),
    f3 = h·mean((−4 − 3z − z² + e^z (4 − z)) / z³),

with z = hL + r_j on a circle of radius 1 around each hL (M roots of unity shifted by half a step).
Evaluating the φ-functions this way avoids the catastrophic cancellation of the direct formulas for
|hL| ≪ 1. Paper §2.1 "CFD Process": 32 contour points, computed in float64/complex128 on the CPU and
only then cast to the working dtype (float32 contour arithmetic carries relative errors ~5e-6, see
reference-facts).

Kept separate from the equation (as in exponax): any diagonal-linear + nonlinear PDE can reuse it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class ETDRK4Coefficients:
    """Real per-mode coefficients of the ETDRK4 scheme (all arrays shaped like ``Lk``)."""

    E: torch.Tensor
    E2: torch.Tensor
    Q: torch.Tensor
    f1: torch.Tensor
    f2: torch.Tensor
    f3: torch.Tensor

    def to(self, dtype: torch.dtype, device: torch.device | str) -> "ETDRK4Coefficients":
        return ETDRK4Coefficients(*(getattr(self, n).to(dtype=dtype, device=device) for n in "E E2 Q f1 f2 f3".split()))


def etdrk4_coefficients(Lk: np.ndarray, h: float, n_contour: int = 32) -> ETDRK4Coefficients:
    """Contour-integral ETDRK4 coefficients for a real diagonal operator ``Lk`` (float64 numpy array).

    Returns float64 CPU tensors; cast with :meth:`ETDRK4Coefficients.to`.
    """
    if not (isinstance(h, (int, float)) and np.isfinite(h) and h > 0):
        raise ValueError(f"h must be a positive finite time step, got {h!r}")
    if int(n_contour) < 4:
        raise ValueError(f"n_contour must be >= 4, got {n_contour!r}")
    L = np.asarray(Lk, dtype=np.float64)
    if not np.all(np.isfinite(L)):
        raise ValueError("Lk must be finite")
    # Full circle of roots (mean of the real part == the upper-half-circle trick for real L).
    r = np.exp(1j * np.pi * (np.arange(1, n_contour + 1) - 0.5) / (n_contour / 2.0))
    z = h * L[..., None].astype(np.complex128) + r
    ez = np.exp(z)
    Q = h * np.real(np.mean((np.exp(z / 2) - 1.0) / z, axis=-1))
    f1 = h * np.real(np.mean((-4.0 - z + ez * (4.0 - 3.0 * z + z**2)) / z**3, axis=-1))
    f2 = h * np.real(np.mean((2.0 + z + ez * (z - 2.0)) / z**3, axis=-1))
    f3 = h * np.real(np.mean((-4.0 - 3.0 * z - z**2 + ez * (4.0 - z)) / z**3, axis=-1))
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    return ETDRK4Coefficients(E=t(np.exp(h * L)), E2=t(np.exp(h * L / 2)), Q=t(Q), f1=t(f1), f2=t(f2), f3=t(f3))
