"""FastTD3/TQC training loop of *hyperFastRL* — paper Algorithm 1 (§2.4), setup §2.5, Table 4.

Read top to bottom, one vectorised env step of :meth:`Trainer.env_step` (driven by :func:`hfrl.experiments.runner.train`):

1. act: for the first ``random_fraction`` of the budget uniform random actions in [−1, 1]^8; afterwards the
   actor's weights are generated once from the envs' μ̃ (θ_π ← H_φ(μ̃)), u = softsign(π(ŷ; θ_π)) +
   N(0, 0.05²) (``explore_noise``), clipped to [−1, 1], where ŷ is the Welford z-scored observation;
2. step all N_env envs (same-step auto-reset, staggered clocks); store the raw transition — with the terminal
   observation for finished envs — in the per-env n-step ring buffer (:mod:`hfrl.training.replay`);
3. update the observation normaliser with s_t and the reward scaler with r_t (:mod:`hfrl.training.normalizers`);
4. GS gradient steps (:meth:`Trainer.update`): sample B n-step windows;
   generate the *target* actor and critic weights on the run's unique μ̃ (once per Polyak step: the targets do
   not change in between);
   u' = π⁻(ŷ') + clip(N(0, 0.2²), ±0.5) clipped to [−1, 1]; TQC target (pool both target critics' 25 atoms,
   sort, drop the top ``top_drop``) or the TD3 min-target (:mod:`hfrl.agents.critics`); generate the online critic
   weights once,
   quantile-Huber (threshold ``kappa``; MSE for TD3) loss, AdamW step, cosine LR step; every
   ``policy_delay``-th gradient step generate the online actor weights once, maximise critic 1's mean quantile
   (critic weights reused, detached), AdamW step, and
   Polyak-average (τ) all target hypernetworks. With ``model_actor_steps`` K ≥ 1 (not in the paper; a
   short-horizon model-based actor gradient as in MVE / SHAC) the actor instead maximises the K-step return of
   the env's own solver rolled out under π from each sampled field plus γ^K Q there, differentiated through the
   solver (:meth:`Trainer._model_rollout`). With ``overlap_updates`` (CPU) a second thread takes the work that
   touches state disjoint from this thread's (:mod:`hfrl.training.overlap`; the same bits, :meth:`Trainer.sync`);
   With ``symmetry`` other than "none" (case 1, :mod:`hfrl.training.symmetry`) every sampled transition is first moved by
   a random element of the problem's symmetry group (with ``mu_flip`` also the elements that move it to −μ);
   with "equivariant" the actor is averaged over the group wherever it acts (steps 1, 4 and 5), so the policy
   is exactly equivariant;
5. every ``eval_every`` env steps (:mod:`hfrl.experiments.runner`): periodic evaluation (deterministic
   actor, the same obs normaliser), a ``metrics.csv`` row and a checkpoint (:mod:`hfrl.experiments.runs`).

After the budget: the final test (:func:`hfrl.experiments.evaluation.final_test`) → ``test.json`` and heatmap rollouts.

Reported returns are always raw env returns; the reward scale only enters the critic target
(R⁽ⁿ⁾·scale). No host synchronisation in the hot loop except what the env/agent do internally (the env's
amortised action check; with ``sampling="uniform"`` the hypernetwork's group counts once per batch —
``sampling="stratified"`` removes that too, tested by counting host reads); scalars (losses, returns) are
accumulated on the device and read once per evaluation. Exact resume: the checkpoint holds agent, targets,
optimisers, schedulers, normalisers, replay buffer, env state, every RNG state and the counters, so on CPU a
resumed run reproduces an uninterrupted one bit for bit.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any, Callable, Dict, List, Optional

import torch

from hfrl.agents import critics as C
from hfrl.agents import GroupedWeights, batch_groups, build_agent, optimiser_groups, polyak_update
from hfrl.physics.devices import resolve_device
from hfrl.physics.env import KSControlEnv
from hfrl.training.config import TrainConfig
from hfrl.training.normalizers import RewardScaler, RunningMeanStd
from hfrl.training.overlap import SecondThread, overlap_blocker, twin_critic_step, twin_forward
from hfrl.training.policy import make_policy_for
from hfrl.training.replay import NStepReplay
from hfrl.training.symmetry import KSSymmetry

__all__ = ["Trainer"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def adamw(params, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with the fused kernel (one pass over all tensors; CPU and CUDA) — torch's default on CPU is a
    per-tensor loop, measured 4.1x slower over the paper-scale critics, 0.29 vs 0.07 s per step
    (benchmarks/update_step.py --optimizers). ``params``: tensors or param-group dicts (their own "lr")."""
    return torch.optim.AdamW(list(params), lr=lr, weight_decay=weight_decay, fused=True)


