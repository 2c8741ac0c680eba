"""Run identity and placement: the device in a run's hash, device names in the training state, the run store's
metadata, and where figures go (the committed figures/ never receive a smoke run's)."""

import json

import pytest
import torch

from hfrl.experiments import evaluation, paths, runs
from hfrl.experiments.profiles import make_config
from hfrl.training.normalizers import RewardScaler, RunningMeanStd
from hfrl.training.replay import NStepReplay
from hfrl.training.symmetry import KSSymmetry

CPU_TENSOR_DEVICE = torch.zeros(1).device  # what a tensor made on the CPU reports


def test_spellings_of_one_device_are_one_run():
    cfg = make_config("smoke")
    assert runs.run_name(cfg.replace(device="cpu:0")) == runs.run_name(cfg)
    assert runs.config_hash(cfg.replace(device="cuda:1")) == runs.config_hash(cfg.replace(device="cuda"))
    # another kind of device computes other results; "auto" keeps the hash every paper-profile run has
    assert runs.config_hash(cfg.replace(device="cuda")) != runs.config_hash(cfg)
    assert runs.config_hash(cfg.replace(device="auto")) != runs.config_hash(cfg)
    assert runs.hash_fields(cfg)["device"] == "cpu" == runs.hash_fields(cfg.replace(device="cpu:3"))["device"]


def test_a_run_stored_under_one_spelling_is_found_under_another(runs_dir):
    cfg = make_config("smoke")
    store = runs.RunStore(runs.run_dir_for(cfg.replace(device="cpu:0")))
    store.init(cfg.replace(device="cpu:0"))
    store.write_test({"final_test": False})
    assert store.path == runs.run_dir_for(cfg) and store.is_complete_for(cfg)
    store.init(cfg)  # the same run: no "different config" refusal


def test_config_json_of_the_paper_profiles_auto_device(runs_dir):
    cfg = make_config("smoke", device="auto")
    store = runs.RunStore(runs.run_dir_for(cfg))
    store.init(cfg)  # "auto" is no torch device name: the device it resolves to is recorded
    meta = json.loads(store.config_path.read_text())
    assert meta["config"]["device"] == "auto" and meta["results_version"] == runs.RESULTS_VERSION
    want = "cpu (" if not torch.cuda.is_available() else torch.cuda.get_device_name()
    assert meta["device_name"].startswith(want)


@pytest.mark.parametrize("device", ["cpu:0", "cpu", torch.device("cpu", 0)])
def test_training_state_reports_the_device_its_tensors_are_on(device):
    rb = NStepReplay(8, 2, 4, 2, n_step=1, device=device)
    rms, scaler = RunningMeanStd((4,), device=device), RewardScaler(2, device=device)
    sym = KSSymmetry(8, 4, device=device)
    for holder, tensor in ((rb, rb.obs), (rms, rms.mean), (scaler, scaler.ret), (sym, sym.obs_idx)):
        assert holder.device == tensor.device == CPU_TENSOR_DEVICE


@pytest.mark.parametrize("device, policy_device", [("cpu:0", "cpu"), ("cpu", "cpu:0")])
def test_evaluation_on_either_spelling_of_the_cpu_gives_the_same_returns(device, policy_device):
    def policy_for(env):
        gain = torch.linspace(-0.5, 0.5, env.N, dtype=torch.float64, device=policy_device)

        def policy(obs):
            u = (obs.double().to(policy_device) * gain).sum(1, keepdim=True)
            return (-u * torch.ones(1, 8, dtype=torch.float64, device=policy_device)).clamp(-1, 1)
        return policy

    kw = dict(case=1, mu_values=[0.0, 0.1], episodes_per_mu=2, episode_steps=8, env_kwargs={"burn_in": 4})
    ref = evaluation.evaluate_policy(policy_for, device="cpu", **kw)
    got = evaluation.evaluate_policy(policy_for, device=device, **kw)
    assert torch.equal(got["returns"], ref["returns"])
    roll = evaluation.record_rollout(policy_for, mu=0.1, T_heat=6, control_from=2, device=device, reward_steps=6)
    assert (roll["rewards"] == evaluation.record_rollout(policy_for, mu=0.1, T_heat=6, control_from=2,
                                                          reward_steps=6)["rewards"]).all()


@pytest.fixture
def no_notebook(monkeypatch, tmp_path):
    """No notebook profile, no figures override, the run store in tmp_path."""
    monkeypatch.setattr("hfrl.experiments.paths._notebook_profile", None)
    monkeypatch.delenv(paths.FIGURES_ENV_VAR, raising=False)
    monkeypatch.setenv(paths.RUNS_ENV_VAR, str(tmp_path / "runs"))
    return tmp_path / "runs"


@pytest.mark.parametrize("given, env", [("smoke", "cpu"), ("auto", "smoke")])
def test_a_smoke_notebooks_figures_never_go_to_the_committed_folder(no_notebook, monkeypatch, given, env):
    monkeypatch.setenv("HFRL_PROFILE", env)
    committed = paths.repo_root() / "figures"
    assert paths.notebook_profile(given) == "smoke"  # -p profile smoke, or HFRL_PROFILE=smoke with profile "auto"
    assert paths.figures_dir() == no_notebook / paths.SMOKE_FIGURES != committed
    assert paths.figures_dir("cpu") == committed


def test_a_cpu_notebooks_figures_go_to_the_committed_folder(no_notebook):
    assert paths.notebook_profile("cpu") == "cpu"
    assert paths.figures_dir() == paths.repo_root() / "figures" and paths.figures_dir("smoke") != paths.figures_dir()
