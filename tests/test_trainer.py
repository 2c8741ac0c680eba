"""Training loop (paper Algorithm 1): smoke runs of every encoder × critic × case through
the real ``train`` entry point, exact resume, cache reuse, checkpoint safety, diverging envs, NaN actions."""

import csv
import json
import math
import pickle
import time

import pytest
import torch

from hfrl.experiments import runs
from hfrl.experiments.profiles import make_config
from hfrl.experiments.runner import final_test, load_trained, train
from hfrl.training.trainer import Trainer

SMALLEST = dict(widths=(4, 8), hidden=8, fourier_features=4, kan_basis=2)


def _cfg(**kw):
    kw.setdefault("agent_kwargs", SMALLEST)
    return make_config("smoke", **kw)


@pytest.fixture(autouse=True)
def _runs_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(runs.RUNS_ENV_VAR, str(tmp_path / "runs"))
    torch.set_num_threads(1)


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("critic", ["tqc", "td3"])
@pytest.mark.parametrize("encoder", ["mlp", "fourier", "kan", "concat"])
def test_smoke_training_every_encoder_critic_case(encoder, critic, case):
    cfg = _cfg(encoder=encoder, critic=critic, case=case, final_test=(case == 1), rollout_mu=())
    res = train(cfg, progress=False)
    assert res.completed and not res.cached
    assert res.run_dir.parent == runs.runs_root() and res.run_dir.name.startswith(f"{encoder}-{critic}_gs2_s0_c{case}_")
    assert len(res.metrics) == 2  # evals at 20 and 40 vector steps
    last = res.metrics[-1]
    assert last["env_steps"] == cfg.total_env_steps
    # every update ran: GS per vector step after learning starts; actor every 2nd
    n_upd = (cfg.vector_steps - cfg.learning_starts_steps + 1) * cfg.gs
    assert last["grad_steps"] == n_upd == res.trainer.grad_steps and res.trainer.actor_steps == n_upd // 2
    for k in ("eval_mean", "eval_min", "eval_max", "critic_loss", "actor_loss", "train_return"):
        assert math.isfinite(last[k]), k
    assert last["eval_min"] <= last["eval_mean"] <= last["eval_max"] < 0
    assert torch.isfinite(res.trainer.rb.obs).all()
    # the target networks moved towards the online ones (Polyak) but are not equal to them
    pa = torch.cat([p.flatten() for p in res.trainer.agent.parameters()])
    pt = torch.cat([p.flatten() for p in res.trainer.target.parameters()])
    assert not torch.equal(pa, pt)
    store = runs.RunStore(res.run_dir)
    assert store.read_config() == cfg and store.is_complete()
    meta = json.loads(store.config_path.read_text())
    assert {"hfrl_version", "git_commit", "torch_version", "device_name", "hash"} <= set(meta)
    if case == 1:
        assert len(res.test["per_mu_mean"]) == 9 and res.test["dense"] is not None


def test_smoke_profile_writes_rollouts_and_random_phase():
    cfg = make_config("smoke")
    res = train(cfg, progress=False)
    files = sorted(p.name for p in runs.RunStore(res.run_dir).rollouts_dir.iterdir())
    assert files == ["mu_+0.0000.npz"]
    tr = res.trainer
    # the first random_steps actions are uniform in [-1, 1] (not the softsign policy): spread ≈ 1/√3
    first = tr.rb.action[: cfg.random_steps]
    assert first.abs().max() <= 1 and 0.4 < float(first.std()) < 0.75


