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

import dataclasses
import json
import os
from typing import Any, Dict

from hfrl.training.config import TrainConfig

__all__ = ["PROFILES", "PROFILE_ENV_VAR", "PROFILE_OVERRIDES", "resolve_profile", "make_config"]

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
    import torch  # deferred: importing this module should not cost a torch import

    return "paper" if torch.cuda.is_available() else "cpu"


#: Profile overrides of the TrainConfig defaults (the defaults are the paper's Table 4).
PROFILE_OVERRIDES: Dict[str, Dict[str, Any]] = {
    # Table 4 exactly: 1024 envs, B = 32768, buffer 4e6, 7.5e6 env steps, GS 2 (the Table 3 setting).
    "paper": dict(device="auto"),
    # Two CPU cores, one torch thread per run (2 threads on a shared 2-core machine were measured 50× slower:
    # oversubscription); a hypernetwork run takes 12–14 min two side by side (AMD EPYC, session 22; 8–9 min on a
    # quieter day in session 23), `concat` ≈ 2.
    # Small hypernetworks (z of 64 entries), the paper's target hidden width 256.
    # Measured departures from Table 4 (issue 4; docs/what-we-tried.md, test means over the 9 test μ):
    # * critics see 10 × the raw reward (reward_scale "none", reward_gain 10) instead of ÷ the return std
    #   (≈ 0.5 × raw): Adam moves the critic by amounts that do not scale with the rewards, so tiny rewards
    #   left the controlled-state values in its noise (concat −3.29 → −0.90, plain TD3 −0.68 → −0.54);
    # * GS 1, B 256, 384k env steps (288k since session 22) instead of GS 2, B 1024, 192k: as many updates
    #   (6000) over twice the env steps, each on a quarter of the samples; with GS 2 / B 1024 runs drifted late
    #   (eval −0.53 → −1.02 at 256k steps);
    # * TQC drops the top 2 of the 50 pooled atoms, not 5: with 5 a run collapsed in its last eval
    #   (−0.45 → −0.82; top 0 / 2: test −0.553 / −0.555);
    # * SiLU hidden layers in the generated networks (ReLU in the paper): smooth critics resolve the nearly
    #   quadratic Q of this regulator problem better (−0.570 vs −0.664 here; plain TD3 3 seeds −0.53 vs −0.68);
    # * 1-step returns, no observation normalisation, no weight decay, Polyak τ 0.005, exploration 0.1 — each
    #   within seed noise alone (−0.57 → −0.59 … −0.65 when put back one at a time), together they took the
    #   mlp hypernetwork from −0.88 (3 seeds, old profile) to ≈ −0.56;
    # * tanh actor output instead of softsign: softsign(x) reaches ±0.99 only at |x| = 99, so the policy never
    #   saturated (LQR is saturated 4.6 % of the time, in the first control steps) and lost ≈ 0.02 per episode
    #   in the transient; with tanh it matches LQR there. Together with the paper's hidden width 256 (was
    #   128): mlp −0.548 / −0.536 → −0.508 / −0.495 (s0 / s1), concat −0.575 / −0.621 → −0.507 / −0.518.
    # * quantile-Huber κ = 0.01 instead of 1 (critic units, i.e. 10⁻³ raw): with κ = 1 the chaotic states' TD
    #   errors (≈ 0.1–1) drove the critics' updates and the near-target errors (≈ 10⁻³) barely moved them;
    #   κ = 0.01 makes every error above 0.01 pull with the same force. concat 4 seeds −0.524 → −0.498, mlp
    #   s0 −0.508 → −0.497 (κ = 0.001: as 0.01);
    # * symmetry "equivariant" (hfrl.training.symmetry): replay augmentation with the 4-element symmetry group of case 1
    #   and the group-averaged actor; concat with κ 0.01, 4 seeds −0.498 → −0.491, seed spread 0.011 → 0.006;
    # * exploration noise 0.3 instead of 0.1: larger action contrasts for the critics to fit near the target;
    #   concat (κ 0.01, equivariant) s0 / s1 −0.495 / −0.489 → −0.488 / −0.486 (0.2) → −0.485 / −0.485 (0.3).
    #   Not higher (session 7): 0.5 helps concat (−0.4826 / −0.4825) but not the hypernetworks (s0: mlp −0.4904
    #   → −0.4927, kan −0.4930 → −0.4957, slightly worse, within their seed spread); per-env stds U[0.05, 0.8]
    #   (explore_noise_min) give concat −0.4835 / −0.4818 but mlp / kan s0 −0.508 / −0.510, the eval drifting late.
    # * mu_flip (session 8): the D4 symmetry group, whose other four elements map μ to −μ, so each transition
    #   also trains the policy at −μ and the actor is averaged over all 8 elements; together with
    #   agent_kwargs.mu_dependent_init 0.1 (every μ's generated network starts from one shared network, the
    #   μ-dependent part at 0.1 × its scale): s0 mlp −0.4904 → −0.4866, kan −0.4930 → −0.4873 (μ = −0.25:
    #   −0.040 → −0.009); alone each gave 0.0006–0.0019 (mlp flip −0.4898, mlp / kan ρ 0.1 −0.4890 / −0.4911);
    #   concat (no heads, flip only) −0.4852 → −0.4850.
    # Kept at Table 4: actor and critic lr 3·10⁻⁴. 6·10⁻⁴ (session 12, seeds 0 / 1) helps the mlp hypernetwork
    #   (−0.4866 / −0.4859 → −0.4848 / −0.4848) but costs concat (−0.4850 / −0.4843 → −0.4883 / −0.4886), and
    #   every policy is compared at one setting.
    # Also kept (session 14): γ 0.99 (0.995: every per-μ gap within 0.0005) and actor_q "critic1" ("mean", TQC's
    #   objective, gains 0.0003-0.0010 for every policy; adopting it means retraining all 24 cpu runs).
    #   Session 15: actor_q "target" (the Polyak-averaged critics): 4 seeds concat −0.4846 → −0.4842, mlp −0.4860 →
    #   −0.4869, and concat 0.05-0.06 worse in cases 2-3 (docs/what-we-tried.md).
    #   Session 16: exploration 0.5 with plain critics — concat, or a generated actor with plain_part "critics" —
    #   is level with LQR at 8 (concat, mlp; worse at μ = 0) or all 9 (fourier, kan) test μ over four seeds, but
    #   the generated critics do not gain from it (session 9), so the profile, whose encoders generate their
    #   critics as the paper's do, keeps 0.3.
    #   Session 17: on the wide test (sweep.wide_test, 64 states per μ) those are worse than LQR at 5-6 of 9 μ, and
    #   this profile's policies at 7-9; for concat at exploration 0.5, lr 1.5e-4, 2 × the env steps and a buffer of
    #   1e5 or 4e5 were all worse (docs/what-we-tried.md). agent_kwargs.critic_hidden_layers 2 (deeper critics,
    #   generated or plain) took the mlp hypernetwork above LQR on the mean of both tests (seeds 0 / 1: wide-test
    #   gap −0.0066 → +0.0009; final test −0.4866 / −0.4859 → −0.4808 / −0.4803) at ≈ 19 min a run.
    #   Session 22: early_share 0.25 (a quarter of each batch from the episodes' first 25 control steps) moved the
    #   mlp hypernetwork's gain to the outer μ (+0.001 at |μ| ≥ 0.225) and cost the inner μ 0.0001-0.0005
    #   (seeds 0 / 1, wide test), so sampling stays uniform.
    #   Session 23: log-cost critics (critic_log_floor 0.01 / 1) were worse at every μ (mlp seeds 0 / 1, wide-test
    #   mean gap +0.0016 → −0.0017 / −0.0021, the steady state 5-51·10⁻⁴ below LQR), so the critics learn returns.
    # * critic_hidden_layers 2 (session 18; Table 5 has one hidden layer per critic): two hidden layers of 256 in
    #   every critic, generated or plain. Four seeds each on the wide test, mean gap to LQR (notebook 03): mlp
    #   +0.0002, fourier −0.0001, kan +0.0005, concat −0.0039; with one layer −0.0062, −0.0073, −0.0067, −0.0045. It
    #   doubles a hypernetwork run's time (≈ 10 → 19-20 min, two side by side) and adds a 256 × 256 head per
    #   generated critic, so the parameter counts are no longer Table 5's (the paper profile keeps 1).
    # * explore_noise 0.5 (session 20; 0.3 before): with the deeper critics it took the wide-test gap of mlp from
    #   +0.0002 to +0.0015 (4 seeds, nowhere worse than LQR beyond 2 SE), fourier / kan to +0.0009 / +0.0013
    #   (session 18, docs/what-we-tried.md). Exploration 0.7, 3-layer critics, B 512, n-step 3 and less target
    #   smoothing did not go further (session 19). Notebook 03's 16 runs were retrained with it in session 20.
    # * 288k env steps instead of 384k (session 22; 4500 updates): the cosine schedule anneals sooner, and a
    #   hypernetwork run takes 12-14 min two side by side instead of 18-23 (issue 4 asks ≤ 15). mlp four seeds on
    #   the wide test: mean gap to LQR +0.0015 → +0.0012; 576k (1.5 ×) was clearly worse (−0.0012, evals drifting
    #   after 320-352k while the lr was still high). Sharing the critics' hidden layer (critic_shared_hidden) was
    #   as fast but cost 0.0008 (session 21, docs/what-we-tried.md).
    # * model_actor_steps 5 (sessions 25 / 28, adopted in session 29; not in the paper, whose Algorithm 1 is
    #   model-free): the actor maximises the 5-step return of the env's own solver under π plus γ⁵ Q there, so the
    #   first 5 steps' action gradient comes from the model, not from the critics, whose action gradient is poor in
    #   the transient. Critics, replay and updates are Algorithm 1's. Four seeds of every encoder, wide test, mean gap
    #   to LQR: mlp +0.0012 → +0.0031, fourier +0.0004 → +0.0028, kan +0.0011 → +0.0038 (fourier / kan at or above LQR
    #   at all 9 μ), concat −0.0004 → −0.0014; in cases 2-3 (seed 0) mlp / kan gained 0.029-0.044 (case 2) and
    #   0.018-0.030 (case 3), concat 0.014 / 0.020, and their final-test means passed LQR's (docs/what-we-tried.md).
    #   12-14 min a run two side by side in session 28, as before (20-28 min on session 29's slower VM).
    #   `model_actor_steps=0` gives session 28's model-free profile.
    # * model_actor_steps 2 instead of 5 (session 35): the actor's six policy passes per update (8 symmetry images
    #   each) become three, so a run is 1.30 × faster (benchmarks/full_run.py alone: 336 against 258
    #   env-steps/s), 14.2-16.2 min two side by side (four seeds) against 18-29 min for K = 5 on this VM (sessions 33-35).
    #   Seeds 0 / 1 on the wide test, worse / level / better than LQR and mean gap, K = 5 → 2: mlp 0/4/5 +0.0031 →
    #   0/4/5 +0.0030, fourier 0/3/6 +0.0024 → 0/4/5 +0.0023; final-test means −0.4795 → −0.4791 (mlp), −0.4802 →
    #   −0.4798 (fourier). `model_actor_steps=5` gives the profile of sessions 29-34. Cases 2-3 keep K = 5
    #   (TRACKING_MODEL_ACTOR_STEPS).
    # * overlap_updates (sessions 38-39): a run alone uses the second core for its critic step and half of the
    #   twin critics' passes — bit for bit the same training, 1.25-1.33 × faster alone (benchmarks/full_run.py
    #   --alternate; session 38's critic step alone there: 1.09-1.20); runs alone took 13.2-14.0 min (session 39).
    #   The process executor turns it off when it runs two or more trainings side by side (one core each).
    "cpu": dict(num_envs=64, batch_size=256, gs=1, buffer_size=200_000, total_env_steps=288_000, eval_every=32_000,
                eval_episodes=10, test_episodes=4, num_threads=1, overlap_updates=True,
                reward_scale="none", reward_gain=10.0, top_drop=2, n_step=1, obs_norm=False, weight_decay=0.0,
                tau=0.005, explore_noise=0.5, kappa=0.01, symmetry="equivariant", mu_flip=True, model_actor_steps=2,
                agent_kwargs=dict(widths=(32, 64), blocks_per_stage=1, hidden=256, hidden_act="silu", actor_out="tanh",
                                  fourier_features=32, kan_basis=4, mu_dependent_init=0.1, critic_hidden_layers=2)),
    # ≤ 60 s, every code path: random phase, updates with both actor and critic steps, 2 evals, final test.
    "smoke": dict(num_envs=8, batch_size=32, buffer_size=4096, total_env_steps=8 * 40, eval_every=8 * 20,
                  random_fraction=0.25, episode_steps=16, burn_in=8, eval_episodes=2, test_episodes=1,
                  rollout_mu=(0.0,), rollout_steps=12, rollout_control_from=6,
                  agent_kwargs=dict(widths=(8, 16), blocks_per_stage=1, hidden=16, fourier_features=8, kan_basis=2,
                                    sn_init_iters=1)),
}


