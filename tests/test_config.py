"""TrainConfig and the profiles: validation names the field, paper = Table 4, case tables, JSON round trip."""

import json

import pytest

from hfrl.experiments.profiles import PROFILES, make_config, resolve_profile
from hfrl.training.config import TrainConfig


def test_paper_profile_is_table4():
    c = make_config("paper")
    assert (c.num_envs, c.batch_size, c.buffer_size, c.total_env_steps, c.gs) == (1024, 32768, 4_000_000, 7_500_000, 2)
    assert (c.n_step, c.n_quantiles, c.top_drop, c.actor_lr, c.critic_lr, c.tau, c.gamma) == \
        (3, 25, 5, 3e-4, 3e-4, 0.01, 0.99)
    assert (c.random_fraction, c.burn_in, c.staggered, c.explore_noise, c.policy_noise, c.noise_clip,
            c.policy_delay) == (0.05, 100, True, 0.05, 0.2, 0.5, 2)
    assert c.agent_kwargs == {} and c.encoder == "mlp" and c.critic == "tqc"


@pytest.mark.parametrize("profile", PROFILES)
def test_profiles_validate_and_round_trip_json(profile):
    c = make_config(profile)
    text = c.to_json()
    assert TrainConfig.from_json(text) == c
    assert TrainConfig.from_dict(json.loads(text)).validate() == c


def test_overrides_and_string_parsing():
    c = make_config("smoke", encoder="kan", gs="3", actor_lr="1e-3", mu_grid="[0.0, 0.1]",
                    agent_kwargs={"hidden": 8})
    assert c.encoder == "kan" and c.gs == 3 and c.actor_lr == 1e-3 and c.mu_grid == (0.0, 0.1)
    assert c.agent_kwargs["hidden"] == 8 and c.agent_kwargs["widths"] == (8, 16)  # merged into the profile's
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        make_config("smoke", batchsize=3)


@pytest.mark.parametrize("field,value", [
    ("gs", 0), ("encoder", "transformer"), ("critic", "sac"), ("case", 4), ("mu_grid", ()),
    ("batch_size", 10_000), ("gamma", 1.5), ("dtype", "float16"), ("reward_scale", "centred"),
    ("top_drop", 50), ("buffer_size", 8), ("actor_lr", 0.0), ("num_envs", 0), ("tau", -0.1),
    ("rollout_control_from", 10_000), ("explore_noise", float("nan")), ("mu_flip", True), ("symmetry", "mirror"),
    ("env_kwargs", {"time_limit": 8}), ("env_kwargs", {"episode_steps": 8}),
])
def test_validation_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"TrainConfig\.{field}="):
        make_config("smoke", **{field: value})


def test_batch_larger_than_buffer_content_at_start():
    with pytest.raises(ValueError, match="batch_size.*(buffer content|updates start)"):
        make_config("smoke", buffer_size=8 * 6, batch_size=40)  # 6 slots/env → at most 4·8 windows


def test_resolve_profile_still_works(monkeypatch):
    monkeypatch.setenv("HFRL_PROFILE", "smoke")
    assert resolve_profile("auto") == "smoke"
    assert make_config("auto").num_envs == make_config("smoke").num_envs


def test_cpu_cases_2_3_read_their_case_table():
    """The tracking cases take the extended algorithm's CASE_OVERRIDES (no symmetry group, ρ = 1, K = 5) over its
    case-1 values, and an explicit override still wins over both."""
    from hfrl.experiments.profiles import CASE_OVERRIDES

    one = make_config("cpu")
    assert (one.symmetry, one.mu_flip, one.model_actor_steps, one.agent_kwargs["mu_dependent_init"]) == \
        ("equivariant", True, 2, 0.1)
    for case in (2, 3):
        c = make_config("cpu", case=case)
        assert (c.symmetry, c.mu_flip, c.model_actor_steps) == ("none", False, 5)
        assert c.agent_kwargs == {k: v for k, v in one.agent_kwargs.items() if k != "mu_dependent_init"}
        assert set(CASE_OVERRIDES["extended"][case]) == {"symmetry", "mu_flip", "model_actor_steps", "agent_kwargs"}
        assert make_config("cpu", case=case, model_actor_steps=0).model_actor_steps == 0
        assert make_config("cpu", case=case, agent_kwargs={"mu_dependent_init": 0.1}).agent_kwargs[
            "mu_dependent_init"] == 0.1
        # the symmetry group holds in case 1 only: asked for in case 2, it is refused, naming both fields
        with pytest.raises(ValueError, match=r"TrainConfig\.symmetry=.*case=1"):
            make_config("cpu", case=case, symmetry="equivariant", mu_flip=True)
    assert make_config("smoke", case=2).symmetry == "none" and make_config("paper", case=3).model_actor_steps == 0