def _metrics_without_wall(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("wall_s")
    return rows


def _test_without_wall(path):
    test = json.loads(path.read_text())
    test.pop("train_wall_s")
    return test


class _Kill(Exception):
    pass


# the symmetry group's elements are drawn from the trainer's generator: part of the resumed state
@pytest.mark.parametrize("extra", [{}, {"symmetry": "equivariant", "mu_flip": True, "obs_norm": False}])
def test_resume_after_kill_equals_uninterrupted(tmp_path, extra):
    cfg = _cfg(total_env_steps=8 * 60, eval_every=8 * 15, encoder="mlp", **extra)  # 4 evals
    full = train(cfg, run_dir=tmp_path / "full", progress=False)

    def kill_after_two(tr, row):
        if row["n_eval"] == 2:
            raise _Kill

    with pytest.raises(_Kill):
        train(cfg, run_dir=tmp_path / "killed", progress=False, callback=kill_after_two)
    assert not runs.RunStore(tmp_path / "killed").is_complete()
    assert len(_metrics_without_wall(tmp_path / "killed" / "metrics.csv")) == 2
    resumed = train(cfg, run_dir=tmp_path / "killed", progress=False)
    assert resumed.completed and not resumed.cached
    assert _metrics_without_wall(tmp_path / "full" / "metrics.csv") == \
        _metrics_without_wall(tmp_path / "killed" / "metrics.csv")
    a, b = full.trainer.agent.state_dict(), resumed.trainer.agent.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _test_without_wall(tmp_path / "full" / "test.json") == _test_without_wall(tmp_path / "killed" / "test.json")


def test_stop_after_evals_then_resume(tmp_path):
    cfg = _cfg(encoder="concat")
    part = train(cfg, run_dir=tmp_path / "r", progress=False, stop_after_evals=1)
    assert not part.completed and len(part.metrics) == 1
    rest = train(cfg, run_dir=tmp_path / "r", progress=False)
    assert rest.completed and [m["n_eval"] for m in rest.metrics] == [1, 2]


def test_completed_run_is_reused_unless_forced(tmp_path):
    cfg = _cfg(encoder="concat")
    first = train(cfg, run_dir=tmp_path / "r", progress=False)
    again = train(cfg, run_dir=tmp_path / "r", progress=False)
    assert again.cached and again.trainer is None and again.test == first.test
    assert [m["eval_mean"] for m in again.metrics] == [m["eval_mean"] for m in first.metrics]
    forced = train(cfg, run_dir=tmp_path / "r", progress=False, force=True)
    assert not forced.cached and forced.completed
    other = _cfg(encoder="concat", seed=1)
    with pytest.raises(ValueError, match="different config"):
        train(other, run_dir=tmp_path / "r", progress=False)
    assert runs.run_dir_for(cfg) != runs.run_dir_for(other)


def test_crafted_checkpoint_is_refused(tmp_path):
    cfg = _cfg(encoder="concat")
    store = runs.RunStore(tmp_path / "r")
    store.init(cfg)

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    with open(store.checkpoint_path, "wb") as f:
        pickle.dump({"format": 1, "payload": Evil()}, f)
    with pytest.raises(ValueError, match="refusing to load checkpoint"):
        train(cfg, run_dir=tmp_path / "r", progress=False)
    torch.save({"x": Evil()}, store.checkpoint_path)  # a torch.save file with a non-tensor object
    with pytest.raises(ValueError, match="refusing to load checkpoint"):
        runs.load_checkpoint(store.checkpoint_path)
    with pytest.raises(ValueError, match="only tensors"):
        runs.save_checkpoint(tmp_path / "c.pt", {"obj": Evil()})


def test_diverging_envs_are_terminated_reset_and_training_continues(tmp_path):
    """A huge forcing in envs 0 and 1 (every controlled step) blows their fields up: they terminate, are
    reset in the same step, the buffer stays finite and holds the terminations, training finishes."""
    def inject(env):
        orig = env.forcing_spectral

        def forcing(mu, u=None):
            f = orig(mu, u)
            if u is not None:
                f = f.clone()
                f[:2] = f[:2] + 1e4 * env._c_hat
            return f

        env.forcing_spectral = forcing

    cfg = _cfg(encoder="mlp")
    res = train(cfg, run_dir=tmp_path / "d", progress=False, env_hook=inject)
    rb = res.trainer.rb
    assert res.completed
    for name in ("obs", "action", "reward", "next_obs", "mu"):
        assert torch.isfinite(getattr(rb, name)).all(), name
    n = rb.size
    assert n == cfg.vector_steps
    assert rb.terminated[:n, :2].all()  # the diverging envs terminate every step
    assert not rb.terminated[:n, 2:].any()
    assert (rb.reward[:n, :2] < rb.reward[:n, 2:].min()).all()  # a large, finite penalty
    assert all(math.isfinite(m["critic_loss"]) for m in res.metrics)


def test_nan_actions_from_a_broken_policy_raise_a_clear_error(tmp_path):
    def break_actor(tr, row):
        with torch.no_grad():
            for p in tr.agent.actor_parameters():
                p.fill_(float("nan"))

    cfg = _cfg(encoder="mlp")
    with pytest.raises(FloatingPointError, match="non-finite actions"):
        train(cfg, run_dir=tmp_path / "n", progress=False, callback=break_actor)


def test_load_trained_reproduces_final_policy(tmp_path):
    cfg = _cfg(encoder="kan")
    res = train(cfg, run_dir=tmp_path / "k", progress=False)
    tr = load_trained(tmp_path / "k")
    assert isinstance(tr, Trainer)
    t1 = final_test(res.trainer)
    t2 = final_test(tr)
    assert t1["per_mu_mean"] == t2["per_mu_mean"]
    assert tr.rb is None  # evaluation only: no replay buffer allocated
    with pytest.raises(RuntimeError, match="replay buffer"):
        tr.env_step()


@pytest.mark.parametrize("scale", ["none", "return"])
def test_critic_rewards_carry_the_scaler_factor_and_the_gain(scale):
    cfg = _cfg(encoder="concat", reward_scale=scale, reward_gain=10.0, final_test=False)
    res = train(cfg, run_dir=None, progress=False)
    tr = res.trainer
    factor = float(tr.rew_scaler.scale)
    assert (factor == 1.0) == (scale == "none")  # "return" divides by a std measured from the run's rewards
    r = torch.tensor([-0.5, -0.01, 0.0])
    assert torch.allclose(tr.critic_rewards(r), r * 10.0 * factor)
    with pytest.raises(ValueError, match="reward_gain"):
        cfg.replace(reward_gain=0.0)


def test_target_weights_are_generated_once_per_polyak_step_and_stay_exact():
    cfg = _cfg(encoder="mlp", final_test=False)
    tr = train(cfg, run_dir=None, progress=False).trainer
    if tr.grad_steps % 2 == 0:
        tr.update()  # start after a Polyak step, so the 4 updates below end on a critic-only one
    calls = []
    orig = tr.target.actor_weights
    tr.target.actor_weights = lambda mu, **kw: calls.append(1) or orig(mu, **kw)
    g0 = tr.grad_steps
    for _ in range(4):
        tr.update()
    assert tr.grad_steps - g0 == 4 and len(calls) == 2  # policy_delay = 2: one target generation per Polyak step
    assert tr._target_cache is not None  # generated by the last update, after the last Polyak step
    cached_a, cached_c = tr.target_weights()
    fresh_a = orig(tr.mu_all)  # the targets after the last Polyak step
    for c, f in zip(cached_a.layers, fresh_a.layers):
        for tc, tf in zip(c, f):
            assert torch.equal(tc, tf)
    for cw, fw in zip(cached_c, tr.target.critic_weights(tr.mu_all)):
        assert all(torch.equal(tc, tf) for c, f in zip(cw.layers, fw.layers) for tc, tf in zip(c, f))


def test_actor_step_reads_critic_weights_from_before_the_critic_step():
    """Algorithm 1: the actor step gets the critic-1 weights generated for that step's critic update, i.e. from
    before it."""
    cfg = _cfg(encoder="mlp", final_test=False)
    tr = train(cfg, run_dir=None, progress=False).trainer
    for opt in (tr.opt_critic, tr.opt_actor):  # the cosine schedule ended at lr 0
        for g in opt.param_groups:
            g["lr"] = 1e-3
    if tr.grad_steps % 2 == 1:
        tr.update()  # the next update is a critic-only one
    tr.update()
    with torch.no_grad():  # no power iteration: exactly the weights the next critic step generates
        before = [t.clone() for t in tr.agent.critic_weights(tr.mu_all)[0].layers[0]]
    seen = []
    orig = tr._actor_fn
    tr._actor_fn = lambda o, mu, cw, y: seen.append([t.clone() for t in cw[0][0]]) or orig(o, mu, cw, y)
    tr.update()  # critic step, then the actor step
    assert len(seen) == 1
    with torch.no_grad():
        after = tr.agent.critic_weights(tr.mu_all)[0].layers[0]
    assert (after[0] - before[0]).abs().max() > 1e-4  # the critic step moved the generated W
    assert all(torch.allclose(s, e, atol=1e-6, rtol=1e-5) for s, e in zip(seen[0], before))


def test_fast_path_bf16_autocast_matches_plain_losses_on_a_fixed_batch():
    """Correctness guard for the fast path: on one fixed batch the bf16-autocast critic loss equals the
    float32 loss within 5 % (bf16 keeps 8 mantissa bits; the losses are sums over 25 × 45 quantile pairs)."""
    import dataclasses

    cfg = make_config("smoke", encoder="mlp")
    tr = Trainer(cfg)
    for _ in range(12):  # fill the buffer with random-action transitions, no updates needed
        obs = tr.obs
        a = torch.rand(cfg.num_envs, 8, generator=tr.gen) * 2 - 1
        nobs, r, te, trn, info = tr.env.step(a)
        tr.rb.add(obs, a, r, info["final_obs"], te, trn, tr.env.mu_tilde)
        tr.obs = nobs
    g = torch.Generator().manual_seed(0)
    b = tr.rb.sample(64, g)
    args = (b["obs"], b["next_obs"], b["action"], b["mu"], b["reward_n"], b["discount"])
    state, weights = tr.gen.get_state(), {k: v.clone() for k, v in tr.agent.state_dict().items()}

    def loss(autocast):
        tr.gen.set_state(state)  # the same target-smoothing noise
        tr.agent.load_state_dict(weights)  # and the same spectral-norm vectors (a training forward advances them)
        tr.cfg = dataclasses.replace(cfg, autocast=autocast)
        return tr.critic_loss(*args)[0].item()

    plain, fast = loss("none"), loss("bf16")
    assert abs(fast - plain) <= 0.05 * abs(plain), (plain, fast)
    assert fast != plain  # bf16 really ran
    assert loss("none") == plain  # and the plain path is deterministic


def test_compiled_env_step_matches_eager():
    from hfrl.physics.ks import KuramotoSivashinsky, random_fields

    eager, comp = KuramotoSivashinsky(), KuramotoSivashinsky(compile=True)
    v = eager.to_spectral(random_fields(eager, 16, generator=torch.Generator().manual_seed(0)))
    f = eager.forcing_to_spectral(0.2 * torch.cos(4 * math.pi * eager.x / 22.0))
    a, c = eager.step_spectral(v, f, 4, mean=0.0), comp.step_spectral(v, f, 4, mean=0.0)
    assert (a - c).abs().max() < 1e-5 * a.abs().max()


#: Run folders of cpu-profile configs as notebooks 02-04 named them on 2026-12-24 (2f7fbd4), before fields were
#: removed from TrainConfig and the profiles were rewritten as tables: a stored run keeps its folder.
STORED_RUNS = {("mlp", 1, 0, 1): "mlp-tqc_gs1_s0_c1_68898507e3", ("mlp", 2, 1, 1): "mlp-tqc_gs2_s1_c1_01954b411e",
               ("kan", 1, 0, 2): "kan-tqc_gs1_s0_c2_e678b3be9e", ("concat", 1, 0, 3): "concat-tqc_gs1_s0_c3_90d03db6e4",
               ("fourier", 1, 0, 2): "fourier-tqc_gs1_s0_c2_12adc2ee78"}


@pytest.mark.parametrize("key", list(STORED_RUNS))
def test_cpu_profile_runs_keep_their_stored_folder_names(key):
    from hfrl.experiments.runs import run_name

    encoder, gs, seed, case = key
    assert run_name(make_config("cpu", encoder=encoder, gs=gs, seed=seed, case=case)) == STORED_RUNS[key]


def test_config_hash_ignores_later_fields_at_their_default():
    from hfrl.experiments.runs import HASH_IF_NON_DEFAULT, config_hash

    cfg = make_config("smoke")
    for k, v in (("autocast", "bf16"), ("model_actor_steps", 3), ("kappa", 0.5), ("reward_gain", 2.0)):
        assert k in HASH_IF_NON_DEFAULT and config_hash(cfg.replace(**{k: v})) != config_hash(cfg)
    ft = cfg.replace(finetune_iters=3, finetune_horizon=8)
    assert config_hash(ft) != config_hash(cfg)
    assert config_hash(ft.replace(finetune_late_batch=2)) != config_hash(ft)
    assert config_hash(cfg.replace(encoder="concat", compile_agent="default")) != config_hash(cfg.replace(encoder="concat"))
    assert config_hash(cfg.replace(overlap_updates=True)) == config_hash(cfg)


def test_run_from_an_older_results_version_is_not_reused(tmp_path):
    cfg = _cfg(encoder="concat", final_test=False)
    res = train(cfg, run_dir=tmp_path / "v", progress=False)
    meta = json.loads((res.run_dir / "config.json").read_text())
    meta["hash"] = "0123456789"  # as written by an earlier RESULTS_VERSION
    (res.run_dir / "config.json").write_text(json.dumps(meta))
    assert not runs.RunStore(res.run_dir).is_complete_for(cfg)
    with pytest.raises(ValueError, match="RESULTS_VERSION"):
        train(cfg, run_dir=tmp_path / "v", progress=False)
    assert not train(cfg, run_dir=tmp_path / "v", progress=False, force=True).cached


def test_final_checkpoint_without_results_refuses_to_restart(tmp_path):
    cfg = make_config("smoke", encoder="concat", total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5)
    res = train(cfg, run_dir=tmp_path / "run", progress=False)
    (res.run_dir / "test.json").unlink()  # as if killed while writing results
    with pytest.raises(ValueError, match="final checkpoint"):
        train(cfg, run_dir=res.run_dir, progress=False)
    assert train(cfg, run_dir=res.run_dir, progress=False, force=True).completed


def test_stratified_sampling_draws_every_env_equally_grouped_by_mu():
    cfg = _cfg(encoder="mlp", final_test=False, sampling="stratified")
    tr = train(cfg, run_dir=None, progress=False).trainer
    per_env = cfg.batch_size // cfg.num_envs
    envs = tr._strat_envs
    assert torch.equal(torch.bincount(envs, minlength=cfg.num_envs), torch.full((cfg.num_envs,), per_env))
    b = tr.rb.sample(cfg.batch_size, tr.gen, envs=envs)
    assert torch.equal(b["mu"], tr._strat_mu)  # the constant μ̃ column the update uses is the batch's own
    assert bool((tr._strat_mu[1:] >= tr._strat_mu[:-1]).all())  # grouped by μ̃: no gather/scatter needed
    with pytest.raises(ValueError, match="multiple of num_envs"):
        _cfg(sampling="stratified", batch_size=cfg.num_envs * per_env + 1)
    with pytest.raises(ValueError, match="sampling"):
        _cfg(sampling="sorted")


def test_stratified_update_makes_no_host_sync(tmp_path):
    """Host–device syncs: after its first batch, a stratified update and the act step read nothing back
    from the device — no torch.unique, torch.equal, .item(), .tolist() or bool(tensor). On CUDA each of those
    would stall the stream; on CPU we count the calls."""
    env_kwargs = dict(check_actions_every=10_000)  # the env's own amortised action check is not the update's
    cfg = _cfg(encoder="mlp", final_test=False, sampling="stratified", env_kwargs=env_kwargs)
    tr = train(cfg, run_dir=tmp_path / "s", progress=False).trainer
    tr.update()  # the run's grouping is computed once (one host read), then reused
    tr.act(tr.obs)
    calls = []

    def spy(name, fn):
        def wrapped(*a, **k):
            calls.append(name)
            return fn(*a, **k)
        return wrapped

    with pytest.MonkeyPatch.context() as mp:
        for name in ("unique", "equal"):
            mp.setattr(torch, name, spy(name, getattr(torch, name)))
        for name in ("item", "tolist", "__bool__"):
            mp.setattr(torch.Tensor, name, spy(name, getattr(torch.Tensor, name)))
        for _ in range(4):
            tr.update()
            tr.act(tr.obs)
    assert calls == []
    # the same probe sees the uniform sampler's per-batch grouping (so the probe can fail)
    cfg_u = cfg.replace(sampling="uniform")
    tr_u = train(cfg_u, run_dir=tmp_path / "u", progress=False).trainer
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch.Tensor, "tolist", spy("tolist", torch.Tensor.tolist))
        tr_u.update()
    assert "tolist" in calls