#: ``model_actor_steps`` of a profile in cases 2-3 (tracking), where it differs from the profile's (case 1's) K.
#: Session 35: with K = 2 instead of 5 the final-test means fell in case 2 (MLP seeds 0 / 1 −0.6161 / −0.6157 →
#: −0.6370 / −0.6278, `concat` −0.6248 / −0.6258 → −0.6306 / −0.6327; LQR −0.6208) and in case 3 (`concat`
#: −0.4952 / −0.4926 → −0.5098 / −0.5067), while case 1 kept its wide-test bar; so cases 2-3 keep K = 5.
TRACKING_MODEL_ACTOR_STEPS = {"cpu": 5}


def _coerce(name: str, value: str):
    """Parse a ``--set field=value`` string into the field's type (JSON first, then plain string)."""
    try:
        v = json.loads(value)
    except json.JSONDecodeError:
        v = value
    if name in ("mu_grid", "rollout_mu") and isinstance(v, list):
        v = tuple(float(m) for m in v)
    if name in ("actor_lr", "critic_lr", "gamma", "tau", "weight_decay", "policy_noise", "noise_clip",
                "explore_noise", "explore_noise_min", "explore_noise_final", "random_fraction", "lr_final_fraction", "max_grad_norm", "reward_gain",
                "kappa", "critic_log_floor", "finetune_lr") and isinstance(v, int) \
            and not isinstance(v, bool):
        v = float(v)
    if name in ("total_env_steps", "buffer_size", "batch_size", "eval_every") and isinstance(v, float) and v.is_integer():
        v = int(v)
    return v


