"""Sweeps (hfrl.experiments.sweep): grid expansion, cached execution, failure isolation, submitit's local executor;
the notebooks' parameters (hfrl.experiments.notebook_params)."""

import os

import pytest
from papermill.cli import _resolve_type  # what `papermill -p NAME VALUE` hands the parameters cell

from hfrl.analysis import compare
from hfrl.experiments import runs, sweep
from hfrl.experiments.notebook_params import notebook_list, notebook_variant
from hfrl.experiments.profiles import make_config
from hfrl.training.config import TrainConfig
from hfrl.training.finetune import base_config

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


def test_expand_grid_products_and_validates():
    cfgs = sweep.expand_grid("smoke", {"encoder": ["mlp", "concat"], "gs": [1, 2, 3]}, case=2)
    assert len(cfgs) == 6
    assert {(c.encoder, c.gs) for c in cfgs} == {(e, g) for e in ("mlp", "concat") for g in (1, 2, 3)}
    assert all(c.case == 2 for c in cfgs)
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        sweep.expand_grid("smoke", {"bogus": [1]})
    with pytest.raises(ValueError, match="list of values"):
        sweep.expand_grid("smoke", {"encoder": "mlp"})


def test_policy_label_names_the_plain_part():
    assert sweep.policy_label(make_config("smoke", encoder="kan")) == "kan"
    assert sweep.policy_label(make_config("smoke", encoder="concat")) == "concat"
    assert sweep.policy_label(make_config("smoke", encoder="kan", agent_kwargs={"plain_part": "critics"})) \
        == "kan actor + plain critics"
    assert sweep.policy_label(make_config("smoke", encoder="mlp", agent_kwargs={"plain_part": "actor"})) \
        == "plain actor + mlp critics"
    # the table carries it, so results can be grouped by policy
    assert sweep.run_summary(make_config("smoke", encoder="mlp", agent_kwargs={"plain_part": "actor"}))["policy"] \
        == "plain actor + mlp critics"
    assert sweep.policy_label(make_config("smoke", encoder="concat", finetune_iters=3, finetune_horizon=4)) \
        == "concat + fine-tune"


def test_local_sweep_trains_then_reuses_cache_and_isolates_failures(runs_dir):
    good = sweep.expand_grid("smoke", {"seed": [0, 1]}, encoder="concat", **TINY)
    bad = make_config("smoke", encoder="concat", env_kwargs={"substeps": 0}, **TINY)  # fails at run time
    table = sweep.run_sweep(good + [bad], executor="local", progress=False)
    assert list(table["status"]) == ["complete", "complete", "failed"]
    assert "substeps must be a positive integer" in table["error"].iloc[2]
    assert os.path.exists(table["log"].iloc[2])
    assert table["test_mean"].iloc[:2].notna().all()
    # second call: nothing is retrained (checkpoints untouched) and the table is the same
    ck = [os.path.getmtime(os.path.join(d, "checkpoint.pt")) for d in table["run_dir"].iloc[:2]]
    again = sweep.run_sweep(good, executor="local", progress=False)
    assert [os.path.getmtime(os.path.join(d, "checkpoint.pt")) for d in again["run_dir"]] == ck
    assert list(again["test_mean"]) == list(table["test_mean"].iloc[:2])
    # executor "auto" outside the cpu profile is the local path; unset (None) slurm entries are dropped
    auto = sweep.run_sweep(good, executor="auto", profile="smoke", slurm={"partition": None}, progress=False)
    assert list(auto["test_mean"]) == list(table["test_mean"].iloc[:2])


def test_submitit_local_executor_runs_the_same_code_path(runs_dir):
    cfgs = sweep.expand_grid("smoke", {"seed": [3]}, encoder="concat", **TINY)
    table = sweep.run_sweep(cfgs, executor="submitit-local", progress=False, slurm={"timeout_min": 5})
    assert list(table["status"]) == ["complete"], table.to_dict("records")
    # and the result is the one a local run would have produced (same config → same folder, reused)
    assert sweep.run_sweep(cfgs, executor="local", progress=False)["test_mean"].iloc[0] == table["test_mean"].iloc[0]


def test_a_requeued_slurm_job_releases_its_run_locks_before_it_is_killed(runs_dir):
    cfg = make_config("smoke", encoder="concat", finetune_iters=2, finetune_horizon=2, finetune_batch=2, **TINY)
    ft, base = runs.RunStore(runs.run_dir_for(cfg)), runs.RunStore(runs.run_dir_for(base_config(cfg)))
    ft.lock(), base.lock()  # as while this job trains the fine-tune's base run
    other = runs.RunStore(runs.run_dir_for(cfg.replace(seed=cfg.seed + 1)))
    other.lock()  # a run of another job of this process: not this job's to release
    again = sweep.CheckpointableRun().checkpoint(cfg.to_dict())
    assert ft.lock_holder() is None and base.lock_holder() is None and other.lock_holder() is not None
    assert again.args == (cfg.to_dict(), False)  # submitit requeues the same call


