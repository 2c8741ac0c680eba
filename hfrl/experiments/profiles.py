"""Run profiles: three sizes of one computation, as explicit overrides of :class:`TrainConfig` (Table 4).

Every notebook's ``parameters`` cell has ``profile = "auto"``; :func:`resolve_profile` turns that into one
of three sizes of the same computation:

``smoke``
    Tiny sizes that exercise every code path; every notebook finishes in well under a minute on 2 CPU
    cores. Used by CI (``make test`` sets ``HFRL_PROFILE=smoke``). Results are meaningless.
``cpu``
    Real learning at laptop scale: a notebook takes at most about 15–30 minutes on a CPU. The default
    when no GPU is present.
``paper``
    The paper's full protocol (its Table 4: number of environments, steps, seeds...). The default on a
    CUDA machine.

``"auto"`` means: the environment variable ``HFRL_PROFILE`` if it is set (and non-empty), else ``paper``
when ``torch.cuda.is_available()`` and ``cpu`` otherwise. ``HFRL_PROFILE=auto`` is the same as leaving it
unset.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from typing import Any, Dict

import torch

from hfrl.training.config import TrainConfig

__all__ = ["PROFILES", "PROFILE_ENV_VAR", "PROFILE_OVERRIDES", "CASE_OVERRIDES", "resolve_profile", "make_config"]

#: The concrete profiles, smallest first.
PROFILES = ("smoke", "cpu", "paper")

#: Environment variable consulted by ``resolve_profile("auto")``.
PROFILE_ENV_VAR = "HFRL_PROFILE"


def resolve_profile(profile: str = "auto") -> str:
    """Return the concrete profile (``"smoke"``, ``"cpu"`` or ``"paper"``) for ``profile``.

    ``"auto"`` → ``$HFRL_PROFILE`` if set, else ``"paper"`` with CUDA available and ``"cpu"`` without.
    Raises ValueError for any other ``profile`` or an invalid ``HFRL_PROFILE`` value.
    """
    if profile in PROFILES:
        return profile
    if profile != "auto":
        raise ValueError(f"profile must be 'auto' or one of {PROFILES}, got {profile!r}")
    env = os.environ.get(PROFILE_ENV_VAR, "")
    if env not in ("", "auto"):
        if env not in PROFILES:
            raise ValueError(
                f"environment variable {PROFILE_ENV_VAR} must be one of {PROFILES} (or 'auto'/unset), got {env!r}"
            )
        return env
    return "paper" if torch.cuda.is_available() else "cpu"


#: The cpu profile's networks: small hypernetworks (z of 64 entries), the paper's target hidden width 256, and the
#: departures from Appendix B that docs/reproduction.md gives with their measured effect (SiLU, tanh output,
#: two-layer critics).
CPU_AGENT = dict(widths=(32, 64), blocks_per_stage=1, hidden=256, hidden_act="silu", actor_out="tanh",
                 fourier_features=32, kan_basis=4, critic_hidden_layers=2)

#: Each profile's overrides of the TrainConfig defaults (the defaults are the paper's Table 4), for case 1.
PROFILE_OVERRIDES: Dict[str, Dict[str, Any]] = {
    # Table 4 exactly: 1024 envs, B = 32768, buffer 4e6, 7.5e6 env steps, GS 2 (the Table 3 setting).
    "paper": dict(device="auto"),
    # Real learning on 2 CPU cores (one torch thread per run, a second thread for the critic step when a run is
    # alone). The extended algorithm: every value below besides the sizes and the budget departs from Table 4 /
    # Algorithm 1 for a measured reason (docs/reproduction.md, docs/experiments.md).
    "cpu": dict(num_envs=64, batch_size=256, gs=1, buffer_size=200_000, total_env_steps=288_000, eval_every=32_000,
                eval_episodes=10, test_episodes=4, num_threads=1, overlap_updates=True,
                reward_scale="none", reward_gain=10.0,  # critics see 10 × the raw reward, not ÷ the return std
                top_drop=2, n_step=1, obs_norm=False, weight_decay=0.0, tau=0.005, explore_noise=0.5, kappa=0.01,
                symmetry="equivariant", mu_flip=True,  # the case-1 symmetry group D4, group-averaged actor
                model_actor_steps=2,  # the actor's first 2 steps differentiated through the solver
                agent_kwargs=dict(CPU_AGENT, mu_dependent_init=0.1)),
    # ≤ 60 s, every code path: random phase, updates with both actor and critic steps, 2 evals, final test.
    "smoke": dict(num_envs=8, batch_size=32, buffer_size=4096, total_env_steps=8 * 40, eval_every=8 * 20,
                  random_fraction=0.25, episode_steps=16, burn_in=8, eval_episodes=2, test_episodes=1,
                  rollout_mu=(0.0,), rollout_steps=12, rollout_control_from=6,
                  agent_kwargs=dict(widths=(8, 16), blocks_per_stage=1, hidden=16, fourier_features=8, kan_basis=2,
                                    sn_init_iters=1)),
}

#: The tracking cases 2-3 (a reference to follow), where a profile's case-1 values differ: their references break
#: the symmetry (so no group, no μ flip); the shared start ρ = 0.1 cost every encoder 0.009-0.098 of test mean there,
#: so the paper's fully μ-dependent init; and a longer model return (K = 5) paid there (docs/experiments.md).
_CPU_TRACKING = dict(symmetry="none", mu_flip=False, model_actor_steps=5, agent_kwargs=dict(CPU_AGENT))
CASE_OVERRIDES: Dict[str, Dict[int, Dict[str, Any]]] = {"cpu": {2: _CPU_TRACKING, 3: _CPU_TRACKING}}

_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}


def _coerce(name: str, value: str):
    """Parse a ``--set field=value`` string into the field's type: as JSON where possible (else the plain string),
    a whole float for an int field as that int, an int for a float field as that float."""
    kind = str(_FIELDS[name].type)
    if kind == "str":
        return value
    try:
        v = json.loads(value)
    except json.JSONDecodeError:
        return value
    if isinstance(v, list) and kind.startswith("Tuple"):
        return tuple(float(m) for m in v)
    if "float" in kind and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if kind == "int" and isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def make_config(profile: str = "auto", **overrides) -> TrainConfig:
    """The validated TrainConfig of ``profile`` (``"auto"`` resolves as :func:`resolve_profile`): the Table 4
    defaults, then :data:`PROFILE_OVERRIDES` of the profile, then its :data:`CASE_OVERRIDES` for the run's case,
    then ``overrides`` — each layer's values replace the one below, except that ``agent_kwargs``/``env_kwargs``
    overrides are merged into the dicts below them. String values (``--set field=value``) are parsed into the
    field's type. What you set is what runs: an unknown field or an incompatible combination raises ValueError
    naming the fields."""
    profile = resolve_profile(profile)
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}; allowed: {sorted(_FIELDS)}")
    given = {k: (_coerce(k, v) if isinstance(v, str) else v) for k, v in overrides.items()}
    for key in ("mu_grid", "rollout_mu"):
        if isinstance(given.get(key), list):
            given[key] = tuple(given[key])
    kw = copy.deepcopy(PROFILE_OVERRIDES[profile])
    kw.update(copy.deepcopy(CASE_OVERRIDES.get(profile, {}).get(given.get("case", 1), {})))
    for k, v in given.items():
        kw[k] = {**kw.get(k, {}), **v} if k in ("agent_kwargs", "env_kwargs") and isinstance(v, dict) else v
    return TrainConfig(**kw).validate()
