"""The training configuration: :class:`TrainConfig`, whose defaults are the paper's Table 4 (Algorithm 1, §2.4–2.5).

The profiles that change it for a machine (``smoke``, ``cpu``, ``paper``) live in :mod:`hfrl.experiments.profiles`.
:meth:`TrainConfig.validate` checks ``agent_kwargs`` against :class:`hfrl.agents.HyperConfig`, ``env_kwargs`` against
:class:`hfrl.physics.env.KSControlEnv`'s keyword arguments and ``device`` with
:func:`hfrl.physics.devices.resolve_device`, so a bad value is refused before a run folder exists.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

from hfrl.agents import make_hyper_config
from hfrl.physics.devices import resolve_device
from hfrl.physics.env import KSControlEnv

__all__ = ["TrainConfig", "ENCODERS", "CRITICS", "CASES", "MU_TRAIN", "MU_TEST"]

#: Values duplicated from hfrl.physics.env / hfrl.agents.hyperconfig (tests check that they agree).
ENCODERS = ("mlp", "fourier", "kan", "concat")
CRITICS = ("tqc", "td3")
CASES = (1, 2, 3)
MU_TRAIN: Tuple[float, ...] = tuple(round(-0.225 + 0.025 * k, 4) for k in range(19))
MU_TEST: Tuple[float, ...] = (-0.225, -0.15, -0.075, 0.0, 0.075, 0.15, 0.225, 0.1125, -0.25)
DTYPES = ("float32", "float64")
REWARD_SCALES = ("return", "reward", "none")
AUTOCAST = ("none", "bf16")
SAMPLING = ("uniform", "stratified")
COMPILE_MODES = ("none", "default", "reduce-overhead", "max-autotune")
SYMMETRIES = ("none", "augment", "equivariant")  # hfrl.training.symmetry
ALGORITHMS = ("paper", "extended")  # hfrl.experiments.profiles
#: Largest seed: torch.manual_seed takes seeds below 2⁶⁴, and the trainer also seeds with seed + 1_000_003.
SEED_MAX = 2**63 - 1
#: KSControlEnv arguments a run sets from its own fields (and every evaluation from its protocol).
_ENV_OWN = {"num_envs", "case", "mu", "device", "seed", "dtype", "compile", "episode_steps", "time_limit",
            "burn_in", "staggered", "mu_grid"}
_ENV_ALLOWED = tuple(sorted(set(inspect.signature(KSControlEnv).parameters) - _ENV_OWN))


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run depends on (environment, networks, algorithm, budget, evaluation).

    Counts of "env steps" are *transitions* summed over the parallel environments, as the paper counts its
    7.5·10⁶ budget (Table 2); one vectorised step of ``num_envs`` envs is ``num_envs`` env steps.
    Defaults are the paper's Table 4; :func:`make_config` gives the ``paper``/``cpu``/``smoke`` profiles.
    Call :meth:`validate` (``make_config`` does) — bad values raise ValueError naming the field.
    """

    # the label of the algorithm's choices this config was made from (hfrl.experiments.profiles): "paper" (Algorithm
    # 1 and Table 4) or "extended"; the fields themselves say what runs, so it is not part of a run's identity
    algorithm: str = field(default="paper", compare=False)
    # ---- environment (§2.1, §2.4)
    case: int = 1
    num_envs: int = 1024
    mu_grid: Tuple[float, ...] = MU_TRAIN
    episode_steps: int = 250
    burn_in: int = 100
    staggered: bool = True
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
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    explore_noise: float = 0.05
    random_fraction: float = 0.05  # share of total_env_steps taken with uniform random actions
    policy_delay: int = 2
    n_quantiles: int = 25
    top_drop: int = 5
    kappa: float = 1.0  # quantile-Huber threshold κ of the TQC critic loss, in critic reward units (TQC: 1)
    # the case-1 symmetry group (hfrl.training.symmetry): "none" (the paper) | "augment" (each sampled transition moved
    # by a random element) | "equivariant" (augment, and the actor averaged over the group wherever it is used)
    symmetry: str = "none"
    # with symmetry != "none": also the four elements that map μ to −μ (T_{L/4}, R, …; the dihedral group D4),
    # so every transition also teaches the policy at −μ; needs a mu_grid symmetric about 0, sampling "uniform"
    mu_flip: bool = False
    obs_norm: bool = True  # Welford z-score of observations (§2.4)
    reward_scale: str = "return"  # "return": ÷ running std of the discounted return; "reward"; "none"
    reward_gain: float = 1.0  # constant factor on the critic's rewards after reward_scale (1 = the paper)
    # not in the paper: a short-horizon model-based actor objective (as MVE / SHAC). 0 → Algorithm 1, the actor
    # maximises Q(s, π(s)). K ≥ 1 → from each sampled state (the observation is the whole field) it rolls the
    # env's own solver K control steps forward under π and maximises Σ_{t<K} γ^t r̃_t + γ^K Q(s_K, π(s_K)),
    # r̃ the critics' rewards, differentiating through the solver: the first K steps' action gradient is the
    # model's, not the critics' (whose action gradient is poor in the transient, docs/experiments.md)
    model_actor_steps: int = 0
    # not in the paper: after the RL budget, fine-tune the actor by backpropagation through the solver
    # (hfrl.training.finetune): finetune_iters Adam steps (lr finetune_lr) on the undiscounted return of the first
    # finetune_horizon control steps from finetune_batch fresh initial states on the training μ grid. 0 → off.
    # A fine-tuned run starts from the completed run of the same config with finetune_iters 0 (reused if stored)
    finetune_iters: int = 0
    finetune_horizon: int = 60
    finetune_lr: float = 1e-4
    finetune_batch: int = 64
    # and, with finetune_late_batch > 0, a second batch per iteration whose return over a random window of the
    # steps after the horizon is added (unbiased for the rest of the episode, hfrl.training.finetune), so the fixed
    # point the actor settles to is optimised too
    finetune_late_batch: int = 0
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
    # applies only where that holds — generated critics without a μ̃-shared W (hfrl.training.overlap), eager
    # (compile_agent "none"), CPU — and the update stays serial otherwise.
    overlap_updates: bool = field(default=False, compare=False)
    # ---- fast path (GPU): all off by default, i.e. the plain float32 path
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
        sample ``batch_size`` from."""
        return -(-self.batch_size // self.num_envs) + self.n_step - 1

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
                              ("compile_agent", COMPILE_MODES), ("symmetry", SYMMETRIES),
                              ("algorithm", ALGORITHMS)):
            if getattr(self, name) not in allowed:
                bad(name, f"one of {allowed}")
        if not isinstance(self.mu_grid, tuple) or len(self.mu_grid) == 0 or not all(is_num(m) for m in self.mu_grid):
            bad("mu_grid", "a non-empty tuple of finite numbers")
        for name in ("num_envs", "episode_steps", "gs", "batch_size", "buffer_size", "n_step", "policy_delay",
                     "n_quantiles", "total_env_steps", "eval_every", "eval_episodes", "test_episodes"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                bad(name, "an int >= 1")
        for name in ("burn_in", "top_drop", "num_threads", "seed"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                bad(name, "an int >= 0")
        if self.seed > SEED_MAX:
            bad("seed", f"an int in [0, 2**63 - 1 = {SEED_MAX}] (what torch.manual_seed accepts)")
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
        for name in ("staggered", "obs_norm", "final_test", "overlap_updates"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "True or False")
        for name in ("gamma", "tau", "random_fraction"):
            v = getattr(self, name)
            if not is_num(v) or not 0.0 <= v <= 1.0:
                bad(name, "a number in [0, 1]")
        for name in ("actor_lr", "critic_lr", "reward_gain", "kappa"):
            v = getattr(self, name)
            if not is_num(v) or v <= 0:
                bad(name, "a finite number > 0")
        for name in ("weight_decay", "policy_noise", "noise_clip", "explore_noise"):
            v = getattr(self, name)
            if not is_num(v) or v < 0:
                bad(name, "a finite number >= 0")
        if self.critic == "tqc" and self.top_drop >= 2 * self.n_quantiles:
            bad("top_drop", f"an int in [0, 2·n_quantiles) = [0, {2 * self.n_quantiles})")
        if not isinstance(self.env_kwargs, dict) or not isinstance(self.agent_kwargs, dict):
            bad("env_kwargs" if not isinstance(self.env_kwargs, dict) else "agent_kwargs", "a dict")
        own = _ENV_OWN & set(self.env_kwargs)
        if own:  # the run sets these itself (its fields), and every evaluation must run full episodes
            bad("env_kwargs", f"KSControlEnv arguments other than {sorted(own)} (the run's own fields set them)")
        unknown = sorted(set(self.env_kwargs) - set(_ENV_ALLOWED))
        if unknown:
            bad("env_kwargs", f"keyword arguments of KSControlEnv, not {unknown}: {', '.join(_ENV_ALLOWED)}")
        if "n_quantiles" in self.agent_kwargs:
            bad("agent_kwargs", "HyperConfig overrides other than n_quantiles (set TrainConfig.n_quantiles)")
        try:  # names and values, as build_agent will take them (HyperConfig needs no torch)
            make_hyper_config(self.encoder, self.critic, n_quantiles=self.n_quantiles, **self.agent_kwargs)
        except (TypeError, ValueError) as e:
            bad("agent_kwargs", f"HyperConfig overrides with valid values ({e})")
        if not isinstance(self.device, str) or not self.device:
            bad("device", "a torch device string such as 'cpu', 'cuda', 'cuda:N' or 'auto'")
        try:
            resolve_device(self.device)
        except ValueError:
            bad("device", "a torch device string such as 'cpu', 'cuda', 'cuda:N' or 'auto'")
        # buffer and batch consistency
        if self.capacity_per_env < self.n_step + 1:
            bad("buffer_size", f"at least num_envs·(n_step+1) = {self.num_envs * (self.n_step + 1)} transitions")
        if self.batch_size > self.buffer_size:
            bad("batch_size", f"an int in [1, buffer_size={self.buffer_size}]")
        if self.learning_starts_steps >= self.vector_steps:
            bad("batch_size", f"small enough that updates start before the budget ends: the buffer must hold "
                              f"batch_size transitions after "
                              f"{self.learning_starts_steps} vector steps, but the run has only {self.vector_steps} "
                              f"(total_env_steps={self.total_env_steps}, num_envs={self.num_envs})")
        start_content = (min(self.learning_starts_steps, self.capacity_per_env) - self.n_step + 1) * self.num_envs
        if self.batch_size > start_content:
            bad("batch_size", f"at most the buffer content when updates start ({start_content} sampleable "
                              f"transitions with capacity {self.capacity_per_env} per env)")
        if self.sampling == "stratified" and self.batch_size % self.num_envs:
            bad("batch_size", f"a multiple of num_envs={self.num_envs} for sampling='stratified'")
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
        return self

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
