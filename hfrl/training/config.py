"""The training configuration: :class:`TrainConfig`, whose defaults are the paper's Table 4 (Algorithm 1, §2.4–2.5).

The profiles that change it for a machine (``smoke``, ``cpu``, ``paper``) live in :mod:`hfrl.experiments.profiles`.
Importing this module costs no torch import.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

__all__ = ["TrainConfig", "ENCODERS", "CRITICS", "CASES", "MU_TRAIN", "MU_TEST"]

#: Values duplicated from hfrl.physics.env / hfrl.agents.hypernet so that importing the config costs no torch import.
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
SYMMETRIES = ("none", "augment", "equivariant")  # hfrl.training.symmetry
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
    # the cost-to-go K = −Z in critic reward units (hfrl.agents.critics), so a near-target state's Q is fitted to the
    # same relative precision as a chaotic one's, and the actor minimises log(E[K] + c₀) (the mean over the
    # atoms, so the same maximiser per state, each state weighted by 1/(E[K] + c₀)); κ is then in log units.
    # c₀ bounds the zoom on small costs
    critic_log_floor: Optional[float] = None
    # the case-1 symmetry group (hfrl.training.symmetry): "none" (the paper) | "augment" (each sampled transition moved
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
    # (hfrl.analysis.finetune): finetune_iters Adam steps (lr finetune_lr) on the undiscounted return of the first
    # finetune_horizon control steps from finetune_batch fresh initial states on the training μ grid. 0 → off.
    # A fine-tuned run starts from the completed run of the same config with finetune_iters 0 (reused if stored)
    finetune_iters: int = 0
    finetune_horizon: int = 60
    finetune_lr: float = 1e-4
    finetune_batch: int = 64
    # and, with finetune_late_batch > 0, a second batch per iteration whose return over a random window of the
    # steps after the horizon is added (unbiased for the rest of the episode, hfrl.analysis.finetune), so the fixed point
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
