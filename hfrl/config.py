"""Run profiles and repository paths.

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

Notebooks run from different working directories (JupyterLab: ``notebooks/``; papermill: wherever it
was started; nbmake in CI: the build folder), so they locate files with :func:`repo_root` and
:func:`figures_dir` rather than relative paths.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

__all__ = ["PROFILES", "PROFILE_ENV_VAR", "resolve_profile", "repo_root", "figures_dir", "TrainConfig",
           "make_config", "ENCODERS", "CRITICS", "CASES", "MU_TRAIN", "MU_TEST"]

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


def _is_repo_root(folder: Path) -> bool:
    return (folder / "pyproject.toml").is_file() and (folder / "hfrl" / "__init__.py").is_file()


def repo_root() -> Path:
    """The hfrl checkout: the folder holding ``pyproject.toml`` next to the ``hfrl/`` package.

    Looked up first from where ``hfrl`` is imported from (an editable install, or running inside the
    checkout), then from the current working directory and its parents. Raises FileNotFoundError if
    neither is inside a checkout (e.g. a regular, non-editable install used outside the repository).
    """
    package_parent = Path(__file__).resolve().parent.parent
    cwd = Path.cwd().resolve()
    for folder in (package_parent, cwd, *cwd.parents):
        if _is_repo_root(folder):
            return folder
    raise FileNotFoundError(
        f"cannot find the hfrl repository root (a folder with pyproject.toml and hfrl/__init__.py): "
        f"neither {package_parent} nor {cwd} or its parents qualifies; install hfrl editable "
        f"(pip install -e .) or run from inside the checkout"
    )


def figures_dir() -> Path:
    """``<repo root>/figures`` (or ``$HFRL_FIGURES_DIR``), created if missing; notebooks save their figures here
    under stable names. The notebook smoke tests point HFRL_FIGURES_DIR at the build folder so that CI and
    ``make test`` never overwrite the committed figures."""
    override = os.environ.get("HFRL_FIGURES_DIR")
    path = Path(override) if override else repo_root() / "figures"
    path.mkdir(parents=True, exist_ok=True)
    return path


# ============================================================================================================
# Training configuration (issue 4 §4; paper §2.4–2.5, Algorithm 1, Appendix A Table 4)
# ============================================================================================================
#: Values duplicated from hfrl.env / hfrl.hypernet so that importing the config costs no torch import.
ENCODERS = ("mlp", "fourier", "kan", "concat")
CRITICS = ("tqc", "td3")
CASES = (1, 2, 3)
MU_TRAIN: Tuple[float, ...] = tuple(round(-0.225 + 0.025 * k, 4) for k in range(19))
MU_TEST: Tuple[float, ...] = (-0.225, -0.15, -0.075, 0.0, 0.075, 0.15, 0.225, 0.1125, -0.25)
DTYPES = ("float32", "float64")
REWARD_SCALES = ("return", "reward", "none")
REWARD_MU_WEIGHTS = ("none", "lqr")
AUTOCAST = ("none", "bf16")
SAMPLING = ("uniform", "stratified")
COMPILE_MODES = ("none", "default", "reduce-overhead", "max-autotune")
SYMMETRIES = ("none", "augment", "equivariant")  # hfrl.symmetry
ACTOR_Q = ("critic1", "mean", "target")


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run depends on (environment, networks, algorithm, budget, evaluation).

    Counts of "env steps" are *transitions* summed over the parallel environments, as the paper counts its
    7.5·10⁶ budget (Table 2); one vectorised step of ``num_envs`` envs is ``num_envs`` env steps.
    Defaults are the paper's Table 4; :func:`make_config` gives the ``paper``/``cpu``/``smoke`` profiles.
    Call :meth:`validate` (``make_config`` does) — bad values raise ValueError naming the field.
    """

    # ---- environment (§2.1, §2.4)
    case: int = 1
    num_envs: int = 1024
    mu_grid: Tuple[float, ...] = MU_TRAIN
    episode_steps: int = 250
    burn_in: int = 100
    staggered: bool = True
    # training envs only: truncate episodes after this many control steps (None: episode_steps, the paper);
    # rewards keep the 1/(2·episode_steps) scale and every evaluation runs full episode_steps episodes
    # (metrics.csv's train_return then sums the shorter training episodes). Session 13: 100 made mlp s0 worse
    time_limit: Optional[int] = None
    env_kwargs: Dict[str, Any] = field(default_factory=dict)  # further KSControlEnv keyword arguments
    # ---- networks (§2.3, Appendix B): build_agent(encoder, critic, n_quantiles=..., **agent_kwargs)
    encoder: str = "mlp"
    critic: str = "tqc"
    agent_kwargs: Dict[str, Any] = field(default_factory=dict)  # HyperConfig overrides (widths, hidden, ...)
    # ---- algorithm (Algorithm 1, Table 4)
    gs: int = 2  # gradient steps per vectorised env step
    batch_size: int = 32768
    buffer_size: int = 4_000_000  # transitions in total (per env: buffer_size // num_envs)
    n_step: int = 3
    gamma: float = 0.99
    tau: float = 0.01
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    weight_decay: float = 0.01  # AdamW (torch default; the paper does not give it)
    lr_final_fraction: float = 0.0  # cosine annealing ends at lr · this (eta_min)
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    explore_noise: float = 0.05
    # None: every env explores with std explore_noise (the paper). A number: each env draws its own std from
    # U[explore_noise_min, explore_noise] at every episode start (FastTD3's per-env noise scales)
    explore_noise_min: Optional[float] = None
    # None: a constant std. A number: the std falls linearly from explore_noise at the first policy step (after
    # the random phase) to this value at the last env step, so the late replay holds states near the
    # deterministic policy's own trajectories (cannot be combined with explore_noise_min)
    explore_noise_final: Optional[float] = None
    random_fraction: float = 0.05  # share of total_env_steps taken with uniform random actions
    learning_starts: Optional[int] = None  # env steps before the first update; None → batch_size (at least)
    policy_delay: int = 2
    # the actor step's critic-1 weights: False (Algorithm 1) those generated once for the step's critic update,
    # i.e. from before it; True regenerates them (no grad) after it, as a plain critic is simply read
    fresh_critic_weights: bool = False
    # what the actor step maximises: "critic1" (Algorithm 1, TD3) the mean of critic 1's quantiles; "mean" the
    # mean over both critics' quantiles (TQC's actor objective), which averages the two critics' fitting errors;
    # "target" that mean over the Polyak-averaged *target* critics (weights already generated for the TD target,
    # so no extra work), which also averages each critic's step-to-step fitting noise over ≈ 1/τ Polyak steps
    actor_q: str = "critic1"
    n_quantiles: int = 25
    top_drop: int = 5
    kappa: float = 1.0  # quantile-Huber threshold κ of the TQC critic loss, in critic reward units (TQC: 1)
    # None: the critics learn returns (the paper). A number c₀ > 0 (not in the paper): they learn log(K + c₀) of
    # the cost-to-go K = −Z in critic reward units (hfrl.critics), so a near-target state's Q is fitted to the
    # same relative precision as a chaotic one's, and the actor minimises log(E[K] + c₀) (the mean over the
    # atoms, so the same maximiser per state, each state weighted by 1/(E[K] + c₀)); κ is then in log units.
    # c₀ bounds the zoom on small costs
    critic_log_floor: Optional[float] = None
    # the case-1 symmetry group (hfrl.symmetry): "none" (the paper) | "augment" (each sampled transition moved
    # by a random element) | "equivariant" (augment, and the actor averaged over the group wherever it is used)
    symmetry: str = "none"
    # with symmetry != "none": also the four elements that map μ to −μ (T_{L/4}, R, …; the dihedral group D4),
    # so every transition also teaches the policy at −μ; needs a mu_grid symmetric about 0, sampling "uniform"
    mu_flip: bool = False
    max_grad_norm: float = 0.0  # 0 → no clipping (the paper does not clip)
    obs_norm: bool = True  # Welford z-score of observations (§2.4)
    reward_scale: str = "return"  # "return": ÷ running std of the discounted return; "reward"; "none"
    reward_gain: float = 1.0  # constant factor on the critic's rewards after reward_scale (1 = the paper)
    # per-μ factor on the critics' rewards (not in the paper): "none"; "lqr": ÷ LQR's mean |return| at that μ
    # (8 episodes per training μ at the run's start, averaged over ±μ, factors normalised to mean 1), so every μ's
    # returns reach the critics on one scale — LQR's returns span −0.18 (μ = 0) … −0.8 (|μ| = 0.225), so
    # otherwise the outer μ dominate the critic and actor losses. Each μ is its own MDP (μ is fixed within an
    # episode), so a positive per-μ factor leaves every μ's optimal policy unchanged
    reward_mu_weight: str = "none"
    # share of every update's batch drawn among transitions in the first early_steps control steps of their
    # episode (the transient; not in the paper). 0 → plain uniform sampling; needs sampling "uniform"
    early_share: float = 0.0
    early_steps: int = 25
    # not in the paper: a short-horizon model-based actor objective (as MVE / SHAC). 0 → Algorithm 1, the actor
    # maximises Q(s, π(s)). K ≥ 1 → from each sampled state (the observation is the whole field) it rolls the
    # env's own solver K control steps forward under π and maximises Σ_{t<K} γ^t r̃_t + γ^K Q(s_K, π(s_K)),
    # r̃ the critics' rewards, differentiating through the solver: the first K steps' action gradient is the
    # model's, not the critics' (whose action gradient is poor in the transient, docs/what-we-tried.md)
    model_actor_steps: int = 0
    # not in the paper: after the RL budget, fine-tune the actor by backpropagation through the solver
    # (hfrl.finetune): finetune_iters Adam steps (lr finetune_lr) on the undiscounted return of the first
    # finetune_horizon control steps from finetune_batch fresh initial states on the training μ grid. 0 → off.
    # A fine-tuned run starts from the completed run of the same config with finetune_iters 0 (reused if stored)
    finetune_iters: int = 0
    finetune_horizon: int = 60
    finetune_lr: float = 1e-4
    finetune_batch: int = 64
    # and, with finetune_late_batch > 0, a second batch per iteration whose return over a random window of the
    # steps after the horizon is added (unbiased for the rest of the episode, hfrl.finetune), so the fixed point
    # the actor settles to is optimised too
    finetune_late_batch: int = 0
    norm_freeze_steps: Optional[int] = None  # env steps after which obs/reward statistics stop updating (None: never)
    # ---- budget and evaluation (§2.5)
    total_env_steps: int = 7_500_000
    eval_every: int = 250_000  # env steps between periodic evaluations
    eval_episodes: int = 10
    test_episodes: int = 10
    final_test: bool = True
    rollout_mu: Tuple[float, ...] = (-0.225, 0.0, 0.225)  # heatmap rollouts saved after the final test
    rollout_steps: int = 1000  # T_heat (§2.4)
    rollout_control_from: int = 500
    # ---- execution
    device: str = "cpu"
    dtype: str = "float32"
    seed: int = 0
    num_threads: int = 0  # torch.set_num_threads for the run; 0 → leave torch's setting
    # CPU: one run uses two cores by giving a second thread the work that touches state disjoint from this
    # thread's: critic 1's forward beside critic 2's (two hypernetworks sharing no tensor); at an actor step the
    # critic step (backward, AdamW, LR step) and the target critics' Polyak step, beside the actor's update (which
    # reads the critics' generated weights from before the critic step, as in the serial order) and the next env
    # step; otherwise critic 1's backward beside critic 2's, then AdamW beside the next env step and the next
    # update's target (which read only the actor and the target networks). Bit for bit the results of the serial
    # order (tests/test_trainer.py), hence not part of the config's identity (compare=False, not hashed). It
    # applies only where that holds — generated critics without a μ̃-shared W (hypernet.SharedHead), no
    # fresh_critic_weights, eager (compile_agent "none"), CPU — and the update stays serial otherwise.
    overlap_updates: bool = field(default=False, compare=False)
    # ---- fast path (issue 6): all off by default, i.e. the plain float32 path
    autocast: str = "none"  # "none" | "bf16": bfloat16 autocast of the update's forward passes (losses in float32)
    tf32: bool = False  # allow TF32 matmuls on CUDA (no effect on CPU)
    compile_env: bool = False  # torch.compile the KS solver step (fixed shapes; first steps pay the compile)
    # "uniform": env of each sample drawn uniformly (the paper); "stratified": every env batch_size/num_envs
    # times, grouped by μ — the same distribution over envs with less variance, and fixed per-μ group sizes, so
    # the generated networks need no per-batch grouping (no host sync on CUDA; needs batch_size % num_envs == 0)
    sampling: str = "uniform"
    # torch.compile of the agent's work per env step — the acting policy (weight generation + actor) and the
    # update's critic and actor losses (forward + backward); the optimiser step, replay sampling and Polyak
    # stay eager: "none" | "default" | "reduce-overhead" (CUDA graphs on a GPU) | "max-autotune". Traced
    # whole (fullgraph), so it needs fixed shapes: the hypernetwork encoders need sampling="stratified"
    # (uniform batches change the per-μ group sizes every batch)
    compile_agent: str = "none"
    compile_backend: str = "inductor"  # torch.compile backend ("aot_eager": trace only, for debugging/tests)

    # ------------------------------------------------------------------ derived quantities
    @property
    def vector_steps(self) -> int:
        """Vectorised env steps of the run (⌈total_env_steps / num_envs⌉)."""
        return -(-self.total_env_steps // self.num_envs)

    @property
    def random_steps(self) -> int:
        """Vectorised steps with uniform random actions."""
        return int(math.ceil(self.random_fraction * self.vector_steps))

    @property
    def capacity_per_env(self) -> int:
        return max(self.buffer_size // self.num_envs, 1)

    @property
    def learning_starts_steps(self) -> int:
        """Vectorised steps collected before the first gradient step: enough complete n-step windows to
        sample ``batch_size`` from (``learning_starts`` env steps if larger)."""
        want = max(self.batch_size, self.learning_starts or 0)
        return -(-want // self.num_envs) + self.n_step - 1

    @property
    def eval_every_steps(self) -> int:
        return max(1, -(-self.eval_every // self.num_envs))

    # ------------------------------------------------------------------ validation
    @property
    def env_settings(self) -> Dict[str, Any]:
        """Keyword arguments for every KSControlEnv of this run (training, evaluation, baselines, rollouts)."""
        return dict(self.env_kwargs, burn_in=self.burn_in)

    def validate(self) -> "TrainConfig":
        """Raise ValueError naming the first invalid field and its allowed range; return self."""

        def bad(name, allowed):
            raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        def is_int(v):
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name, allowed in (("case", CASES), ("encoder", ENCODERS), ("critic", CRITICS), ("dtype", DTYPES),
                              ("reward_scale", REWARD_SCALES), ("autocast", AUTOCAST), ("sampling", SAMPLING),
                              ("compile_agent", COMPILE_MODES), ("symmetry", SYMMETRIES), ("actor_q", ACTOR_Q),
                              ("reward_mu_weight", REWARD_MU_WEIGHTS)):
            if getattr(self, name) not in allowed:
                bad(name, f"one of {allowed}")
        if not isinstance(self.mu_grid, tuple) or len(self.mu_grid) == 0 or not all(is_num(m) for m in self.mu_grid):
            bad("mu_grid", "a non-empty tuple of finite numbers")
        for name in ("num_envs", "episode_steps", "gs", "batch_size", "buffer_size", "n_step", "policy_delay",
                     "n_quantiles", "total_env_steps", "eval_every", "eval_episodes", "test_episodes"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                bad(name, "an int >= 1")
        if self.time_limit is not None and (not is_int(self.time_limit) or not 1 <= self.time_limit <= self.episode_steps):
            bad("time_limit", f"None or an int in [1, episode_steps={self.episode_steps}]")
        for name in ("burn_in", "top_drop", "num_threads", "seed"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                bad(name, "an int >= 0")
        if not isinstance(self.rollout_mu, tuple) or not all(is_num(m) for m in self.rollout_mu):
            bad("rollout_mu", "a tuple of finite numbers (may be empty)")
        if not is_int(self.rollout_steps) or self.rollout_steps < 1:
            bad("rollout_steps", "an int >= 1")
        if not is_int(self.rollout_control_from) or not 0 <= self.rollout_control_from <= self.rollout_steps:
            bad("rollout_control_from", f"an int in [0, rollout_steps={self.rollout_steps}]")
        if self.compile_agent != "none" and self.encoder != "concat" and self.sampling != "stratified":
            bad("compile_agent", "'none' unless sampling='stratified' (or encoder='concat'): with uniform sampling "
                                  "the per-μ group sizes change every batch and every batch would recompile")
        if self.symmetry != "none":
            if self.case != 1:
                bad("symmetry", "'none' unless case=1 (the references of cases 2-3 break the symmetry)")
            if self.symmetry == "equivariant" and self.obs_norm:
                bad("symmetry", "'none' or 'augment' with obs_norm=True (the group average acts on raw fields)")
            for key, default in (("N", 64), ("n_actuators", 8)):
                n = self.env_kwargs.get(key, default)
                if not isinstance(n, int) or n % 4:
                    bad("symmetry", f"'none' unless env_kwargs {key} is a multiple of 4 (got {n!r})")
        if not isinstance(self.mu_flip, bool):
            bad("mu_flip", "True or False")
        if self.mu_flip:
            if self.symmetry == "none":
                bad("mu_flip", "False unless symmetry is 'augment' or 'equivariant'")
            if sorted(-m for m in self.mu_grid) != sorted(self.mu_grid):
                bad("mu_flip", f"False unless mu_grid is symmetric about 0 (−μ of every μ in it; got {self.mu_grid})")
            if self.sampling != "uniform":
                bad("mu_flip", "False unless sampling='uniform' (the flipped rows change the per-μ group sizes)")
        if not isinstance(self.compile_backend, str) or not self.compile_backend:
            bad("compile_backend", "a torch.compile backend name such as 'inductor' or 'aot_eager'")
        for name in ("tf32", "compile_env"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "True or False")
        if self.norm_freeze_steps is not None and (not is_int(self.norm_freeze_steps) or self.norm_freeze_steps < 0):
            bad("norm_freeze_steps", "None or an int >= 0")
        if self.learning_starts is not None and (not is_int(self.learning_starts) or self.learning_starts < 0):
            bad("learning_starts", "None or an int >= 0")
        for name in ("staggered", "obs_norm", "final_test", "fresh_critic_weights", "overlap_updates"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "True or False")
        for name in ("gamma", "tau", "random_fraction", "lr_final_fraction"):
            v = getattr(self, name)
            if not is_num(v) or not 0.0 <= v <= 1.0:
                bad(name, "a number in [0, 1]")
        if self.critic_log_floor is not None and (not is_num(self.critic_log_floor) or self.critic_log_floor <= 0):
            bad("critic_log_floor", "None (critics learn returns) or a finite number > 0")
        for name in ("actor_lr", "critic_lr", "reward_gain", "kappa"):
            v = getattr(self, name)
            if not is_num(v) or v <= 0:
                bad(name, "a finite number > 0")
        for name in ("weight_decay", "policy_noise", "noise_clip", "explore_noise", "max_grad_norm"):
            v = getattr(self, name)
            if not is_num(v) or v < 0:
                bad(name, "a finite number >= 0")
        lo = self.explore_noise_min
        if lo is not None and (not is_num(lo) or not 0.0 <= lo <= self.explore_noise):
            bad("explore_noise_min", f"None or a number in [0, explore_noise] = [0, {self.explore_noise}]")
        fin = self.explore_noise_final
        if fin is not None and (not is_num(fin) or fin < 0 or lo is not None):
            bad("explore_noise_final", "None or a finite number >= 0, and None when explore_noise_min is set")
        if self.actor_q == "target" and self.fresh_critic_weights:
            bad("fresh_critic_weights", "False with actor_q='target' (the actor then reads the target critics)")
        if self.critic == "tqc" and self.top_drop >= 2 * self.n_quantiles:
            bad("top_drop", f"an int in [0, 2·n_quantiles) = [0, {2 * self.n_quantiles})")
        if not isinstance(self.env_kwargs, dict) or not isinstance(self.agent_kwargs, dict):
            bad("env_kwargs" if not isinstance(self.env_kwargs, dict) else "agent_kwargs", "a dict")
        own = {"episode_steps", "time_limit", "burn_in", "staggered", "mu_grid"} & set(self.env_kwargs)
        if own:
            bad("env_kwargs", f"KSControlEnv arguments other than {sorted(own)} (set the TrainConfig fields)")
        if "n_quantiles" in self.agent_kwargs:
            bad("agent_kwargs", "HyperConfig overrides other than n_quantiles (set TrainConfig.n_quantiles)")
        if (self.agent_kwargs.get("mu_dependent_lr", 1) != 1 or self.agent_kwargs.get("critic_mu_dependent_lr") not in
                (None, 1)) and self.lr_final_fraction != 0:
            bad("lr_final_fraction", "0 with agent_kwargs.(critic_)mu_dependent_lr < 1 (the cosine schedule's single "
                                     "eta_min would not keep the two groups' lr ratio)")
        if not isinstance(self.device, str) or not self.device:
            bad("device", "a torch device string such as 'cpu' or 'cuda'")
        # buffer and batch consistency
        if self.capacity_per_env < self.n_step + 1:
            bad("buffer_size", f"at least num_envs·(n_step+1) = {self.num_envs * (self.n_step + 1)} transitions")
        if self.batch_size > self.buffer_size:
            bad("batch_size", f"an int in [1, buffer_size={self.buffer_size}]")
        if self.learning_starts_steps >= self.vector_steps:
            bad("batch_size", f"small enough that updates start before the budget ends: the buffer must hold "
                              f"batch_size (and learning_starts) transitions after "
                              f"{self.learning_starts_steps} vector steps, but the run has only {self.vector_steps} "
                              f"(total_env_steps={self.total_env_steps}, num_envs={self.num_envs})")
        start_content = (min(self.learning_starts_steps, self.capacity_per_env) - self.n_step + 1) * self.num_envs
        if self.batch_size > start_content:
            bad("batch_size", f"at most the buffer content when updates start ({start_content} sampleable "
                              f"transitions with capacity {self.capacity_per_env} per env)")
        if self.sampling == "stratified" and self.batch_size % self.num_envs:
            bad("batch_size", f"a multiple of num_envs={self.num_envs} for sampling='stratified'")
        if not isinstance(self.early_share, (int, float)) or isinstance(self.early_share, bool) \
                or not 0 <= self.early_share < 1:
            bad("early_share", "a number in [0, 1)")
        if not is_int(self.early_steps) or self.early_steps < 1 or (self.early_share and
                                                                     self.early_steps > self.episode_steps):
            bad("early_steps", f"an int in [1, episode_steps={self.episode_steps}] (≥ 1 while early_share is 0)")
        elif self.early_share and self.early_batch >= self.batch_size:
            bad("early_share", f"small enough that round(early_share · batch_size) < batch_size={self.batch_size}")
        if self.early_share and self.capacity_per_env < self.episode_steps + self.n_step:
            bad("early_share", f"0 unless buffer_size/num_envs ≥ episode_steps + n_step = "
                               f"{self.episode_steps + self.n_step} (every env's ring then holds an episode start)")
        if self.early_share and self.sampling != "uniform":
            bad("early_share", "0 unless sampling='uniform' (stratified batches fix every sample's env)")
        if not is_int(self.model_actor_steps) or not 0 <= self.model_actor_steps <= self.episode_steps:
            bad("model_actor_steps", f"an int in [0, episode_steps={self.episode_steps}]")
        if not is_int(self.finetune_iters) or self.finetune_iters < 0:
            bad("finetune_iters", "an int >= 0 (0: no fine-tuning)")
        if not is_int(self.finetune_horizon) or self.finetune_horizon < 1 or (
                self.finetune_iters and self.finetune_horizon > self.episode_steps):
            bad("finetune_horizon", f"an int in [1, episode_steps={self.episode_steps}]")
        if not is_num(self.finetune_lr) or self.finetune_lr <= 0:
            bad("finetune_lr", "a finite number > 0")
        if not is_int(self.finetune_batch) or self.finetune_batch < 1:
            bad("finetune_batch", "an int >= 1")
        if not is_int(self.finetune_late_batch) or self.finetune_late_batch < 0 or (
                self.finetune_iters and self.finetune_late_batch and self.finetune_horizon >= self.episode_steps):
            bad("finetune_late_batch", "an int >= 0 (0: off; > 0 needs finetune_horizon < episode_steps)")
        if self.model_actor_steps and self.critic_log_floor is not None:
            bad("model_actor_steps", "0 with critic_log_floor set (log-cost critics have no return to add rewards to)")
        return self

    @property
    def early_batch(self) -> int:
        """Samples per batch drawn among the early transitions (round(early_share · batch_size))."""
        return int(round(self.early_share * self.batch_size))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        d["mu_grid"] = list(self.mu_grid)
        d["rollout_mu"] = list(self.rollout_mu)
        return json.loads(json.dumps(d))  # deep copy, JSON-clean

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}; allowed: {sorted(names)}")
        d = dict(d)
        for key in ("mu_grid", "rollout_mu"):
            if key in d:
                d[key] = tuple(float(m) for m in d[key])
        for key in ("env_kwargs", "agent_kwargs"):
            if key in d:
                d[key] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(d[key]).items()}
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes).validate()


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
    # * symmetry "equivariant" (hfrl.symmetry): replay augmentation with the 4-element symmetry group of case 1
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
