"""Fine-tuning through the solver (hfrl.training.finetune): the objective is the env's own H-step return, a step climbs it,
the stage starts from (and reuses) the run without fine-tuning, and a killed fine-tune resumes exactly."""

import math

import pytest
import torch

from hfrl.experiments import runs
from hfrl.experiments.profiles import make_config
from hfrl.experiments.runner import load_trained, read_finetune_rows, train
from hfrl.physics.env import KSControlEnv
from hfrl.training import finetune

SMALLEST = dict(widths=(4, 8), hidden=8, fourier_features=4, kan_basis=2)


def _cfg(**kw):
    kw.setdefault("agent_kwargs", SMALLEST)
    kw.setdefault("rollout_mu", ())
    return make_config("smoke", **{**dict(finetune_iters=6, finetune_horizon=6, finetune_batch=6, finetune_lr=1e-3), **kw})


@pytest.fixture(autouse=True)
def _runs_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(runs.RUNS_ENV_VAR, str(tmp_path / "runs"))
    monkeypatch.setattr(finetune, "EVAL_EVERY", 2)
    monkeypatch.setattr(finetune, "VAL_EPISODES", 6)
    torch.set_num_threads(1)


@pytest.mark.parametrize("encoder,case", [("mlp", 1), ("concat", 3)])
def test_objective_is_the_envs_own_return_and_a_step_climbs_it(encoder, case):
    """The stage's objective equals the return of the same H steps in a plain KSControlEnv stepped by the
    evaluation policy from the same reset; one small Adam step on a batch raises that batch's objective."""
    cfg = _cfg(encoder=encoder, case=case, final_test=False)
    tr = load_trained(train(finetune.base_config(cfg), progress=False).run_dir)
    tr.cfg = cfg
    stage = finetune.FinetuneStage(tr, cfg)
    with torch.no_grad():
        got = stage.objective(123, 6)
    env = KSControlEnv(6, case, seed=0, mu_grid=cfg.mu_grid, episode_steps=cfg.episode_steps, staggered=False,
                       **tr.env_kwargs)
    y, _ = env.reset(seed=123)
    policy, want = tr.policy_for()(env), torch.zeros(6)
    for _ in range(cfg.finetune_horizon):
        y, r, term, trunc, _ = env.step(policy(y))
        assert not bool(term.any())
        want += r
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    for g in stage.opt.param_groups:
        g["lr"] = 1e-5  # a small step: first order, so it must go uphill on its own batch
    with torch.no_grad():  # (no spectral-norm power iteration either: only with grad, as in training)
        before = float(stage.objective(finetune.TRAIN_SEED, 6).mean())
    stage.step()
    with torch.no_grad():
        after = float(stage.objective(finetune.TRAIN_SEED, 6).mean())
    assert after > before
    assert stage.iteration == 1


def test_late_batch_counts_each_step_after_the_horizon_once_in_expectation():
    """Over t₀ = 1 … E − 1 the late windows cover every step in [H, E) exactly H times and nothing before H; the
    late batch's objective is the plain env's return over its window from the same reset; the loss adds it
    weighted (E − 1)/H to the head batch's, and a killed late-batch fine-tune resumes exactly."""
    cfg = _cfg(encoder="mlp", finetune_horizon=5, finetune_late_batch=4, final_test=False)
    H, E = cfg.finetune_horizon, cfg.episode_steps
    tr = load_trained(train(finetune.base_config(cfg), progress=False).run_dir)
    tr.cfg = cfg
    stage = finetune.FinetuneStage(tr, cfg)
    count = [0] * E
    for t0 in range(1, E):
        a, b = finetune.window(t0, H, E)
        for s in range(a, b):
            count[s] += 1
    assert count == [0] * H + [H] * (E - H)
    starts = {stage.late_window(i)[0] for i in range(200)}
    assert min(starts) == H and max(starts) == E - 1  # t₀ ≥ H windows start at t₀; t₀ < H ones at H
    a, b = stage.late_window(7)
    with torch.no_grad():
        got = stage.objective(55, 4, start=a, steps=b - a)
        head = stage.objective(finetune.TRAIN_SEED + 7, cfg.finetune_batch).mean()
        late = stage.objective(finetune.LATE_SEED + 7, 4, start=a, steps=b - a).mean()
        stage.iteration = 7
        loss = stage.loss()
    env = KSControlEnv(4, cfg.case, seed=0, mu_grid=cfg.mu_grid, episode_steps=E, staggered=False, **tr.env_kwargs)
    y, _ = env.reset(seed=55)
    policy, want = tr.policy_for()(env), torch.zeros(4)
    for t in range(b):
        y, r, term, trunc, _ = env.step(policy(y))
        want += r if t >= a else 0
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(loss, -(head + (E - 1) / H * late))
    # validation: the whole episode's return with a late batch
    with torch.no_grad():
        torch.testing.assert_close(torch.tensor(stage.validate()),
                                   stage.objective(finetune.VAL_SEED, finetune.VAL_EPISODES, steps=E).mean())
    full = train(cfg.replace(final_test=True), progress=False)
    other = runs.runs_root() / "killed_late"
    assert not train(cfg.replace(final_test=True), run_dir=other, progress=False, stop_after_evals=1).completed
    done = train(cfg.replace(final_test=True), run_dir=other, progress=False)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(read_finetune_rows(other)) == strip(read_finetune_rows(full.run_dir))
    assert done.test["returns"] == full.test["returns"]