def test_kappa_reaches_the_critic_loss():
    """``kappa`` is the quantile-Huber threshold of the trainer's TQC loss (checked against the loss function
    called directly on the same quantiles and targets)."""
    import dataclasses

    from hfrl.agents import critics as C

    cfg = make_config("smoke", encoder="concat")
    tr = Trainer(cfg)
    for _ in range(6):
        obs, a = tr.obs, torch.rand(cfg.num_envs, 8, generator=tr.gen) * 2 - 1
        nobs, r, te, trn, info = tr.env.step(a)
        tr.rb.add(obs, a, r, info["final_obs"], te, trn, tr.env.mu_tilde)
        tr.obs = nobs
    b = tr.rb.sample(32, torch.Generator().manual_seed(0))
    args = (b["obs"], b["next_obs"], b["action"], b["mu"], b["reward_n"] * 100, b["discount"])
    state = tr.gen.get_state()
    losses = {}
    for kappa in (1.0, 0.01):
        tr.cfg = dataclasses.replace(cfg, kappa=kappa)
        tr.gen.set_state(state)
        loss, q, _ = tr.critic_loss(*args)
        tr.gen.set_state(state)  # the same smoothing noise → the same target, rebuilt here independently
        noise = torch.randn((32, 8), generator=tr.gen)
        with torch.no_grad():
            a2 = C.smoothed_target_action(tr.target.act(args[1], args[3]), cfg.policy_noise, cfg.noise_clip, noise=noise)
            y = C.tqc_target(tr.target.q_values(args[1], a2, args[3]), args[4], args[5], cfg.top_drop)
        torch.testing.assert_close(loss, C.quantile_huber_loss(q, y, kappa=kappa))
        losses[kappa] = loss.item()
    assert losses[0.01] < 0.1 * losses[1.0]  # errors of order 1: the linear branch κ(|δ| − κ/2) is far smaller


