"""Plotting helpers shared by the notebooks (figures only; no computation beyond reshaping).

Every function takes a matplotlib ``Axes`` (or creates a figure) and returns it, so notebooks compose
panels. ``save(fig, name)`` writes ``figures/<name>.png`` with a stable name.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .config import figures_dir  # noqa: E402


def save(fig, name: str, dpi: int = 110):
    """Save ``fig`` as figures/<name>.png (stable name) and return the path."""
    path = figures_dir() / f"{name}.png"
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def spacetime(ax, field, L: float, dt: float, title: str = "", vmax: float | None = None, t0: float = 0.0,
              control_from: float | None = None):
    """Heatmap of y(x, t): x horizontal (periodic), t vertical, diverging colour map centred at 0."""
    field = np.asarray(field)
    vmax = float(np.abs(field).max()) if vmax is None else vmax
    T = t0 + dt * (field.shape[0] - 1)
    im = ax.imshow(field, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                   extent=[0, L, t0, T], interpolation="nearest")
    if control_from is not None:
        ax.axhline(control_from, color="k", ls="--", lw=1)
    ax.set_xlabel("x")
    ax.set_ylabel("t")
    ax.set_title(title)
    return im


def convergence(ax, dts, errors, order: int = 4, label: str = "ETDRK4"):
    """Log–log error vs time step with a reference slope line through the finest point."""
    dts, errors = np.asarray(dts), np.asarray(errors)
    ax.loglog(dts, errors, "o-", label=label)
    ax.loglog(dts, errors[-1] * (dts / dts[-1]) ** order, "k--", label=f"slope {order}")
    ax.set_xlabel("time step Δt")
    ax.set_ylabel("max spectral error")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    return ax
