"""Plotting helpers shared by the notebooks (figures only; no computation beyond reshaping).

They draw the kinds of figure of paper §3 (learning curves, test returns over μ, spacetime heatmaps as in
§3.3) and the notebooks' own diagnostics (solver convergence, gaps to LQR, fine-tuning curves, tables).

Every function takes a matplotlib ``Axes`` (or creates a figure) and returns it, so notebooks compose
panels. ``save(fig, name)`` writes ``figures/<name>.png`` with a stable name.
"""

from __future__ import annotations

from typing import Any, Sequence, Tuple

import matplotlib

matplotlib.use("Agg", force=False)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hfrl.analysis.stats import mean_ci  # noqa: E402
from hfrl.experiments.paths import figures_dir  # noqa: E402
from hfrl.experiments.runs import atomic_write  # noqa: E402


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


def curves_by_group(ax, frames: dict, y: str = "eval_mean", x: str = "env_steps", band: str = "ci",
                    ylabel: str | None = None, title: str = ""):
    """Mean curve per group over its seeds, with a 95 % CI band (``band="ci"``) or min–max (``"range"``).

    ``frames``: {label: [metrics DataFrame per seed]} (as returned by :func:`hfrl.experiments.sweep.load_metrics`).
    Seeds are aligned on the shared evaluation points (every run of a group has the same schedule)."""
    for label, dfs in frames.items():
        dfs = [d for d in dfs if len(d)]
        if not dfs:
            continue
        n = min(len(d) for d in dfs)
        xs = dfs[0][x].to_numpy()[:n]
        vals = np.stack([d[y].to_numpy()[:n] for d in dfs])
        if band == "range":
            m, lo, hi = vals.mean(0), vals.min(0), vals.max(0)
        else:
            stats = [mean_ci(vals[:, i]) for i in range(n)]
            m = np.array([s[0] for s in stats])
            lo, hi = m - np.array([s[1] for s in stats]), m + np.array([s[1] for s in stats])
        (line,) = ax.plot(xs, m, marker="o", ms=3, label=f"{label} (n={len(dfs)})")
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("env steps")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))  # 1e5-style ticks instead of run-together digits
    ax.set_ylabel(ylabel or y)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def hlines_baselines(ax, baselines: dict, key: str = "mean", names=("uncontrolled", "lqr")):
    """Horizontal reference lines for baseline results (``hfrl.experiments.sweep.baseline_results``)."""
    styles = {"uncontrolled": ("k", ":"), "random": ("grey", ":"), "lqr": ("k", "--")}
    for n in names:
        if n in baselines:
            c, ls = styles.get(n, ("k", "-."))
            ax.axhline(baselines[n][key], color=c, ls=ls, lw=1.2, label=f"{n} (test mean)")
    return ax