@pytest.mark.parametrize("kw", [dict(encoder="concat"), dict(encoder="mlp", agent_kwargs={**SMALLEST, "plain_part": "critics"})])
def test_actor_step_adds_no_gradient_to_plain_critic_weights(kw):
    """The actor loss differentiates critic 1 with respect to the action only: after an update that ends with
    an actor step, the plain critics' gradients are exactly those their own step used, and the actor's are set."""
    tr = train(_cfg(final_test=False, **kw), run_dir=None, progress=False).trainer
    if tr.grad_steps % 2 == 0:
        tr.update()  # the next update ends with an actor step
    crit = list(tr.agent.critic_parameters())
    seen = []
    step = tr.opt_critic.step
    tr.opt_critic.step = lambda *a, **k: seen.append([p.grad.clone() for p in crit]) or step(*a, **k)
    tr.update()
    assert len(seen) == 1 and tr.actor_steps > 0
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in tr.agent.actor_parameters())
    assert all(torch.equal(p.grad, g) for p, g in zip(crit, seen[0]))


def _model_return_by_env(tr, y0, mu, K, cw):
    """The K-step model objective rebuilt through the public env: a fresh KSControlEnv holding the sampled
    fields, stepped with the evaluation policy (``Trainer.policy_for``); raw rewards × the critics' factor,
    then critic 1's mean quantile at π(y_K). Returns (per-sample values, the fields after K steps)."""
    from hfrl.physics.env import KSControlEnv

    cfg = tr.cfg
    env = KSControlEnv(y0.shape[0], cfg.case, mu=(mu / tr.env.mu_scale).double(), seed=5, episode_steps=cfg.episode_steps,
                       staggered=False, dtype=tr.dtype, **tr.env_kwargs)
    env.reset()
    env.v = env.ks.to_spectral(y0)  # the sampled fields, at t = 0 (no time limit within K steps)
    policy = tr.policy_for()(env)
    y, ret, factor = y0, torch.zeros(y0.shape[0], dtype=tr.dtype), float(tr.rew_scaler.scale) * cfg.reward_gain
    for t in range(K):
        y, r, term, trunc, _ = env.step(policy(y))
        assert not bool((term | trunc).any())
        ret = ret + cfg.gamma ** t * factor * r
    q = tr.agent.q1(tr.normalize(y), policy(y), mu, cw)
    return ret + cfg.gamma ** K * q.mean(-1), y


