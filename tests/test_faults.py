"""Bad input and faults at the command line and the run store: each is one line ``error: …`` naming what is wrong,
exit code 2, and nothing made or overwritten in the run store."""

import json
import shutil
import tempfile

import pytest
import torch

from hfrl.__main__ import main
from hfrl.experiments import runs
from hfrl.experiments.profiles import make_config
from hfrl.experiments.runner import load_trained, train

TINY = dict(agent_kwargs=dict(widths=(4, 8), hidden=8, fourier_features=4, kan_basis=2), rollout_mu=(),
            encoder="concat")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished smoke run (trained once for this file); tests work on copies of it."""
    root = tmp_path_factory.mktemp("store")
    cfg = make_config("smoke", **TINY)
    res = train(cfg, run_dir=root / runs.run_name(cfg), progress=False)
    return res.run_dir


@pytest.fixture
def run(trained, runs_dir):
    """A copy of the finished run in this test's run store (same folder name, so the same hash)."""
    return shutil.copytree(trained, runs_dir / trained.name)


def cli(capsys, *args):
    """``python -m hfrl ARGS`` in this process: its exit code and its stderr, which must be one error line."""
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    if code:
        assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return code, err


def _edit_config(run, **changes):
    meta = json.loads((run / "config.json").read_text())
    meta["config"].update(changes)
    (run / "config.json").write_text(json.dumps(meta))


def test_evaluate_refuses_a_config_edited_after_training_and_names_the_fields(run, capsys):
    before = (run / "test.json").read_bytes()
    _edit_config(run, test_episodes=3, episode_steps=12)
    code, err = cli(capsys, "evaluate", run)
    assert code == 2 and "edited after training" in err
    assert "test_episodes (config.json 3, checkpoint 1)" in err and "episode_steps (config.json 12, checkpoint 16)" in err
    assert (run / "test.json").read_bytes() == before  # not re-tested under the edited config
    with pytest.raises(ValueError, match="edited after training"):  # RunFolderError
        load_trained(run)


def test_evaluate_of_a_run_from_an_older_results_version_names_that_version(run, capsys):
    cfg = runs.RunStore(run).read_config()
    old_hash = runs.config_hash(cfg, results_version=2)
    meta = json.loads((run / "config.json").read_text())
    meta["hash"], meta["hfrl_version"] = old_hash, "0.1.0"
    meta.pop("results_version")  # as an hfrl before it was recorded wrote config.json
    (run / "config.json").write_text(json.dumps(meta))
    old = run.rename(run.parent / runs.run_name(cfg).replace(runs.config_hash(cfg), old_hash))
    code, err = cli(capsys, "evaluate", old)
    assert code == 2 and "hfrl 0.1.0 under results version 2" in err and "--force" in err
    assert runs.config_hash(cfg, results_version=1) != old_hash != runs.config_hash(cfg)


def test_evaluate_a_folder_that_does_not_exist_says_so(runs_dir, capsys):
    code, err = cli(capsys, "evaluate", runs_dir / "nope")
    assert code == 2 and "does not exist" in err and "resume" not in err


def test_invalid_json_in_config_json_is_one_line_for_evaluate_and_train(run, capsys):
    (run / "config.json").write_text('{"config": {"case": 1,')
    code, err = cli(capsys, "evaluate", run)
    assert code == 2 and f"{run / 'config.json'} is not valid JSON" in err
    code, err = cli(capsys, "train", "--profile", "smoke", "--run-dir", run, "--no-progress")
    assert code == 2 and "is not valid JSON" in err


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 cut short"])
def test_an_empty_or_truncated_checkpoint_is_one_line(run, capsys, content):
    (run / "checkpoint.pt").write_bytes(content)
    code, err = cli(capsys, "evaluate", run)
    assert code == 2 and "checkpoint.pt" in err and "empty or truncated" in err


@pytest.mark.parametrize("args, says", [
    (["--set", "agent_kwargs.bogus=1"], "TrainConfig.agent_kwargs="),
    (["--set", "env_kwargs.bogus=1"], "TrainConfig.env_kwargs="),
    (["--set", "env_kwargs=notjson"], "--set env_kwargs= expects a JSON object"),
    (["--set", "agent_kwargs=[1]"], "--set agent_kwargs= expects a JSON object"),
    (["--set", "gs"], "--set expects field=value"),
    (["--device", "banana"], "TrainConfig.device='banana'"),
    (["--seed", str(2**70)], "2**63 - 1"),
])
def test_bad_train_options_leave_nothing_in_the_run_store(runs_dir, capsys, args, says):
    code, err = cli(capsys, "train", "--profile", "smoke", "--no-progress", *args)
    assert code == 2 and says in err
    assert not runs_dir.exists() or not any(runs_dir.iterdir())


def test_the_largest_seed_torch_takes_is_allowed():
    cfg = make_config("smoke", seed=2**63 - 1)
    torch.Generator().manual_seed(cfg.seed + 1_000_003)  # the trainer's sampling seed fits too


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_train_on_a_device_this_machine_lacks_leaves_no_folder(runs_dir, capsys):
    code, err = cli(capsys, "train", "--profile", "smoke", "--no-progress", "--device", "cuda")
    assert code == 2 and "device='cuda' is not on this machine" in err
    assert not runs_dir.exists() or not any(runs_dir.iterdir())


def test_a_run_that_fails_before_its_first_checkpoint_leaves_no_folder(runs_dir):
    cfg = make_config("smoke", **TINY)

    def hook(env):
        raise RuntimeError("the envs could not be built")

    with pytest.raises(RuntimeError, match="could not be built"):
        train(cfg, progress=False, env_hook=hook)
    assert not runs.run_dir_for(cfg).exists()


@pytest.fixture
def read_only(monkeypatch):
    """Every new file fails as in a read-only folder (chmod does not stop root)."""
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)


def test_evaluate_and_compare_in_a_read_only_run_store_name_the_path(run, capsys, read_only):
    before = (run / "test.json").read_bytes()
    code, err = cli(capsys, "evaluate", run)
    assert code == 2 and f"cannot write {run / 'test.json'}: Permission denied" in err
    assert (run / "test.json").read_bytes() == before
    code, err = cli(capsys, "compare", "--profile", "smoke", run)
    assert code == 2 and "cannot write" in err and "Permission denied" in err


def test_evaluate_of_an_intact_run_on_another_spelling_of_its_device(run, capsys):
    code, _ = cli(capsys, "evaluate", run, "--device", "cpu:0")
    assert code == 0
    code, err = cli(capsys, "evaluate", run, "--device", "banana")
    assert code == 2 and "device='banana'" in err
