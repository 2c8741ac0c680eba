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

__all__ = ["PROFILES", "PROFILE_ENV_VAR", "PROFILE_OVERRIDES", "ALGORITHM_OVERRIDES", "DEFAULT_ALGORITHM",
           "CASE_OVERRIDES", "resolve_profile", "make_config", "algorithm_differences"]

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


#: Each profile's sizes and budget: what changes with the machine (the defaults are the paper's Table 4).
PROFILE_OVERRIDES: Dict[str, Dict[str, Any]] = {
    # Table 4 exactly: 1024 envs, B = 32768, buffer 4e6, 7.5e6 env steps, GS 2 (the Table 3 setting).
    "paper": dict(device="auto"),
    # Real learning on 2 CPU cores (one torch thread per run, a second thread for the critic step when a run is
    # alone): 64 envs, B 256, GS 1, 2.88e5 env steps, small hypernetworks (z of 64 entries) with the paper's target
    # hidden width 256.
    "cpu": dict(num_envs=64, batch_size=256, gs=1, buffer_size=200_000, total_env_steps=288_000, eval_every=32_000,
                eval_episodes=10, test_episodes=4, num_threads=1, overlap_updates=True,
                agent_kwargs=dict(widths=(32, 64), blocks_per_stage=1, hidden=256, fourier_features=32, kan_basis=4)),
    # ≤ 60 s, every code path: random phase, updates with both actor and critic steps, 2 evals, final test.
    "smoke": dict(num_envs=8, batch_size=32, buffer_size=4096, total_env_steps=8 * 40, eval_every=8 * 20,
                  random_fraction=0.25, episode_steps=16, burn_in=8, eval_episodes=2, test_episodes=1,
                  rollout_mu=(0.0,), rollout_steps=12, rollout_control_from=6,
                  agent_kwargs=dict(widths=(8, 16), blocks_per_stage=1, hidden=16, fourier_features=8, kan_basis=2,
                                    sn_init_iters=1)),
}

#: The algorithms, on top of a profile's sizes: ``paper`` is Algorithm 1 with Table 4's choices; ``extended`` the
#: additions that took the cpu profile to LQR's level, each for a measured reason (docs/reproduction.md,
#: docs/experiments.md).
ALGORITHM_OVERRIDES: Dict[str, Dict[str, Any]] = {
    "paper": {},
    "extended": dict(reward_scale="none", reward_gain=10.0,  # critics see 10 × the raw reward, not ÷ the return std
                     top_drop=2, n_step=1, obs_norm=False, weight_decay=0.0, tau=0.005, explore_noise=0.5,
                     kappa=0.01, symmetry="equivariant", mu_flip=True,  # the case-1 symmetry group D4
                     model_actor_steps=2,  # the actor's first 2 steps differentiated through the solver
                     agent_kwargs=dict(hidden_act="silu", actor_out="tanh", critic_hidden_layers=2,
                                       mu_dependent_init=0.1)),
}

#: The algorithm a profile runs unless ``algorithm`` is given: ``smoke`` exercises Algorithm 1 as the paper states
#: it, ``cpu`` the extended algorithm (what its committed figures show), ``paper`` the paper's.
DEFAULT_ALGORITHM = {"smoke": "paper", "cpu": "extended", "paper": "paper"}

#: The tracking cases 2-3 (a reference to follow), where the extended algorithm's case-1 values differ: their
#: references break the symmetry (so no group, no μ flip); the shared start ρ = 0.1 cost every encoder 0.009-0.098
#: of test mean there, so the paper's fully μ-dependent init; and a longer model return (K = 5) paid there
#: (docs/experiments.md). A case's ``agent_kwargs`` replace the algorithm's.
_TRACKING = dict(symmetry="none", mu_flip=False, model_actor_steps=5,
                 agent_kwargs=dict(hidden_act="silu", actor_out="tanh", critic_hidden_layers=2))
CASE_OVERRIDES: Dict[str, Dict[int, Dict[str, Any]]] = {"extended": {2: _TRACKING, 3: _TRACKING}}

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


def _merged(kw: Dict[str, Any], layer: Dict[str, Any]) -> Dict[str, Any]:
    """``kw`` with ``layer``'s values; ``agent_kwargs``/``env_kwargs`` dicts merged key by key."""
    out = dict(kw)
    for k, v in layer.items():
        out[k] = {**out.get(k, {}), **v} if k in ("agent_kwargs", "env_kwargs") and isinstance(v, dict) else v
    return out


def make_config(profile: str = "auto", **overrides) -> TrainConfig:
    """The validated TrainConfig of ``profile`` (``"auto"`` resolves as :func:`resolve_profile`): the Table 4
    defaults, then the profile's sizes (:data:`PROFILE_OVERRIDES`), then the algorithm's choices
    (:data:`ALGORITHM_OVERRIDES`; ``algorithm`` defaults to :data:`DEFAULT_ALGORITHM` of the profile) with its
    :data:`CASE_OVERRIDES` for the run's case, then ``overrides`` — each layer's values replace the ones below,
    except that ``agent_kwargs``/``env_kwargs`` are merged key by key. String values (``--set field=value``) are
    parsed into the field's type. What you set is what runs: an unknown field or an incompatible combination
    raises ValueError naming the fields."""
    profile = resolve_profile(profile)
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}; allowed: {sorted(_FIELDS)}")
    given = {k: (_coerce(k, v) if isinstance(v, str) else v) for k, v in overrides.items()}
    for key in ("mu_grid", "rollout_mu"):
        if isinstance(given.get(key), list):
            given[key] = tuple(given[key])
    algorithm = given.setdefault("algorithm", DEFAULT_ALGORITHM[profile])
    if algorithm not in ALGORITHM_OVERRIDES:
        raise ValueError(f"TrainConfig.algorithm={algorithm!r} is invalid; allowed: one of {tuple(ALGORITHM_OVERRIDES)}")
    choices = {**ALGORITHM_OVERRIDES[algorithm], **CASE_OVERRIDES.get(algorithm, {}).get(given.get("case", 1), {})}
    kw = _merged(_merged(copy.deepcopy(PROFILE_OVERRIDES[profile]), copy.deepcopy(choices)), given)
    return TrainConfig(**kw).validate()


def algorithm_differences(profile: str = "cpu", case: int = 1) -> Dict[str, Any]:
    """Every field (``agent_kwargs.key`` for the network's) in which the extended algorithm differs from the paper's
    at ``profile`` and ``case``: {field: (paper value, extended value)}."""
    a = make_config(profile, algorithm="paper", case=case).to_dict()
    b = make_config(profile, algorithm="extended", case=case).to_dict()
    out: Dict[str, Any] = {}
    for k in sorted(a):
        if k == "algorithm" or a[k] == b[k]:
            continue
        if k in ("agent_kwargs", "env_kwargs"):
            out.update({f"{k}.{sub}": (a[k].get(sub), b[k].get(sub)) for sub in sorted(set(a[k]) | set(b[k]))
                        if a[k].get(sub) != b[k].get(sub)})
        else:
            out[k] = (a[k], b[k])
    return out