def test_finetuned_run_reuses_its_base_and_resumes_exactly(tmp_path):
    cfg = _cfg(encoder="mlp")
    base = train(finetune.base_config(cfg), progress=False)
    res = train(cfg, progress=False)
    assert res.completed and not res.cached and res.run_dir != base.run_dir
    assert train(finetune.base_config(cfg), progress=False).cached  # the base was not retrained
    assert res.metrics == base.metrics  # the learning curve is the base run's
    rows = read_finetune_rows(res.run_dir)
    assert [r["iteration"] for r in rows] == [0, 2, 4, 6] and all(r["val_return"] < 0 for r in rows)
    assert all(math.isfinite(v) for r in rows for v in r.values()) and rows[0]["grad_norm"] == 0
    assert rows[-1]["val_return"] > rows[0]["val_return"]  # 6 steps of lr 1e-3 on the smoke policy
    # the fine-tuned policy is what the run folder holds and tests
    a0 = load_trained(base.run_dir).agent.policy_for(torch.zeros(1))(torch.ones(1, 64) * 0.3)
    a1 = load_trained(res.run_dir).agent.policy_for(torch.zeros(1))(torch.ones(1, 64) * 0.3)
    assert float((a0 - a1).abs().max()) > 1e-6
    assert res.test["returns"] != base.test["returns"] and res.test["finetune_wall_s"] > 0
    assert train(cfg, progress=False).cached
    # killed after its first row past the start (iteration 2), resumed: the same rows and test as uninterrupted
    other = tmp_path / "killed"
    part = train(cfg, run_dir=other, progress=False, stop_after_evals=1)
    assert not part.completed and [r["iteration"] for r in read_finetune_rows(other)] == [0, 2]
    done = train(cfg, run_dir=other, progress=False)
    assert done.completed
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert strip(read_finetune_rows(other)) == strip(rows)
    assert done.test["returns"] == res.test["returns"]


def test_finetune_fields_are_validated():
    for field, value, allowed in (("finetune_iters", -1, "an int >= 0"), ("finetune_horizon", 17, "an int in \\[1, episode_steps=16\\]"),
                                  ("finetune_lr", 0, "a finite number > 0"), ("finetune_batch", 0, "an int >= 1"),
                                  ("finetune_late_batch", -1, "an int >= 0")):
        with pytest.raises(ValueError, match=f"{field}={value!r} is invalid; allowed: {allowed}"):
            _cfg(**{field: value})
    with pytest.raises(ValueError, match="finetune_late_batch=2 is invalid; .*finetune_horizon < episode_steps"):
        _cfg(finetune_horizon=16, finetune_late_batch=2)
    make_config("smoke", finetune_horizon=60)  # the default horizon is only checked when fine-tuning is on
    with pytest.raises(ValueError, match="callback and env_hook"):
        train(_cfg(encoder="concat"), progress=False, callback=lambda tr, row: None)


def test_a_fine_tune_being_run_by_another_process_is_refused(tmp_path):
    import os
    import socket

    cfg = _cfg(encoder="concat")
    store = runs.RunStore(tmp_path / "ft")
    store.path.mkdir(parents=True)
    store.lock_path.write_text(f"{socket.gethostname()} {os.getppid()}\n")
    with pytest.raises(runs.RunLockedError, match="being trained"):
        train(cfg, run_dir=store.path, progress=False)
    assert not store.config_path.exists()
    store.lock_path.unlink()
    assert train(cfg, run_dir=store.path, progress=False).completed and store.lock_holder() is None