@pytest.mark.parametrize("encoder,case", [("concat", 1), ("mlp", 1), ("mlp", 3)])
def test_model_actor_steps_adds_the_envs_own_rewards_before_the_critics_value(encoder, case):
    """``model_actor_steps`` K: the actor loss is −mean[Σ_{t<K} γ^t r̃_t + γ^K Q₁(s_K, π(s_K))] with the states,
    rewards and actions of the real env stepped by the evaluation policy (rebuilt here through the public env);
    K = 0 is Algorithm 1's −mean Q₁(s, π(s)); a row that leaves the env's bounds is left out."""
    K = 3
    tr = train(_cfg(encoder=encoder, case=case, final_test=False, rollout_mu=(), model_actor_steps=K),
               run_dir=None, progress=False).trainer
    b = tr.rb.sample(16, torch.Generator().manual_seed(3))
    y0, mu = b["obs"], b["mu"]
    with torch.no_grad():
        cw = tr.agent.critic_weights(tr.mu_all, presorted=True) if encoder != "concat" else [None, None]
        layers = [None if w is None else w.layers for w in cw]
        cwg = None if cw[0] is None else cw
        loss = tr._actor_core(tr.normalize(y0), mu, layers, y0)
        want, yK = _model_return_by_env(tr, y0, mu, K, cwg)
        torch.testing.assert_close(loss, -want.mean(), rtol=1e-5, atol=1e-6)
        assert float((yK - y0).abs().max()) > 0.1  # the fields did move
        # a field that leaves the env's bounds (it would terminate) is left out of the mean
        bad = y0.clone()
        bad[0] = 40 * torch.sin(2 * math.pi * tr.env.ks.x / tr.env.L).to(bad.dtype) + (0.5 if case == 3 else 0.0)
        loss_bad = tr._actor_core(tr.normalize(bad), mu, layers, bad)
        torch.testing.assert_close(loss_bad, -want[1:].mean(), rtol=1e-5, atol=1e-6)
        tr.cfg = tr.cfg.replace(model_actor_steps=0)
        q0 = tr.agent.q1(tr.normalize(y0), tr.policy_for()(_Holder(mu / tr.env.mu_scale, tr.env.mu_scale))(y0), mu, cwg)
        torch.testing.assert_close(tr._actor_core(tr.normalize(y0), mu, layers, y0), -q0.mean(), rtol=1e-5, atol=1e-6)


