"""Fine-tuning a trained actor by backpropagation through the solver (not in the paper).

The paper's actor learns from its critics alone (§2.4, Algorithm 1). On this task the critics' action gradient
is unrelated to the true one in the transient from the chaotic initial state (cosine median −0.25 … 0.00 over
control steps 0–10, docs/experiments.md), where a planner with the exact model finds 1–3 % of
LQR's return at the inner μ that no policy took. This stage hands the actor the model's gradient instead:

    maximise  J(φ) = E_{μ ∈ grid, y₀} [ Σ_{t < H} r(y_{t+1}, u_t) ],   u_t = π(y_t; θ_π(μ̃; φ)),

the undiscounted return of the first H = ``finetune_horizon`` control steps (the evaluation's own reward,
unscaled), differentiated through the env's ETDRK4 steps (:meth:`hfrl.physics.env.KSControlEnv.model_rollout`) — the
analytic policy gradient of differentiable-physics control. Each iteration draws ``finetune_batch`` fresh
initial states (the env's reset: random field, burn-in) on the training μ grid, every one of them new, so the
stage sees the test protocol's kind of states and never its states; one Adam step (lr ``finetune_lr``,
gradient norm clipped to :data:`CLIP_NORM`) on the actor's parameters — the actor hypernetwork, or
`concat`'s plain actor. The critics are neither used nor changed, nor are the target networks.

The first H steps hold most of the return, but not the fixed point the actor settles to after them. With
``finetune_late_batch`` = B' > 0 each iteration adds a second batch of B' fresh states that the current actor
runs without gradient up to step a, then with it to step b, where [a, b) = [t₀, t₀ + H) ∩ [H, E) for t₀ uniform
in [1, E − 1] (E = ``episode_steps``); that batch's mean return enters the objective weighted (E − 1)/H. Every
step after the horizon lies in the window for exactly H values of t₀, so in expectation the objective is the
whole episode's return, its gradient truncated at a (truncated backpropagation through time).

Bookkeeping: a fine-tuned run is an ordinary run folder (its config has ``finetune_iters`` > 0) that starts from
the completed run with the same config and ``finetune_iters`` 0 (trained first if not stored). Its
``metrics.csv`` is that run's learning curve; ``finetune.csv`` holds one row per :data:`EVAL_EVERY` iterations
(the mean training objective since the last row, the mean gradient norm before clipping — 0 in the start row,
which has no step — and, on a fixed validation batch of :data:`VAL_EPISODES` states from :data:`VAL_SEED`, the
H-step return, or with a late batch the whole episode's); the final test and the rollouts are those of the
fine-tuned actor. Iteration i's states come from seeds :data:`TRAIN_SEED` + i and :data:`LATE_SEED` + i, and a
checkpoint is written with every row, so a killed fine-tune resumes and ends as an uninterrupted one would (on
CPU, exactly).
"""

from __future__ import annotations

import random
from typing import Any, Dict, Optional, Tuple

import torch

from hfrl.agents import batch_groups
from hfrl.physics.env import KSControlEnv
from hfrl.training.config import TrainConfig

#: Iterations between ``finetune.csv`` rows and checkpoints.
EVAL_EVERY = 25
#: Gradient-norm clip of every fine-tuning step.
CLIP_NORM = 1.0
#: Seeds of the training states (TRAIN_SEED + iteration), the late batch's (LATE_SEED + iteration) and of the
#: fixed validation batch.
TRAIN_SEED, LATE_SEED, VAL_SEED = 1_000_000, 2_000_000, 999_999
VAL_EPISODES = 64
FIELDS = ("iteration", "wall_s", "objective", "grad_norm", "val_return")

__all__ = ["FinetuneStage", "window", "FIELDS", "EVAL_EVERY", "CLIP_NORM", "TRAIN_SEED", "LATE_SEED", "VAL_SEED",
           "VAL_EPISODES"]


def base_config(cfg: TrainConfig) -> TrainConfig:
    """The run a fine-tuned ``cfg`` starts from: the same config without the fine-tuning fields."""
    d = {f: TrainConfig.__dataclass_fields__[f].default
         for f in ("finetune_iters", "finetune_horizon", "finetune_lr", "finetune_batch", "finetune_late_batch")}
    return cfg.replace(**d)


def window(t0: int, H: int, E: int) -> Tuple[int, int]:
    """[t₀, t₀ + H) ∩ [H, E): over t₀ = 1 … E − 1 every step s ∈ [H, E) lies in exactly H of these windows."""
    return max(t0, H), min(t0 + H, E)