def make_config(profile: str = "auto", **overrides) -> TrainConfig:
    """The validated TrainConfig of ``profile`` (``"auto"`` resolves as :func:`resolve_profile`) with field
    ``overrides``. ``agent_kwargs``/``env_kwargs`` overrides are merged into the profile's dicts. String values
    (from ``--set field=value``) are parsed as JSON where possible. Unknown fields raise ValueError. A profile's
    ``symmetry`` holds for case 1 only: with another ``case`` it becomes "none" unless ``symmetry`` is given; its
    ``mu_flip`` likewise becomes False without a symmetry or with ``sampling`` other than "uniform", and its
    ``agent_kwargs.mu_dependent_init`` is dropped (the default ρ = 1) for another ``case`` unless it is given, and its
    ``model_actor_steps`` becomes :data:`TRACKING_MODEL_ACTOR_STEPS`'s for another ``case`` unless it is given."""
    profile = resolve_profile(profile)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown TrainConfig field(s) {unknown}; allowed: {sorted(names)}")
    kw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in PROFILE_OVERRIDES[profile].items()}
    given_agent = set()  # agent_kwargs keys set explicitly
    for k, v in overrides.items():
        if isinstance(v, str) and k not in ("encoder", "critic", "device", "dtype", "reward_scale", "autocast", "sampling",
                                                 "compile_agent", "compile_backend", "symmetry", "actor_q",
                                                 "reward_mu_weight"):
            v = _coerce(k, v)
        if k in ("agent_kwargs", "env_kwargs") and isinstance(v, dict):
            kw[k] = {**kw.get(k, {}), **v}
            given_agent |= set(v) if k == "agent_kwargs" else set()
        else:
            kw[k] = v
    for key in ("mu_grid", "rollout_mu"):
        if isinstance(kw.get(key), list):
            kw[key] = tuple(kw[key])
    if kw.get("case", 1) != 1:  # a profile's settings are case 1's; in the tracking cases three differ unless given
        if "symmetry" not in overrides:
            kw["symmetry"] = "none"  # the references break the symmetry; an explicit one is checked
        if "mu_dependent_init" in (kw.get("agent_kwargs") or {}) and "mu_dependent_init" not in given_agent:
            # the shared start (ρ < 1) cost every encoder 0.009-0.098 of test mean in cases 2-3 (notebook 04,
            # session 12); ρ = 1 is the paper's fully μ-dependent init
            kw["agent_kwargs"] = {k: v for k, v in kw["agent_kwargs"].items() if k != "mu_dependent_init"}
        if "model_actor_steps" not in overrides and profile in TRACKING_MODEL_ACTOR_STEPS:
            kw["model_actor_steps"] = TRACKING_MODEL_ACTOR_STEPS[profile]  # a longer model return pays there
    if "mu_flip" not in overrides and kw.get("mu_flip") and (kw.get("symmetry", "none") == "none"
                                                            or kw.get("sampling", "uniform") != "uniform"):
        kw["mu_flip"] = False  # a profile's mu_flip needs its symmetry and uniform sampling; an explicit one is checked
    if "model_actor_steps" not in overrides and kw.get("critic_log_floor") is not None:
        kw["model_actor_steps"] = 0  # a profile's model return needs return critics; an explicit one is checked
    return TrainConfig(**kw).validate()