class _Holder:
    """The two env attributes ``make_policy_for`` reads (μ per row and μ̃)."""

    def __init__(self, mu, scale):
        self.mu, self.mu_tilde = mu, mu * scale


def test_model_actor_gradient_goes_through_the_solver():
    """The K-step objective's gradient in the actor's parameters is the full derivative through the solver
    steps (float64, central differences along a random direction), and it differs from the gradient with the
    rolled-out fields detached from the actions (so the model path is really in it)."""
    tr = train(_cfg(encoder="mlp", dtype="float64", final_test=False, rollout_mu=(), model_actor_steps=2,
                    agent_kwargs={**SMALLEST, "hidden_act": "silu"}), run_dir=None, progress=False).trainer
    tr.agent.eval()  # no spectral-norm power iteration between the evaluations; SiLU: no kinks for the differences
    b = tr.rb.sample(8, torch.Generator().manual_seed(4))
    y0, mu = b["obs"], b["mu"]
    with torch.no_grad():
        layers = [w.layers for w in tr.agent.critic_weights(tr.mu_all, presorted=True)]
    params = [p for p in tr.agent.actor_parameters() if p.requires_grad]
    loss = tr._actor_core(tr.normalize(y0), mu, layers, y0)
    grads = torch.autograd.grad(loss, params)
    gen = torch.Generator().manual_seed(0)
    dirs = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params]
    slope = sum((g * d).sum() for g, d in zip(grads, dirs))
    eps, vals = 1e-5, []
    with torch.no_grad():
        for sign in (1, -1):
            for p, d in zip(params, dirs):
                p.add_(sign * eps * d)
            vals.append(tr._actor_core(tr.normalize(y0), mu, layers, y0))
            for p, d in zip(params, dirs):
                p.sub_(sign * eps * d)
    fd = (vals[0] - vals[1]) / (2 * eps)
    torch.testing.assert_close(slope, fd, rtol=1e-5, atol=1e-9)
    step = tr.env.ks.step_spectral
    tr.env.ks.step_spectral = lambda v, f, n, mean=None: step(v.detach(), f.detach(), n, mean=mean)
    cut = torch.autograd.grad(tr._actor_core(tr.normalize(y0), mu, layers, y0), params)
    tr.env.ks.step_spectral = step
    assert float(sum(((g - c) * d).sum() for g, c, d in zip(grads, cut, dirs)).abs()) > 1e-3 * float(slope.abs())


def test_model_actor_steps_is_validated():
    with pytest.raises(ValueError, match=r"model_actor_steps=-1 is invalid; allowed: an int in \[0, episode_steps=16\]"):
        _cfg(model_actor_steps=-1)
    with pytest.raises(ValueError, match="model_actor_steps"):
        _cfg(model_actor_steps=17)
    assert make_config("smoke", model_actor_steps="4").model_actor_steps == 4
    # the cpu profile's K = 2 in case 1 and 5 in the tracking cases 2-3 (CASE_OVERRIDES); an explicit K holds in
    # every case, and K = 0 gives the model-free variant
    assert make_config("cpu").model_actor_steps == 2 and make_config("cpu", case=1).model_actor_steps == 2
    assert make_config("cpu", case=2).model_actor_steps == 5 and make_config("cpu", case=3).model_actor_steps == 5
    assert make_config("cpu", case=3, model_actor_steps=2).model_actor_steps == 2
    assert make_config("cpu", model_actor_steps=0).model_actor_steps == 0
    assert make_config("paper").model_actor_steps == 0 and make_config("smoke").model_actor_steps == 0