def test_profile(ax, tests: dict, baselines: dict | None = None, dense: bool = False, title: str = "",
                 relative_to: dict | None = None):
    """Return vs μ: per-μ test means (or the dense sweep) for policies and baselines on the same axes.

    ``tests``: {label: [test.json dict per seed]}; seeds are averaged, the band is min–max over seeds.
    ``relative_to``: a baseline's result (e.g. LQR's); every curve is then drawn as its difference from it
    (above 0 = better than that baseline), which shows gaps the uncontrolled flow's scale would hide."""
    styles = {"uncontrolled": dict(color="k", ls=":"), "random": dict(color="grey", ls=":"),
              "lqr": dict(color="k", ls="--")}

    def xy(t):
        if dense:
            return np.asarray(t["dense"]["mu"]), np.asarray(t["dense"]["mean"])
        order = np.argsort(t["test_mu"])
        return np.asarray(t["test_mu"])[order], np.asarray(t["per_mu_mean"])[order]

    def ref(mu):
        if relative_to is None:
            return 0.0
        rmu, rv = xy(relative_to)
        if rmu.shape != mu.shape or not np.allclose(rmu, mu):
            raise ValueError("relative_to must be evaluated at the same μ values as the curves it is subtracted from")
        return rv

    for label, ts in tests.items():
        ts = [t for t in ts if t is not None and (not dense or t.get("dense"))]
        if not ts:
            continue
        mu = xy(ts[0])[0]
        vals = np.stack([xy(t)[1] for t in ts]) - ref(mu)
        (line,) = ax.plot(mu, vals.mean(0), marker="o", ms=3, label=label)
        if len(ts) > 1:
            ax.fill_between(mu, vals.min(0), vals.max(0), color=line.get_color(), alpha=0.2)
    for name, t in (baselines or {}).items():
        if dense and not t.get("dense"):
            continue
        mu, v = xy(t)
        ax.plot(mu, v - ref(mu), label=name, **styles.get(name, {}))
    for m in (0.1125, -0.25):  # interpolation and extrapolation test points
        ax.axvline(m, color="0.7", lw=0.8)
    ax.axvspan(-0.225, 0.225, color="0.9", zorder=-1, label="training range")
    ax.set_xlabel("μ")
    ax.set_ylabel("episode return" if relative_to is None else "episode return − reference")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def phase_gap(ax, table, reference: str = "lqr", title: str = ""):
    """Grouped bars: per episode phase, each policy's return minus the ``reference``'s, averaged over μ (whiskers:
    worst–best μ; above 0 = better than the reference).

    ``table``: :func:`hfrl.analysis.run_diagnostics.phase_table` (its ``reference`` rows are left out)."""
    col = f"minus_{reference}"
    phase_names = list(dict.fromkeys(table["phase"]))
    labels = [p for p in dict.fromkeys(table["policy"]) if p != reference]
    width = 0.8 / max(len(labels), 1)
    for i, label in enumerate(labels):
        rows = table[table["policy"] == label].set_index("phase").loc[phase_names]
        m = rows[f"{col}_mean"].to_numpy()
        x = np.arange(len(phase_names)) + (i - (len(labels) - 1) / 2) * width
        ax.bar(x, m, width, yerr=[m - rows[f"{col}_worst_mu"].to_numpy(), rows[f"{col}_best_mu"].to_numpy() - m],
               capsize=2, label=label)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(phase_names)), [f"steps {p.replace('-', '–')}" for p in phase_names])
    ax.set_ylabel(f"return − {reference} (per phase)")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    return ax


def _count(n, noun: str) -> str:
    """``3, "seed"`` → "3 seeds"; ``1, "seed"`` → "1 seed"."""
    return f"{int(n)} {noun}{'' if int(n) == 1 else 's'}"


