"""Statistics of results over seeds and test episodes (paper Tables 2–3 and their comparison with LQR, §3).

* :func:`mean_ci` — mean and Student-t confidence half-width over seeds.
* :func:`summary_table` — the paper-style summary per group (Tables 2/3).
* :func:`paired_lqr_gaps`, :func:`paired_wide`, :func:`paired_counts` — each policy's return minus LQR's on the
  same test episodes, with standard errors and worse / level / better classes.
* :func:`verdict` — a plain-language comparison of every group with LQR and with ``concat``.
"""

from __future__ import annotations

from math import sqrt
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import pandas as pd

__all__ = ["mean_ci", "summary_table", "paired_lqr_gaps", "paired_wide", "paired_counts", "verdict"]


def mean_ci(values, confidence: float = 0.95):
    """Mean and half-width of a Student-t confidence interval over seeds (0 for a single value)."""
    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return float(v.mean()) if v.size else float("nan"), 0.0

    # t quantiles for small samples (two-sided 95 %), avoiding a scipy dependency
    t95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    if confidence != 0.95:
        raise ValueError("confidence: only 0.95 is supported")
    if v.size in t95:
        t = t95[v.size]
    else:  # Cornish–Fisher expansion of the t quantile (2.2254 vs 2.2281 at df = 10, closer beyond)
        z, df = 1.959964, v.size - 1
        t = z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
    return float(v.mean()), float(t * v.std(ddof=1) / sqrt(v.size))