def _ended_pid() -> int:
    """The pid of a process that has just exited (so no process on this host has it, barring reuse)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", ""])
    proc.wait()
    return proc.pid


def test_a_run_being_trained_by_another_process_is_refused_and_a_stale_lock_is_taken_over(tmp_path):
    import os
    import socket

    cfg, host = _cfg(encoder="concat"), socket.gethostname()
    store = runs.RunStore(tmp_path / "r")
    store.path.mkdir(parents=True)
    store.lock_path.write_text(f"{host} {os.getppid()}\n")  # a live process on this host
    with pytest.raises(runs.RunLockedError, match=f"{host} {os.getppid()}"):
        train(cfg, run_dir=store.path, progress=False)
    assert not store.config_path.exists() and store.lock_holder() == f"{host} {os.getppid()}"  # nothing touched
    store.lock_path.write_text(f"other-host {os.getpid()}\n")  # another host's process cannot be checked
    with pytest.raises(runs.RunLockedError, match="other-host"):
        train(cfg, run_dir=store.path, progress=False)
    old = time.time() - runs.LOCK_STALE_S - 60  # ... until it has gone unrefreshed for LOCK_STALE_S
    os.utime(store.lock_path, (old, old))
    store.lock()
    assert store.lock_holder() == f"{host} {os.getpid()}"
    store.unlock()

    store.lock_path.write_text(f"{host} {_ended_pid()}\n")  # its process has ended: taken over
    os.utime(store.lock_path, (old, old))
    held = []

    def seen(tr, row):  # during training the lock is this process's, refreshed at every evaluation
        held.append((store.lock_holder(), time.time() - store.lock_path.stat().st_mtime < 60))
        os.utime(store.lock_path, (old, old))  # so the next evaluation must refresh it

    res = train(cfg, run_dir=store.path, progress=False, callback=seen)
    assert res.completed and len(held) >= 2 and set(held) == {(f"{host} {os.getpid()}", True)}
    assert store.lock_holder() is None  # released at the end

    store.lock_path.write_text(f"{host} {os.getppid()}\n")
    assert train(cfg, run_dir=store.path, progress=False).cached  # reading a completed run needs no lock
    with pytest.raises(runs.RunLockedError):
        train(cfg, run_dir=store.path, progress=False, force=True)
    assert store.test_path.exists()  # the refused force cleared nothing


def test_taking_over_a_stale_lock_never_removes_a_live_one_created_meanwhile(tmp_path, monkeypatch):
    # Two processes find the same stale lock; the faster takes it over before the slower acts on what it read.
    # The slower one must then be refused, and the faster one's lock must stay.
    import os
    import socket

    host = socket.gethostname()
    stale, live = f"{host} {_ended_pid()}", f"{host} {os.getppid()}"  # the faster process: a live pid
    store = runs.RunStore(tmp_path / "r")
    store.path.mkdir(parents=True)
    store.lock_path.write_text(live + "\n")
    reads = iter([stale])  # the slower process read the lock before it was taken over
    real = runs.RunStore.lock_holder
    monkeypatch.setattr(runs.RunStore, "lock_holder", lambda self: next(reads, None) or real(self))
    with pytest.raises(runs.RunLockedError, match=live):
        store.lock()
    assert real(store) == live and sorted(p.name for p in store.path.iterdir()) == [".lock"]  # no temporary left

    store.lock_path.write_text(stale + "\n")  # with no race, the stale lock is taken over
    store.lock()
    assert real(store) == f"{host} {os.getpid()}"
    store.unlock()


def test_the_lock_is_released_when_training_raises_and_a_process_cannot_lock_a_run_twice(tmp_path):
    cfg = _cfg(encoder="concat")
    store = runs.RunStore(tmp_path / "r")

    def kill(tr, row):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, run_dir=store.path, progress=False, callback=kill)
    assert store.lock_holder() is None and store.checkpoint_path.exists()
    store.lock()
    with pytest.raises(runs.RunLockedError, match="being trained"):
        store.lock()  # the same process, e.g. two threads of one kernel
    with pytest.raises(runs.RunLockedError):
        train(cfg, run_dir=store.path, progress=False)
    store.unlock()
    assert train(cfg, run_dir=store.path, progress=False).completed  # resumes once the lock is gone


# --------------------------------------------------------------------------------------------------------------
# overlap_updates: every critic step on a second thread, beside the actor step or the next env step
# --------------------------------------------------------------------------------------------------------------
def _spy_critic_steps(monkeypatch):
    """Record the thread of every critic step."""
    import threading

    names = []
    orig = Trainer._critic_step

    def spy(self, loss_c):
        names.append(threading.current_thread().name)
        return orig(self, loss_c)

    monkeypatch.setattr(Trainer, "_critic_step", spy)
    return names


def _spy_backward_threads(monkeypatch):
    """Record the thread of every backward pass (``Tensor.backward`` goes through ``torch.autograd.backward``)."""
    import threading

    names = []
    orig = torch.autograd.backward

    def spy(*a, **k):
        names.append(threading.current_thread().name)
        return orig(*a, **k)

    monkeypatch.setattr(torch.autograd, "backward", spy)
    return names


# the cpu profile's path (equivariant actor over D4, 2 model steps) on the smoke profile's sizes
@pytest.mark.parametrize("encoder,gs,critic", [("mlp", 1, "tqc"), ("kan", 1, "tqc"), ("fourier", 2, "tqc"),
                                               ("mlp", 1, "td3")])
def test_overlap_updates_trains_bit_for_bit_like_the_serial_update(tmp_path, monkeypatch, encoder, gs, critic):
    names = _spy_critic_steps(monkeypatch)
    passes = _spy_backward_threads(monkeypatch)
    kw = dict(encoder=encoder, gs=gs, critic=critic, symmetry="equivariant", mu_flip=True, obs_norm=False,
              model_actor_steps=2, agent_kwargs={**SMALLEST, "critic_hidden_layers": 2})
    res = {}
    for on in (False, True):
        names.clear()
        passes.clear()
        res[on] = train(_cfg(overlap_updates=on, **kw), run_dir=tmp_path / str(on), progress=False)
        tr = res[on].trainer
        n, n_actor = tr.grad_steps, tr.actor_steps
        second = sum(p.startswith("hfrl-critic-step") for p in passes)
        assert n_actor > 0 and n - n_actor > 0
        if on:
            # at an actor step the whole critic step ran on the second thread (beside the actor step); otherwise
            # the two critics' backward passes ran side by side, critic 1's there and critic 2's here
            assert len(names) == n_actor and all(x.startswith("hfrl-critic-step") for x in names)
            assert second == n and len(passes) == n + n_actor + (n - n_actor)
        else:  # serial: one critic and one actor backward per step, all on this thread
            assert len(names) == n and second == 0 and len(passes) == n + n_actor
    a, b = res[False].trainer, res[True].trainer
    for x, y in ((a.agent, b.agent), (a.target, b.target)):
        sa, sb = x.state_dict(), y.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    for opt in ("opt_actor", "opt_critic"):
        sa, sb = getattr(a, opt).state_dict()["state"], getattr(b, opt).state_dict()["state"]
        assert all(torch.equal(sa[i][k], sb[i][k]) for i in sa for k in sa[i])
    assert _metrics_without_wall(tmp_path / "False" / "metrics.csv") == \
        _metrics_without_wall(tmp_path / "True" / "metrics.csv")
    assert _test_without_wall(tmp_path / "False" / "test.json") == _test_without_wall(tmp_path / "True" / "test.json")


def test_overlap_updates_is_not_part_of_a_runs_identity(tmp_path):
    cfg = _cfg(encoder="mlp")
    on = cfg.replace(overlap_updates=True)
    assert on == cfg and runs.config_hash(on) == runs.config_hash(cfg)
    first = train(cfg, run_dir=tmp_path / "r", progress=False)
    again = train(on, run_dir=tmp_path / "r", progress=False)  # the serial run's results are this run's
    assert first.completed and again.cached
    with pytest.raises(ValueError, match=r"TrainConfig\.overlap_updates=.*True or False"):
        cfg.replace(overlap_updates="yes")


@pytest.mark.parametrize("kw,why", [
    (dict(encoder="concat"), "plain networks"),
    (dict(encoder="mlp", agent_kwargs={**SMALLEST, "plain_part": "critics"}), "plain networks"),
])
def test_overlap_updates_stays_serial_where_the_actor_step_reads_the_critic_step(monkeypatch, kw, why):
    from hfrl.training.overlap import overlap_blocker

    names = _spy_critic_steps(monkeypatch)
    tr = train(_cfg(overlap_updates=True, final_test=False, **kw), run_dir=None, progress=False).trainer
    assert why in overlap_blocker(tr.cfg, tr.agent, tr.device)
    assert tr.actor_steps > 0 and names and not any(n.startswith("hfrl-critic-step") for n in names)
    assert "CUDA" in overlap_blocker(tr.cfg, tr.agent, torch.device("cuda"))


def test_an_error_in_the_overlapped_critic_step_reaches_the_caller(monkeypatch):
    import threading

    def broken(self, loss_c):
        if threading.current_thread().name.startswith("hfrl-critic-step"):
            raise RuntimeError("critic step failed")
        Trainer._optimise(self, loss_c, self.opt_critic, self.sched_critic, self.agent.critic_parameters)

    monkeypatch.setattr(Trainer, "_critic_step", broken)
    with pytest.raises(RuntimeError, match="critic step failed"):
        train(_cfg(encoder="mlp", overlap_updates=True, final_test=False), run_dir=None, progress=False)


def test_a_run_trained_on_cpu_0_is_resumed_and_reused_as_the_cpu_run():
    a = train(_cfg(encoder="concat", final_test=False, device="cpu:0"), progress=False, stop_after_evals=1)
    assert not a.completed and a.trainer.device == a.trainer.obs.device == torch.zeros(1).device
    b = train(_cfg(encoder="concat", final_test=False), progress=False)  # the CLI's default device
    assert b.run_dir == a.run_dir and b.completed and not b.cached and b.metrics[0] == a.metrics[0]
    c = train(_cfg(encoder="concat", final_test=False, device="cpu:0"), progress=False)
    assert c.cached and c.run_dir == a.run_dir and c.metrics == b.metrics
    tr = load_trained(a.run_dir, device="cpu:0")
    assert tr.device == next(tr.agent.parameters()).device