def test_bad_arguments():
    cfgs = sweep.expand_grid("smoke", {"seed": [0]})
    with pytest.raises(ValueError, match="executor"):
        sweep.run_sweep(cfgs, executor="kubernetes")
    with pytest.raises(ValueError, match="workers"):
        sweep.run_sweep(cfgs, executor="process", workers=0)
    with pytest.raises(ValueError, match="configs is empty"):
        sweep.run_sweep([])


def test_notebook_variant_parses_overrides_and_names_their_figures():
    """Notebook 03's ``overrides``: none → the profile's names; a dict or its JSON text (papermill -p) → the same
    fields and a suffix that tells variants apart; the notebook's own fields and non-dicts are refused by name;
    the fields reach the run configs (an unknown one is refused there)."""
    assert notebook_variant(None) == notebook_variant("") == notebook_variant({}) == ({}, "")
    d, sfx = notebook_variant({"model_actor_steps": 5})
    assert d == {"model_actor_steps": 5} and sfx == "_model_actor_steps5"
    assert notebook_variant('{"model_actor_steps": 5}') == (d, sfx)
    # sorted, so the order the fields were given in does not matter; nested values keep their content
    a = notebook_variant({"explore_noise": 0.3, "agent_kwargs": {"actor_skip": True}})
    b = notebook_variant('{"agent_kwargs": {"actor_skip": true}, "explore_noise": 0.3}')
    assert a == b and a[1] == "_agent_kwargsactor_skiptrue_explore_noise0.3"
    assert notebook_variant({"explore_noise": 0.5})[1] != notebook_variant({"explore_noise": 0.3})[1]
    with pytest.raises(ValueError, match=r"overrides may not set \['seed'\]"):
        notebook_variant({"seed": 3, "tau": 0.01}, reserved=("encoder", "seed"))
    for bad in ("not json", "[1, 2]", 5, {1: 2}):
        with pytest.raises(ValueError, match="overrides must be"):
            notebook_variant(bad)
    cfg = sweep.expand_grid("smoke", {"seed": [0]}, **d)[0]
    assert cfg.model_actor_steps == 5 and cfg != sweep.expand_grid("smoke", {"seed": [0]})[0]
    with pytest.raises(ValueError, match="unknown"):
        sweep.expand_grid("smoke", {"seed": [0]}, **notebook_variant({"no_such_field": 1})[0])


def test_notebook_list_takes_papermill_text_and_refuses_what_is_not_a_list():
    """A list parameter given through ``papermill -p`` reaches the notebook as papermill's CLI parses it (text, or
    a number); each form becomes the intended list, never a list of characters; bad values are refused by name."""
    cases = {"[0, 1]": [0, 1], "0,1": [0, 1], " 0, 1 ": [0, 1], "2": [2], "mlp": ["mlp"], "mlp,kan": ["mlp", "kan"],
             '["mlp", "kan"]': ["mlp", "kan"], "0.1125,-0.25": [0.1125, -0.25], "[0.1125, -0.25]": [0.1125, -0.25]}
    for text, want in cases.items():
        got = notebook_list(_resolve_type(text), "seeds")
        assert got == want and all(type(g) is type(w) for g, w in zip(got, want)), (text, got)
    assert notebook_list(None, "seeds", [0, 1, 2, 3]) == [0, 1, 2, 3]
    assert notebook_list(("none", "actor"), "parts") == ["none", "actor"]
    for bad in ("", "[]", "a,,b", "[[0, 1]]", '{"a": 1}', True, {"a": 1}, None):
        with pytest.raises(ValueError, match="^seeds must be"):
            notebook_list(bad, "seeds")


def test_side_by_side_processes_train_on_one_core_each_in_the_same_run_folders():
    cfgs = [make_config("cpu", encoder="mlp", seed=s) for s in (0, 1)]
    assert all(c.overlap_updates for c in cfgs)  # the cpu profile's run alone uses the second core
    two = sweep.execution_dicts(cfgs, "process", 2)
    assert [d["overlap_updates"] for d in two] == [False, False]
    assert [runs.run_dir_for(TrainConfig.from_dict(d)) for d in two] == [runs.run_dir_for(c) for c in cfgs]
    assert [d["overlap_updates"] for d in sweep.execution_dicts(cfgs, "process", 1)] == [True, True]
    assert [d["overlap_updates"] for d in sweep.execution_dicts(cfgs, "local", 2)] == [True, True]
    # alone after all
    assert [d["overlap_updates"] for d in sweep.execution_dicts(cfgs[:1], "process", 2)] == [True]
    assert compare.config_delta(TrainConfig.from_dict(two[0]), "cpu") == {}  # not an override: the same run
    assert notebook_variant({"overlap_updates": False}) == ({"overlap_updates": False}, "")  # the same figures