def paired_gaps(ax, paired, title: str = ""):
    """Per policy and test μ: the paired return minus LQR's on the same episodes, with whiskers of ± z standard
    errors (z = ``paired.attrs["z"]``, default 2): a whisker that stays below 0 is "worse", above 0 "better".
    Policies are spread slightly along μ so their whiskers do not overlap.

    ``paired``: :func:`hfrl.analysis.stats.paired_lqr_gaps`; returns ``ax``."""
    z = float(paired.attrs.get("z", 2.0))
    labels = list(dict.fromkeys(paired["policy"]))
    mus = sorted(set(paired["mu"]))
    step = min(np.diff(mus).min() if len(mus) > 1 else 0.1, 0.1)
    for i, label in enumerate(labels):
        rows = paired[paired["policy"] == label].sort_values("mu")
        x = rows["mu"].to_numpy() + (i - (len(labels) - 1) / 2) * 0.6 * step / max(len(labels), 1)
        ax.errorbar(x, rows["gap"].to_numpy(float), yerr=z * rows["se"].to_numpy(float), fmt="o", ms=3, capsize=2,
                    label=f"{label} ({_count(rows['episodes'].iloc[0], 'episode')} × "
                          f"{_count(rows['seeds'].iloc[0], 'seed')})")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("μ")
    ax.set_ylabel(f"return − LQR's, same episodes (± {z:g} SE)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def paired_gap_panels(panels: Sequence[Tuple[Any, str]]):
    """One :func:`paired_gaps` panel per ``(paired, title)`` in ``panels``, side by side on a shared y axis (e.g. the
    final test's pairing beside the wide test's), each with its legend; returns the figure."""
    if not panels:
        raise ValueError("panels must hold at least one (paired, title) pair")
    fig, axes = plt.subplots(1, len(panels), figsize=(7.5 * len(panels), 4.2), sharey=True, squeeze=False)
    for ax, (paired, title) in zip(axes[0], panels):
        paired_gaps(ax, paired, title=title)
        ax.legend(fontsize=7)
    return fig


def fixed_point_modes(axes, table, title: str = ""):
    """One panel per μ: grouped bars of how far each policy's steady action lies from LQR's, by actuator-ring
    mode (m = 2: the feed-forward against the forcing; m = 4: the alternating pattern), with the policy's steady
    cost per 150 steps against LQR's in the legend.

    ``axes``: a sequence of Axes, one per μ of ``table`` (:func:`hfrl.analysis.run_diagnostics.fixed_point_table`);
    returns it."""
    modes = sorted(int(c[4:]) for c in table.columns if c.startswith("du_m"))
    mus = list(dict.fromkeys(table["mu"]))
    if len(axes) != len(mus):
        raise ValueError(f"axes: need one per μ of the table ({len(mus)}), got {len(axes)}")
    labels = list(dict.fromkeys(table["policy"]))
    width = 0.8 / max(len(labels), 1)
    for ax, mu in zip(axes, mus):
        rows = table[table["mu"] == mu].set_index("policy")
        for i, label in enumerate(labels):
            x = np.arange(len(modes)) + (i - (len(labels) - 1) / 2) * width
            ax.bar(x, [rows.loc[label, f"du_m{m}"] for m in modes], width,
                   label=f"{label} ({rows.loc[label, 'minus_lqr_150']:+.4f})")
        ax.set_xticks(np.arange(len(modes)), [f"m = {m}" for m in modes])
        ax.set_title(f"μ = {mu:+.3f}")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7, title="return − LQR's per 150 steps", title_fontsize=7)
    axes[0].set_ylabel("|u − u_LQR| at the fixed point, by actuator mode")
    if title:
        axes[0].figure.suptitle(title)
    return axes