@contextlib.contextmanager
def _frozen(params):
    """``params`` do not require grad inside the block. A graph built there has no gradient path into them, so
    the actor loss's backward skips plain (``concat`` / ``plain_part="critics"``) critic weights, whose
    gradients the critic optimiser would discard anyway. Generated critics reach the actor loss detached."""
    ps = [p for p in params if p.requires_grad]
    for p in ps:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in ps:
            p.requires_grad_(True)


class Trainer:
    """All state of one training run (see module docstring)."""

    def __init__(self, cfg: TrainConfig, env_hook: Optional[Callable[[KSControlEnv], None]] = None,
                 replay: bool = True):
        self.cfg = cfg = cfg.validate()
        self.device = dev = resolve_device(cfg.device)
        self.dtype = _DTYPES[cfg.dtype]
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)  # agent initialisation (build_agent constructs on CPU)
        self.env_kwargs = cfg.env_settings
        if cfg.compile_env:
            self.env_kwargs["compile"] = True
        if dev.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = cfg.tf32
            torch.backends.cudnn.allow_tf32 = cfg.tf32
        self.env = KSControlEnv(cfg.num_envs, cfg.case, mu=None, device=dev, seed=cfg.seed, mu_grid=cfg.mu_grid,
                                episode_steps=cfg.episode_steps, staggered=cfg.staggered,
                                dtype=self.dtype, **self.env_kwargs)
        if env_hook is not None:
            env_hook(self.env)
        self.obs, _ = self.env.reset(seed=cfg.seed)
        # the envs' μ̃ never change (hfrl.physics.env keeps μ per env); mu_flip also moves transitions to −μ̃
        env_mu = self.env.mu_tilde
        self.mu_all = torch.unique(torch.cat([env_mu, -env_mu]) if cfg.mu_flip else env_mu)
        # sampling="stratified": every env batch_size/num_envs times, envs ordered by μ̃, so the batch arrives
        # grouped by μ̃ with fixed group sizes; its μ̃ column is then one constant tensor, and the generated
        # networks' grouping (cached by tensor identity) is computed once per run instead of once per batch
        self._strat_envs = self._strat_mu = None
        if cfg.sampling == "stratified":
            order = torch.argsort(self.env.mu_tilde, stable=True)
            self._strat_envs = order.repeat_interleave(cfg.batch_size // cfg.num_envs)
            self._strat_mu = self.env.mu_tilde[self._strat_envs].to(self.dtype)
        # symmetry != "none": replay augmentation; "equivariant" also averages the actor (self._equi) over the group
        self.sym = None if cfg.symmetry == "none" else KSSymmetry(self.env.N, self.env.n_actuators, dev, cfg.mu_flip)
        self._equi = self.sym if cfg.symmetry == "equivariant" else None
        self.agent = build_agent(cfg.encoder, cfg.critic, device=dev, dtype=self.dtype, n_quantiles=cfg.n_quantiles,
                                 **cfg.agent_kwargs)
        self.target = copy.deepcopy(self.agent)
        self.target.requires_grad_(False)
        # groupings of the generated networks, fixed for the run and computed once here: the envs' μ̃ never
        # change (acting), and stratified batches always have the same μ̃ layout (updates)
        self._env_mu = self.env.mu_tilde
        self._env_groups = self._env_groups_flip = self._groups = None
        if cfg.encoder != "concat":
            self._env_groups = batch_groups(self._env_mu, self.mu_all)
            if cfg.mu_flip:
                self._env_groups_flip = batch_groups(-self._env_mu, self.mu_all)
            if self._strat_mu is not None:
                self._groups = batch_groups(self._strat_mu, self.mu_all)
        self._build_loss_fns()
        self.opt_actor = adamw(optimiser_groups(self.agent, "actor", cfg.actor_lr), cfg.actor_lr, cfg.weight_decay)
        self.opt_critic = adamw(optimiser_groups(self.agent, "critics", cfg.critic_lr), cfg.critic_lr, cfg.weight_decay)
        n_updates = max(1, (cfg.vector_steps - cfg.learning_starts_steps + 1) * cfg.gs)
        self.sched_critic = torch.optim.lr_scheduler.CosineAnnealingLR(
            self.opt_critic, T_max=n_updates, eta_min=0.0)
        self.sched_actor = torch.optim.lr_scheduler.CosineAnnealingLR(
            self.opt_actor, T_max=max(1, n_updates // cfg.policy_delay), eta_min=0.0)
        # replay=False (evaluation only, load_trained): no buffer (≈ 2 GB at the paper's 4·10⁶ transitions)
        self.rb = NStepReplay(cfg.capacity_per_env, cfg.num_envs, self.env.N, self.env.n_actuators, cfg.n_step,
                              cfg.gamma, device=dev, dtype=self.dtype) if replay else None
        self.obs_rms = RunningMeanStd((self.env.N,), device=dev) if cfg.obs_norm else None
        self.rew_scaler = RewardScaler(cfg.num_envs, cfg.gamma, cfg.reward_scale, device=dev)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(cfg.seed + 1_000_003)
        self._target_cache = None  # target-network weights since the last Polyak step (see target_weights)
        self._overlap = cfg.overlap_updates and overlap_blocker(cfg, self.agent, dev) is None
        self._second = SecondThread(self._autocast)  # its pending job: a critic step still running (see sync)
        self._twin_q = None  # overlap_updates: this update's (q1, q2), kept for its critic step (update)
        # counters (host ints) and device accumulators (read once per eval)
        self.step = 0  # vectorised env steps done
        self.grad_steps = 0
        self.actor_steps = 0
        self.n_evals = 0
        self.wall_s = 0.0
        self.metrics: List[Dict[str, Any]] = []
        self._reset_accumulators()

    # ------------------------------------------------------------------ helpers
    def _reset_accumulators(self):
        z = lambda: torch.zeros((), dtype=torch.float64, device=self.device)  # noqa: E731
        self.acc = {"ret_sum": z(), "ret_n": z(), "critic_loss": z(), "critic_n": z(), "actor_loss": z(),
                    "actor_n": z(), "q_mean": z()}

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return self.obs_rms.normalize(obs) if self.obs_rms is not None else obs

    def policy_for(self):
        """Deterministic evaluation policy factory (see :func:`make_policy_for`)."""
        return make_policy_for(self.agent, self.obs_rms, self._equi)

    @property
    def env_steps(self) -> int:
        return self.step * self.cfg.num_envs

    # ------------------------------------------------------------------ Algorithm 1, one env step
    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        cfg, E, A = self.cfg, self.cfg.num_envs, self.env.n_actuators
        if self.step < cfg.random_steps:
            return torch.rand(E, A, generator=self.gen, device=self.device, dtype=self.dtype) * 2 - 1
        if cfg.compile_agent == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()
        u = self._act_fn(self.normalize(obs))  # θ_π ← H_φ(μ̃) (the actor changed in the last updates), then π
        noise = torch.randn(u.shape, generator=self.gen, device=self.device, dtype=u.dtype) * cfg.explore_noise
        return (u + noise).clamp(-1.0, 1.0)

    def _pi(self, actor: Callable, obs: torch.Tensor, mu: torch.Tensor, groups=None, groups_flip=None) -> torch.Tensor:
        """``actor(obs, mu, groups)``, or with ``symmetry="equivariant"`` its group average (1/|G|) Σ_g
        g⁻¹·actor(g·obs, s_g μ) (:meth:`KSSymmetry.average`; ``groups_flip`` the grouping of −μ, if known)."""
        if self._equi is None:
            return actor(obs, mu, groups)
        flipped = (lambda y: actor(y, -mu, groups_flip)) if self._equi.mu_flip else None
        return self._equi.average(lambda y: actor(y, mu, groups), obs, flipped)

    def env_step(self) -> None:
        cfg = self.cfg
        if self.rb is None:
            raise RuntimeError("this Trainer has no replay buffer (built by load_trained for evaluation); it cannot train")
        obs = self.obs
        actions = self.act(obs)
        try:
            next_obs, reward, term, trunc, info = self.env.step(actions)
        except ValueError as e:
            if "finite" in str(e):
                raise FloatingPointError(
                    f"the policy produced non-finite actions (NaN/inf) at vector step {self.step} "
                    f"(env step {self.env_steps}); the actor has diverged — check the losses in metrics.csv, "
                    f"lower the learning rates") from e
            raise
        self.rb.add(obs, actions, reward, info["final_obs"], term, trunc, self.env.mu_tilde)
        if self.obs_rms is not None:
            self.obs_rms.update(obs)
        self.rew_scaler.update(reward, info["done"])
        self.acc["ret_sum"] += info["episode_return"].to(torch.float64).sum()
        self.acc["ret_n"] += info["done"].to(torch.float64).sum()
        self.obs = next_obs
        self.step += 1
        if self.step >= cfg.learning_starts_steps:
            for _ in range(cfg.gs):
                self.update()

    # ------------------------------------------------------------------ Algorithm 1, one gradient step
    def _autocast(self):
        """bfloat16 autocast of forward passes when ``cfg.autocast == "bf16"`` (a no-op context otherwise)."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.autocast == "bf16")

    def _optimise(self, loss, opt, sched, params) -> None:
        """zero_grad → backward → AdamW step → cosine LR step."""
        opt.zero_grad(set_to_none=True)
        loss.backward()
        self._step(opt, sched, params)

    def _step(self, opt, sched, params) -> None:
        """The gradients are in: AdamW step → cosine LR step."""
        opt.step()
        sched.step()

    def sync(self) -> None:
        """Wait for a critic job still running on the second thread (``overlap_updates``: the critics' AdamW step,
        and after an actor step also the target critics' Polyak step, finish beside the next env step, which reads
        only the actor). Every method here that reads the critics, their targets or their optimiser calls it; call
        it before reading ``agent``'s or ``target``'s critics yourself."""
        self._second.sync()

    def _critic_step(self, loss_c) -> None:
        """The critics' backward, AdamW and LR step."""
        self._optimise(loss_c, self.opt_critic, self.sched_critic, self.agent.critic_parameters)

    def _critic_step_and_polyak(self, loss_c) -> None:
        """``overlap_updates``, an update with an actor step: the critic step, then the Polyak step of the target
        critics (the actor's is done by the caller: ``polyak_update`` is elementwise, so the two parts give the
        bits of one call over the whole agent)."""
        self._critic_step(loss_c)
        polyak_update(self.target.critic_hypers, self.agent.critic_hypers, self.cfg.tau)

    def critic_rewards(self, reward_n: torch.Tensor) -> torch.Tensor:
        """The n-step rewards as the critics see them: × the reward scaler's factor × ``reward_gain``."""
        return reward_n * (self.rew_scaler.scale.to(self.dtype) * self.cfg.reward_gain)

    def target_weights(self):
        """(actor, [critic 1, critic 2]) weights of the target hypernetworks on all μ̃ of the run. The targets
        change only at the Polyak step (every ``policy_delay``-th update), so the weights are generated once
        per Polyak step and reused by the updates in between (identical values, half the target passes)."""
        key = self.cfg.autocast
        if self._target_cache is None or self._target_cache[0] != key:
            self.sync()  # overlap_updates: the target critics' Polyak step may still run on the second thread
            with torch.no_grad(), self._autocast():
                self._target_cache = (key, self.target.actor_weights(self.mu_all, presorted=True),
                                      self.target.critic_weights(self.mu_all, presorted=True))
        return self._target_cache[1], self._target_cache[2]

    def _build_loss_fns(self) -> None:
        """The update's two loss functions and the acting policy, eager or (``compile_agent``) compiled whole by
        ``torch.compile``: fullgraph, so a graph break is an error instead of a silent slowdown, and static
        shapes (fixed batch layout)."""
        self._critic_fn, self._actor_fn, self._act_fn = self._critic_core, self._actor_core, self._act_core
        mode = self.cfg.compile_agent
        if mode != "none":
            kw = dict(fullgraph=True, dynamic=False, backend=self.cfg.compile_backend)
            if self.cfg.compile_backend == "inductor":
                kw["mode"] = mode
            self._critic_fn = torch.compile(self._critic_core, **kw)
            self._actor_fn = torch.compile(self._actor_core, **kw)
            self._act_fn = torch.compile(self._act_core, **kw)

    @torch.no_grad()
    def _act_core(self, obs):
        """Deterministic training policy (compilable): actor weights on the run's μ̃, applied per env (group-averaged
        with ``symmetry="equivariant"``; that needs obs_norm off, so the normalised obs are the raw fields)."""
        aw = self.agent.actor_weights(self.mu_all, presorted=True)
        return self._pi(lambda y, m, g: self.agent.act(y, m, aw, groups=g), obs, self._env_mu, self._env_groups,
                        self._env_groups_flip)

    def _weights(self, layers):
        """GroupedWeights on the run's μ̃ from plain layer lists (``None``: nothing generated, ``concat``)."""
        return None if layers is None else GroupedWeights(self.mu_all, layers)

    def _critic_core(self, o, o2, act, mu, r, discount, noise, tw_a, tw_c):
        """Critic loss on one batch from plain tensors (compilable): ``noise`` the target smoothing's standard
        normal draws, ``tw_a``/``tw_c`` the target actor's / critics' weight layers. Returns (loss, online
        quantiles, online critic weight layers)."""
        return self._critic_online(o, act, mu, self._critic_target(o2, mu, r, discount, noise, tw_a, tw_c))

    def _critic_target(self, o2, mu, r, discount, noise, tw_a, tw_c):
        """The first half of :meth:`_critic_core`: the TQC (TD3) target from the target networks alone (no grad)."""
        cfg, target, g = self.cfg, self.target, self._groups
        with torch.no_grad(), self._autocast():
            a2 = self._pi(lambda y, m, gr: target.act(y, m, self._weights(tw_a), groups=gr), o2, mu, g).to(self.dtype)
            a2 = C.smoothed_target_action(a2, cfg.policy_noise, cfg.noise_clip, noise=noise)
            nq = target.q_values(o2, a2, mu, [self._weights(w) for w in tw_c], groups=g).to(self.dtype)
        return C.tqc_target(nq, r, discount, cfg.top_drop) if cfg.critic == "tqc" else C.td3_target(nq, r, discount)

    def _critic_online(self, o, act, mu, y):
        """The second half of :meth:`_critic_core`: the online critics' weights, quantiles and loss against ``y``."""
        cfg, agent, g = self.cfg, self.agent, self._groups
        with self._autocast():
            if self._overlap:  # the twin critics side by side; update() backpropagates each on its own thread
                cw, self._twin_q = twin_forward(self._second, agent, self.mu_all, self._groups, o, act, mu)
                q = torch.stack(self._twin_q)
            else:
                cw = agent.critic_weights(self.mu_all, presorted=True)  # online critics: generated once
                q = agent.q_values(o, act, mu, cw, groups=g)
        q = q.to(self.dtype)
        loss = C.quantile_huber_loss(q, y, cfg.kappa, target_sorted=True) if cfg.critic == "tqc" else C.td3_loss(q, y)
        return loss, q, [None if w is None else w.layers for w in cw]

    def _actor_core(self, o, mu, cw, y=None):
        """Actor loss (compilable): actor weights generated once, critic 1 with the given (detached) layers. ``y`` the raw observations of ``o``:
        with ``model_actor_steps`` K ≥ 1 the objective is the K-step model return plus the discounted Q there
        (:meth:`_model_rollout`)."""
        agent, g, K = self.agent, self._groups, self.cfg.model_actor_steps
        with self._autocast():
            aw = agent.actor_weights(self.mu_all, presorted=True)
            pi = lambda x: self._pi(lambda yy, m, gr: agent.act(yy, m, aw, groups=gr), x, mu, g)  # noqa: E731
            ret = disc = ok = None
            if K:
                ret, disc, ok, y = self._model_rollout(pi, y, mu)
                o = self.normalize(y).to(o.dtype)
            a = pi(o)
            weights = [self._weights(w) for w in cw]
            q = agent.q1(o, a, mu, weights, groups=g)
        if not K:
            return C.actor_loss(q.to(self.dtype))
        q = q.to(self.dtype)
        value = ret + disc * (q[0] if q.dim() == 3 else q).mean(-1)  # per sample, in critic reward units
        # a rollout that left the env's bounds (the env would terminate there) does not steer the actor
        return -(value * ok).sum() / ok.sum().clamp(min=1)

    def _model_rollout(self, pi, y, mu):
        """``model_actor_steps`` K control steps of the env's own solver (:meth:`KSControlEnv.model_rollout`) from
        the raw fields ``y`` at μ̃ ``mu``, each action π(normalised field), differentiable. Returns (Σ_{t<K} γ^t r̃_t
        (B,) in critic reward units, γ^K, the rows that stayed within the env's bounds (B,) as 0/1, the fields)."""
        env, K = self.env, self.cfg.model_actor_steps
        ret, ok, y = env.model_rollout(y, lambda f: pi(self.normalize(f).to(self.dtype)), K,
                                       mu.to(env.ks.dtype) / env.mu_scale, self.cfg.gamma)
        # critic_rewards is a per-sample factor, so it may scale the discounted sum
        return self.critic_rewards(ret.to(self.dtype)), self.cfg.gamma ** K, ok.to(self.dtype), y

    def critic_loss(self, o, o2, act, mu, r, discount):
        """TQC (or TD3) critic loss on one batch: target weights from :meth:`target_weights` (no grad), online
        critic weights generated once; returns (loss, online quantiles, online critic weights). Losses run in
        the run's dtype. The smoothing noise is drawn here, outside the (possibly compiled) loss function."""
        noise = torch.randn((o2.shape[0], self.env.n_actuators), generator=self.gen, device=self.device,
                            dtype=self.dtype)
        tw_a, tw_c = self.target_weights()
        tw = (None if tw_a is None else tw_a.layers, [None if w is None else w.layers for w in tw_c])
        if self._second.pending is None:
            loss, q, cw = self._critic_fn(o, o2, act, mu, r, discount, noise, *tw)
        else:  # the last critic step still runs (overlap_updates, eager): the target needs only the targets
            y = self._critic_target(o2, mu, r, discount, noise, *tw)
            self.sync()
            loss, q, cw = self._critic_online(o, act, mu, y)
        if self.cfg.compile_agent == "reduce-overhead":  # CUDA-graph outputs are overwritten by the next replay
            cw = [None if w is None else [tuple(t.clone() for t in lay) for lay in w] for w in cw]
        return loss, q, [self._weights(w) for w in cw]

    def update(self) -> None:
        cfg, agent, target = self.cfg, self.agent, self.target
        if cfg.compile_agent == "reduce-overhead":
            torch.compiler.cudagraph_mark_step_begin()  # a new iteration: earlier CUDA-graph outputs are consumed
        b = self.rb.sample(cfg.batch_size, self.gen, envs=self._strat_envs)
        if self.sym is not None:  # each transition moved by a random element of the symmetry group (μ → ±μ)
            b = self.sym.augment(b, self.gen)
        o, o2, act = self.normalize(b["obs"]), self.normalize(b["next_obs"]), b["action"]
        mu = b["mu"] if self._strat_mu is None else self._strat_mu  # equal values, one tensor for the whole run
        r = self.critic_rewards(b["reward_n"])
        loss_c, q, cw = self.critic_loss(o, o2, act, mu, r, b["discount"])
        actor_step = (self.grad_steps + 1) % cfg.policy_delay == 0  # delayed actor update + Polyak of all targets
        q_parts, self._twin_q = self._twin_q, None
        if not self._overlap:
            self._critic_step(loss_c)
        elif actor_step:  # the critic step and the critics' Polyak step beside the actor step and the next env step
            self._second.pending = self._second.submit(self._critic_step_and_polyak, loss_c)
        else:  # no actor step: the critics' backward passes side by side, AdamW beside the next env step
            self._second.pending = twin_critic_step(
                self._second, loss_c, q_parts, self.opt_critic,
                lambda: self._step(self.opt_critic, self.sched_critic, agent.critic_parameters))
        self.grad_steps += 1
        self.acc["critic_loss"] += loss_c.detach().to(torch.float64)
        self.acc["critic_n"] += 1
        self.acc["q_mean"] += q.detach().mean().to(torch.float64)
        if actor_step:
            # Algorithm 1 generates the current networks once per gradient step, so the actor sees the critic
            # weights from before this step's critic update; `concat` has no generated weights and sees its
            # updated critic (a one-step difference, noted in README).
            # plain critics: dQ/du only, no gradients for their weights (not while the critic step runs beside:
            # generated critics reach the actor detached, and a parameter's flag must not change under its backward)
            frozen = contextlib.nullcontext() if self._overlap else _frozen(agent.critic_parameters())
            try:
                with frozen:
                    loss_a = self._actor_fn(o, mu, [w.detach().layers if w is not None else None for w in cw],
                                            b["obs"])
                self._optimise(loss_a, self.opt_actor, self.sched_actor, agent.actor_parameters)
            except BaseException:
                self.sync()  # a failing critic step's error comes first; nothing is left running either way
                raise
            if self._overlap:  # the critics' targets are averaged on the second thread, after their step
                polyak_update(target.actor_hyper, agent.actor_hyper, cfg.tau)
            else:
                polyak_update(target, agent, cfg.tau)
            self._target_cache = None
            self.actor_steps += 1
            self.acc["actor_loss"] += loss_a.detach().to(torch.float64)
            self.acc["actor_n"] += 1

    # ------------------------------------------------------------------ evaluation rows
    def eval_row(self, res: Dict[str, Any]) -> Dict[str, Any]:
        """The ``metrics.csv`` row of a periodic evaluation ``res`` (:func:`hfrl.experiments.evaluation.periodic_eval`
        of :meth:`policy_for`) with the training statistics accumulated since the last one; appends it to
        :attr:`metrics` and resets the accumulators."""
        self.sync()
        a = {k: float(v) for k, v in self.acc.items()}  # the once-per-eval host read
        nan = float("nan")
        row = {"n_eval": self.n_evals + 1, "env_steps": self.env_steps, "vector_steps": self.step,
               "grad_steps": self.grad_steps, "wall_s": round(self.wall_s, 3),
               "train_return": a["ret_sum"] / a["ret_n"] if a["ret_n"] else nan, "train_episodes": int(a["ret_n"]),
               "eval_mean": res["mean"], "eval_min": res["min"], "eval_max": res["max"], "eval_std": res["std"],
               "eval_terminated": int(res["terminated"]),
               "critic_loss": a["critic_loss"] / a["critic_n"] if a["critic_n"] else nan,
               "actor_loss": a["actor_loss"] / a["actor_n"] if a["actor_n"] else nan,
               "q_mean": a["q_mean"] / a["critic_n"] if a["critic_n"] else nan,
               "reward_scale": float(self.rew_scaler.scale),
               "actor_lr": self.opt_actor.param_groups[0]["lr"], "critic_lr": self.opt_critic.param_groups[0]["lr"]}
        self.n_evals += 1
        self.metrics.append(row)
        self._reset_accumulators()
        return row

    def q_fn(self, obs, actions, mu_tilde):
        """Q of (raw obs, actions) at μ̃: the mean over both critics' quantiles, in the critics' reward units."""
        agent = self.agent
        dt = next(agent.parameters()).dtype
        return agent.q_values(self.normalize(obs).to(dt), actions.to(dt), mu_tilde.to(dt)).mean((0, 2))


    # ------------------------------------------------------------------ checkpointing
    def state_dict(self, with_buffer: bool = True) -> Dict[str, Any]:
        self.sync()
        rng = {"torch_cpu": torch.get_rng_state(), "trainer": self.gen.get_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        sd = {"format": 1, "config": self.cfg.to_dict(),
              "agent": self.agent.state_dict(), "target": self.target.state_dict(),
              "opt_actor": self.opt_actor.state_dict(), "opt_critic": self.opt_critic.state_dict(),
              "sched_actor": self.sched_actor.state_dict(), "sched_critic": self.sched_critic.state_dict(),
              "obs_rms": self.obs_rms.state_dict() if self.obs_rms is not None else None,
              "rew_scaler": self.rew_scaler.state_dict(), "env": self.env.state_dict(), "obs": self.obs,
              "rng": rng, "acc": dict(self.acc),
              "counters": {"step": self.step, "grad_steps": self.grad_steps, "actor_steps": self.actor_steps,
                           "n_evals": self.n_evals, "wall_s": self.wall_s},
              "buffer": self.rb.state_dict() if with_buffer and self.rb is not None else None}
        return sd

    def load_state_dict(self, sd: Dict[str, Any], weights_only: bool = False) -> None:
        self.sync()
        if sd.get("format") != 1:
            raise ValueError(f"unknown checkpoint format {sd.get('format')!r}; allowed: 1")
        old = TrainConfig.from_dict(sd["config"])
        # the same run on another device of its kind (cpu:0 for cpu, cuda:1 for cuda) computes the same results
        if old.replace(device=self.cfg.device) != self.cfg or resolve_device(old.device).type != self.device.type:
            raise ValueError("checkpoint was written for a different TrainConfig")
        self.agent.load_state_dict(sd["agent"])
        self.target.load_state_dict(sd["target"])
        self._target_cache = None
        if self.obs_rms is not None and sd["obs_rms"] is not None:
            self.obs_rms.load_state_dict(sd["obs_rms"])
        if weights_only:
            return
        if sd["buffer"] is None:
            raise ValueError("checkpoint has no replay buffer (a final checkpoint); it cannot be resumed")
        self.opt_actor.load_state_dict(sd["opt_actor"])
        self.opt_critic.load_state_dict(sd["opt_critic"])
        self.sched_actor.load_state_dict(sd["sched_actor"])
        self.sched_critic.load_state_dict(sd["sched_critic"])
        self.rew_scaler.load_state_dict(sd["rew_scaler"])
        self.env.load_state_dict(sd["env"])
        self.obs = sd["obs"].to(self.device)
        self.rb.load_state_dict(sd["buffer"])
        # RNG states must be CPU byte tensors, whatever map_location did to the checkpoint
        torch.set_rng_state(sd["rng"]["torch_cpu"].cpu())
        self.gen.set_state(sd["rng"]["trainer"].cpu())
        if "cuda" in sd["rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state(sd["rng"]["cuda"].cpu(), self.device)
        self.acc = {k: v.to(self.device) for k, v in sd["acc"].items()}
        c = sd["counters"]
        self.step, self.grad_steps, self.actor_steps = int(c["step"]), int(c["grad_steps"]), int(c["actor_steps"])
        self.n_evals, self.wall_s = int(c["n_evals"]), float(c["wall_s"])