@pytest.mark.parametrize("change", [dict(symmetry="none"), dict(sampling="stratified")])
def test_what_a_user_sets_is_what_runs_an_incompatible_change_is_refused(change):
    """The cpu profile's μ flip needs its symmetry group and uniform sampling: turning either off alone is refused
    with a message naming mu_flip and the other field, not silently changed; with mu_flip off as well it runs."""
    (field, value), = change.items()
    with pytest.raises(ValueError, match=rf"TrainConfig\.mu_flip=True is invalid.*{field}"):
        make_config("cpu", **change)
    assert getattr(make_config("cpu", mu_flip=False, **change), field) == value


def test_set_strings_are_parsed_into_the_fields_type():
    c = make_config("smoke", total_env_steps="1e3", tau="1", device="cpu:0", symmetry="none", rollout_mu="[0.1]",
                    agent_kwargs='{"hidden": 8}')
    assert c.total_env_steps == 1000 and isinstance(c.total_env_steps, int)
    assert c.tau == 1.0 and isinstance(c.tau, float) and c.device == "cpu:0" and c.rollout_mu == (0.1,)
    assert c.agent_kwargs["hidden"] == 8
    with pytest.raises(ValueError, match=r"TrainConfig\.env_kwargs="):
        make_config("smoke", env_kwargs="notjson")


def test_algorithm_is_an_axis_of_its_own_beside_the_profile():
    """paper = Algorithm 1 with Table 4's choices at any scale; the cpu profile's paper algorithm changes only sizes,
    budget and execution against the paper profile (what algorithm_differences lists is what extended adds); the
    label is recorded but is not part of a run's identity, and an explicit field still wins."""
    from hfrl.experiments.profiles import (ALGORITHM_OVERRIDES, DEFAULT_ALGORITHM, PROFILE_OVERRIDES,
                                           algorithm_differences)
    from hfrl.experiments.runs import config_hash

    assert [make_config(p).algorithm for p in PROFILES] == [DEFAULT_ALGORITHM[p] for p in PROFILES]
    paper_cpu, table4 = make_config("cpu", algorithm="paper").to_dict(), make_config("paper").to_dict()
    sizes = set(PROFILE_OVERRIDES["cpu"]) - {"agent_kwargs"}
    assert {k for k in table4 if paper_cpu[k] != table4[k]} <= sizes | {"agent_kwargs", "device"}
    assert set(paper_cpu["agent_kwargs"]) == set(PROFILE_OVERRIDES["cpu"]["agent_kwargs"])  # widths etc. only
    diff = algorithm_differences("cpu")
    ext = ALGORITHM_OVERRIDES["extended"]
    assert set(diff) == {k for k in ext if k != "agent_kwargs"} | {f"agent_kwargs.{k}" for k in ext["agent_kwargs"]}
    assert diff["model_actor_steps"] == (0, 2) and diff["symmetry"] == ("none", "equivariant")
    ext_cfg = make_config("cpu", algorithm="extended")
    assert ext_cfg == make_config("cpu") and json.loads(ext_cfg.to_json())["algorithm"] == "extended"
    assert config_hash(ext_cfg.replace(algorithm="paper")) == config_hash(ext_cfg)  # a label, not an identity
    assert make_config("cpu", algorithm="paper", n_step=1).n_step == 1  # an explicit field wins
    assert make_config("cpu", algorithm="paper", case=2).model_actor_steps == 0  # no tracking table for paper
    with pytest.raises(ValueError, match=r"TrainConfig\.algorithm='fast' is invalid"):
        make_config("cpu", algorithm="fast")


@pytest.mark.parametrize("algorithm", ["paper", "extended"])
def test_cli_trains_either_algorithm_and_records_it(tmp_path, algorithm):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "hfrl", "train", "--profile", "smoke", "--algorithm", algorithm,
                          "--no-progress", "--set", "agent_kwargs.widths=[4, 8]", "--set", "rollout_mu=[]"],
                         capture_output=True, text=True, env={**__import__("os").environ,
                                                              "HFRL_RUNS_DIR": str(tmp_path)}, timeout=300)
    assert out.returncode == 0, out.stderr
    run_dir = out.stdout.strip().splitlines()[-1]
    cfg = json.loads(open(f"{run_dir}/config.json").read())["config"]
    assert cfg["algorithm"] == algorithm and cfg["symmetry"] == ("equivariant" if algorithm == "extended" else "none")