class FinetuneStage:
    """The fine-tuning state around a loaded :class:`hfrl.training.trainer.Trainer` (its agent is changed in place)."""

    def __init__(self, tr, cfg: TrainConfig):
        self.tr, self.cfg = tr, cfg
        self.params = [p for p in tr.agent.actor_parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.params, lr=cfg.finetune_lr)
        self.iteration, self.wall_s = 0, 0.0
        self._envs: Dict[int, KSControlEnv] = {}

    def _env(self, batch: int) -> KSControlEnv:
        if batch not in self._envs:
            c, tr = self.cfg, self.tr
            self._envs[batch] = KSControlEnv(batch, c.case, mu=None, device=tr.device, seed=0, mu_grid=c.mu_grid,
                                             episode_steps=c.episode_steps, staggered=False, dtype=tr.dtype,
                                             **tr.env_kwargs)
        return self._envs[batch]

    def _policy(self, env: KSControlEnv):
        """The evaluation policy on ``env``'s current μ (weights generated once, differentiable) and that μ."""
        tr = self.tr
        mu = env.mu_tilde.to(tr.dtype)
        # weights for the batch's μ̃ (and −μ̃ for the μ-flipping images), which the run's envs need not cover
        mu_u = torch.unique(torch.cat([mu, -mu]) if self.cfg.mu_flip else mu)
        groups = None if self.cfg.encoder == "concat" else batch_groups(mu, mu_u)
        aw = tr.agent.actor_weights(mu_u, presorted=True)
        return lambda f: tr._pi(lambda yy, m, g: tr.agent.act(yy, m, aw, groups=g), tr.normalize(f).to(tr.dtype),
                                mu, groups)

    def objective(self, seed: int, batch: int, start: int = 0, steps: Optional[int] = None) -> torch.Tensor:
        """Per-episode returns (B,) of control steps [start, start + steps) (default steps: the horizon) from
        ``batch`` fresh states of ``seed`` under the current actor, differentiable in its parameters for the
        counted steps only (the first ``start`` are run without gradient); rows that left the env's bounds count 0."""
        env = self._env(batch)
        y, _ = env.reset(seed=seed)
        policy = self._policy(env)
        ok0 = 1.0
        if start:
            with torch.no_grad():
                _, ok0, y = env.model_rollout(y, policy, start)
        ret, ok, _ = env.model_rollout(y, policy, self.cfg.finetune_horizon if steps is None else steps)
        return ret * ok * ok0

    def late_window(self, iteration: int) -> Tuple[int, int]:
        """The control steps [a, b) iteration ``iteration``'s late batch counts: :func:`window` of a t₀ drawn
        uniformly from [1, E − 1] (reproducibly, from LATE_SEED + iteration)."""
        H, E = self.cfg.finetune_horizon, self.cfg.episode_steps
        return window(random.Random(LATE_SEED + iteration).randint(1, E - 1), H, E)

    def loss(self) -> torch.Tensor:
        """Minus the iteration's objective: the first H steps' mean return, plus with ``finetune_late_batch`` the
        late batch's mean return over :meth:`late_window` weighted (E − 1)/H — an unbiased estimate of the
        remaining steps' return Σ_{H ≤ s < E} r_s, its gradient truncated at the window's start."""
        c, i = self.cfg, self.iteration
        j = self.objective(TRAIN_SEED + i, c.finetune_batch).mean()
        if c.finetune_late_batch:
            a, b = self.late_window(i)
            late = self.objective(LATE_SEED + i, c.finetune_late_batch, start=a, steps=b - a).mean()
            j = j + (c.episode_steps - 1) / c.finetune_horizon * late
        return -j

    def step(self) -> Dict[str, float]:
        """One Adam step on a fresh batch; returns its objective and gradient norm (host floats)."""
        loss = self.loss()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(self.params, CLIP_NORM)
        if not (torch.isfinite(loss) and torch.isfinite(gn)):
            raise FloatingPointError(f"fine-tuning iteration {self.iteration}: non-finite objective or gradient "
                                     f"({float(loss)}, {float(gn)}); lower finetune_lr or finetune_horizon")
        self.opt.step()
        self.iteration += 1
        return {"objective": -float(loss.detach()), "grad_norm": float(gn)}

    @torch.no_grad()
    def validate(self) -> float:
        """The fixed validation batch's H-step return, or with ``finetune_late_batch`` its whole-episode return."""
        steps = self.cfg.episode_steps if self.cfg.finetune_late_batch else None
        return float(self.objective(VAL_SEED, VAL_EPISODES, steps=steps).mean())

    def state_dict(self) -> Dict[str, Any]:
        return {"iteration": self.iteration, "wall_s": self.wall_s, "opt": self.opt.state_dict()}

    def load_state_dict(self, sd: Dict[str, Any]) -> None:
        self.iteration, self.wall_s = int(sd["iteration"]), float(sd["wall_s"])
        self.opt.load_state_dict(sd["opt"])