def summary_table(table, group_by: Sequence[str] = ("encoder", "gs"), baselines: Optional[Mapping[str, Any]] = None,
                  paper: Optional[Mapping[Any, tuple]] = None):
    """Paper-style summary (Tables 2/3): per group — seeds, training time (summed over seeds, like Table 3),
    final train / eval return (mean ± σ over seeds), test range [min, max] over seeds and μ, test σ (σ over the
    per-μ test means, averaged over seeds), each seed's test mean (``test_mean_per_seed``, "s0 / s1 / …" in seed
    order, 4 decimals: the gaps between policies are 10⁻³); baseline rows (test columns only); paper values in
    adjacent columns when ``paper`` maps the group key to a TABLE2/TABLE3 tuple."""
    mu_cols = [c for c in table.columns if c.startswith("test_mu_")]
    rows = []
    done = table[table["status"] == "complete"] if "status" in table else table
    for key, g in done.groupby(list(group_by), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        r = {"policy": f"{g['encoder'].iloc[0]}-{g['critic'].iloc[0]}"}
        r.update(zip(group_by, key))
        r["seeds"] = len(g)
        r["time_s"] = float(g["train_wall_s"].sum())
        r["final_train"] = float(g["final_train"].mean())
        r["final_train_sd"] = float(g["final_train"].std(ddof=0))
        r["final_eval"] = float(g["final_eval"].mean())
        r["final_eval_sd"] = float(g["final_eval"].std(ddof=0))
        per_mu = g[mu_cols].to_numpy(dtype=float)
        r["test_min"], r["test_max"] = float(per_mu.min()), float(per_mu.max())
        r["test_mean"] = float(per_mu.mean())
        r["test_sd"] = float(per_mu.std(axis=1).mean())
        by_seed = np.argsort(g["seed"].to_numpy(), kind="stable") if "seed" in g else np.arange(len(g))
        r["test_mean_per_seed"] = " / ".join(f"{v:.4f}" for v in per_mu.mean(axis=1)[by_seed])
        pk = key if len(key) > 1 else key[0]
        if paper is not None and pk in paper:
            p = paper[pk]
            r.update(paper_time=p[0], paper_final_train=p[1], paper_final_eval=p[3], paper_test_min=p[5],
                     paper_test_max=p[6], paper_test_sd=p[7])
        rows.append(r)
    for name, t in (baselines or {}).items():
        per_mu = np.asarray(t["per_mu_mean"], dtype=float)
        # no "seeds": a baseline is not trained, so the column stays blank for it (0 read as "no runs")
        rows.append({"policy": name, "test_min": float(per_mu.min()), "test_max": float(per_mu.max()),
                     "test_mean": float(per_mu.mean()), "test_sd": float(per_mu.std())})
    return pd.DataFrame(rows)


def paired_lqr_gaps(tests: Mapping[str, Sequence[Mapping[str, Any]]], lqr: Mapping[str, Any], z: float = 2.0):
    """Per policy and test μ, the test return minus LQR's *on the same episodes* (the final test's fixed seeds
    give every policy and baseline the same initial states), with its standard error.

    ``tests``: policy name → the ``test.json`` dicts of its seeds; ``lqr``: LQR's test dict. For each μ and episode e
    the difference d_e = mean over seeds of R_s,e − L_e; ``gap`` = mean_e d_e, ``se`` = sd_e(d_e)/√E (NaN for one
    episode). ``vs_lqr`` is "worse" / "better" where the gap lies more than ``z`` standard errors below / above 0, else
    "level" (a difference the test episodes cannot resolve). Pairing removes the spread of the initial states, which
    dominates the per-μ means: LQR's mean at μ = −0.225 is −0.789 over the 4 test states of the ``cpu`` profile and
    −0.610 over 16 others, while a policy's gap to LQR moved by 0.006–0.024 (measured 2026-12-16, 617037c). ValueError
    if a test was not run on LQR's episodes. ``z`` is kept in ``.attrs["z"]``.
    """
    if not np.isfinite(z) or z <= 0:
        raise ValueError(f"z must be a positive number of standard errors, got {z!r}")
    L = np.asarray(lqr["returns"], dtype=float)  # (μ, E)
    rows = []
    for name, seeds in tests.items():
        seeds = [t for t in seeds if t is not None]
        if not seeds:
            continue
        for t in seeds:
            for key in ("test_mu", "episodes_per_mu", "seed"):
                if t[key] != lqr[key]:
                    raise ValueError(f"tests[{name!r}]: {key} {t[key]!r} differs from LQR's {lqr[key]!r}; a paired "
                                     "comparison needs the same test episodes")
        d = np.mean([np.asarray(t["returns"], dtype=float) for t in seeds], axis=0) - L  # (μ, E)
        E = d.shape[1]
        for m, dm in zip(lqr["test_mu"], d):
            gap = float(dm.mean())
            se = float(dm.std(ddof=1) / np.sqrt(E)) if E > 1 else float("nan")
            cls = "n/a" if not np.isfinite(se) else ("worse" if gap < -z * se else "better" if gap > z * se
                                                      else "level")
            rows.append({"policy": name, "mu": float(m), "seeds": len(seeds), "episodes": E, "gap": gap, "se": se,
                         "vs_lqr": cls})
    out = pd.DataFrame(rows, columns=["policy", "mu", "seeds", "episodes", "gap", "se", "vs_lqr"])
    out.attrs["z"] = float(z)
    return out


def paired_wide(paired, order: Sequence[str]):
    """The :func:`paired_lqr_gaps` frame as one row per policy (in ``order``, those present) and one column per
    test μ, each cell "gap ± se (class)"."""
    wide = paired.assign(cell=[f"{g:+.4f} ± {se:.4f} ({v})"
                               for g, se, v in zip(paired["gap"], paired["se"], paired["vs_lqr"])])
    wide = wide.pivot(index="policy", columns="mu", values="cell").reindex(
        [n for n in order if n in set(paired["policy"])])
    wide.columns = [f"μ = {m:+.4f}" for m in wide.columns]
    return wide.reset_index()


def verdict(table, baselines: Mapping[str, Any], policy_col: str = "encoder", paired=None) -> str:
    """Plain-language comparison of every trained group with LQR (per test μ) and of the hypernetwork
    encoders with the ``concat`` (no-hypernetwork) policy, from the numbers in ``table``; with ``paired`` (the
    :func:`paired_lqr_gaps` frame) also how many μ are worse / level / better beyond its standard errors."""
    mu_cols = [c for c in table.columns if c.startswith("test_mu_")]
    done = table[table["status"] == "complete"] if "status" in table else table
    if done.empty or "lqr" not in baselines:
        return "No completed runs (or no LQR baseline) to compare yet."
    lqr = dict(zip([f"test_mu_{m:+.4f}" for m in baselines["lqr"]["test_mu"]], baselines["lqr"]["per_mu_mean"]))
    unc = float(np.mean(baselines["uncontrolled"]["per_mu_mean"])) if "uncontrolled" in baselines else None
    lines = []
    means = {}
    for name, g in done.groupby(policy_col, sort=False):
        per_mu = g[mu_cols].mean()
        means[name] = float(per_mu.mean())
        wins = sum(per_mu[c] >= lqr[c] for c in mu_cols)
        gap = float((per_mu - np.array([lqr[c] for c in mu_cols])).mean())
        # 4 decimals: what is left between the policies and LQR is 0.001-0.005
        lines.append(f"- {name}: mean test return {means[name]:.4f} vs LQR {np.mean(list(lqr.values())):.4f}"
                     f"{'' if unc is None else f' (uncontrolled {unc:.3f})'}; at least as good as LQR at "
                     f"{wins}/{len(mu_cols)}"
                     f" test μ (mean gap {gap:+.4f}){_paired_counts(paired, name)}.")
    beat = [n for n in means if n != "concat" and means[n] >= np.mean(list(lqr.values()))]
    lines.append(f"- Encoders that match or beat LQR on the mean test return: {', '.join(beat) if beat else 'none'}.")
    if "concat" in means:
        better = [n for n in means if n != "concat" and means[n] > means["concat"]]
        lines.append(f"- Hypernetwork encoders better than `concat` (no hypernetwork, {means['concat']:.4f}): "
                     f"{', '.join(better) if better else 'none'}.")
    return "\n".join(lines)


def paired_counts(paired):
    """The :func:`paired_lqr_gaps` frame summarised per policy (in order of appearance): at how many test μ it is
    worse / level / better than LQR beyond the frame's ``z`` standard errors (``n/a``: a single test episode,
    no standard error), and its mean gap over μ."""
    classes = ("worse", "level", "better", "n/a")  # n/a: one test episode, no standard error
    if paired.empty:  # no completed run
        return pd.DataFrame(columns=["policy", *classes, "mean_gap"])
    rows = [{"policy": name, **{k: int((g["vs_lqr"] == k).sum()) for k in classes}, "mean_gap": float(g["gap"].mean())}
            for name, g in paired.groupby("policy", sort=False)]
    return pd.DataFrame(rows, columns=["policy", *classes, "mean_gap"])


def _paired_counts(paired, name) -> str:
    if paired is None or paired.empty or name not in set(paired["policy"]):
        return ""
    c = paired_counts(paired[paired["policy"] == name]).iloc[0]
    if c.worse + c.level + c.better == 0:  # every μ "n/a"
        return "; no standard error on one test episode"
    E = int(paired.loc[paired["policy"] == name, "episodes"].max())
    return (f"; on the same {E} episodes per μ, worse than LQR beyond {paired.attrs.get('z', 2.0):g} SE at {c.worse}, "
            f"level at {c.level}, better at {c.better}")