def handover_gap(ax, table, reference: str = "lqr", title: str = ""):
    """Per policy: the return of "the policy for the first k control steps, then the other controller" minus
    the other controller's alone, against k — mean over μ, band worst–best μ (above 0 = the policy's first k
    actions are worth more than the other controller's).

    ``table``: :func:`hfrl.analysis.run_diagnostics.handover_table` with the same ``reference``."""
    col = f"minus_{reference}"
    for label in dict.fromkeys(table["policy"]):
        rows = table[table["policy"] == label]
        (line,) = ax.plot(rows["k"], rows[f"{col}_mean"], marker="o", ms=3, label=label)
        ax.fill_between(rows["k"], rows[f"{col}_worst_mu"], rows[f"{col}_best_mu"], color=line.get_color(), alpha=0.15)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("k: control steps before the hand-over")
    ax.set_ylabel("return − the other controller's alone")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def headroom(ax, table, title: str = ""):
    """Per test μ: the gain above LQR of the planner (:func:`hfrl.analysis.planner.planned_test`, black) and of each
    policy (``gain_<policy>`` columns), on the same initial states.
    ``table``: :func:`hfrl.analysis.planner.headroom_table` (its ``mean`` row is left out here)."""
    rows = table[table["mu"] != "mean"]
    mu = rows["mu"].astype(float)
    ax.plot(mu, rows["planned_gain"], "k-o", ms=4, label="planner (open-loop optimum, LQR after it)")
    for c in [c for c in rows.columns if c.startswith("gain_")]:
        ax.plot(mu, rows[c], marker="o", ms=3, label=c[len("gain_"):])
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("μ")
    ax.set_ylabel("return − LQR's (same initial states)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def finetune_curves(ax, rows_by_label: dict, title: str = "",
                    ylabel: str = "validation return (first H control steps)"):
    """The fine-tuning stage's validation return (:mod:`hfrl.training.finetune`, ``finetune.csv``) over its iterations:
    one line per run, one colour per label. ``rows_by_label``: label → list of runs' row lists
    (:func:`hfrl.experiments.runner.read_finetune_rows`); ``ylabel``: what the validation return covers (the whole episode for
    runs with a late batch)."""
    for i, (label, runs_rows) in enumerate(rows_by_label.items()):
        for j, rows in enumerate(r for r in runs_rows if r):
            ax.plot([r["iteration"] for r in rows], [r["val_return"] for r in rows], color=f"C{i}", marker="o", ms=3,
                    lw=1, label=label if j == 0 else None)
    ax.set_xlabel("fine-tuning iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return ax


def planned_actions(axes, planned, mus=(0.0, -0.25), title: str = ""):
    """What the planner does differently from the controller it started from. ``axes[0]``: the cumulative
    return of the plan minus its start's over the control steps, one line per μ (mean over episodes).
    ``axes[1:]``: for each μ of ``mus``, the start's (upper 8 rows) and the plan's (lower 8 rows) actions of the
    first episode over the planned steps. ``planned``: :func:`hfrl.analysis.planner.planned_test`."""
    mu_all = [float(m) for m in planned["mu"]]
    d = np.cumsum(np.asarray(planned["step_rewards"]) - np.asarray(planned["start_step_rewards"]), axis=1)
    for i in np.argsort(mu_all):
        axes[0].plot(np.arange(1, d.shape[1] + 1), d[i], lw=1.2, label=f"μ = {mu_all[i]:+.4f}")
    axes[0].axvline(planned["plan_steps"], color="k", ls="--", lw=0.8)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("control step (dashed: end of the plan)")
    axes[0].set_ylabel("cumulative return − the start's")
    axes[0].set_title(title)
    axes[0].grid(alpha=0.3)
    for ax, m in zip(axes[1:], mus):
        i = mu_all.index(float(m))
        a0, a1 = np.asarray(planned["start_actions"][i]).T, np.asarray(planned["actions"][i]).T
        img = np.vstack([a0, np.full((1, a0.shape[1]), np.nan), a1])
        im = ax.imshow(img, aspect="auto", cmap="RdBu_r", vmin=-1, vmax=1, interpolation="nearest")
        ax.set_yticks([3.5, 12.5], ["start", "plan"])
        ax.set_xlabel("control step")
        ax.set_title(f"actions of the first episode, μ = {float(m):+.4f}")
    if len(axes) > 1:
        plt.colorbar(im, ax=list(axes[1:]), fraction=0.03, label="u_i")
    return axes


def table_markdown(df, floatfmt: str = "{:.2f}") -> str:
    """A DataFrame as a GitHub markdown table (no tabulate dependency)."""
    cols = list(df.columns)
    out = ["| " + " | ".join(str(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        cells = []
        for c in cols:
            v = row[c]
            if isinstance(v, (float, np.floating)):
                v = float(v)
                if not np.isfinite(v):
                    cells.append("")
                elif c in ("gs", "seeds", "seed", "case"):
                    cells.append(str(int(v)))
                elif c == "mu":  # a parameter value, not a measurement: fixed point, whatever floatfmt says
                    cells.append(f"{v:+.4f}")
                else:
                    cells.append(floatfmt.format(v))
            else:
                missing = v is None or (type(v).__name__ == "NAType")  # pandas' NA of a nullable column
                cells.append("" if missing else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def save_table(df, name: str, floatfmt: str = "{:.2f}") -> str:
    """Write figures/<name>.csv and figures/<name>.md (atomically) and return the markdown."""
    md = table_markdown(df, floatfmt)
    atomic_write(figures_dir() / f"{name}.csv", df.to_csv(index=False))
    atomic_write(figures_dir() / f"{name}.md", md + "\n")
    return md
