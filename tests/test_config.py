"""TrainConfig (issue 4 §4): validation names the field, profiles (paper = Table 4), JSON round trip."""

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
    ("norm_freeze_steps", -1), ("rollout_control_from", 10_000), ("explore_noise_min", 0.06),
    ("explore_noise_min", -0.01), ("explore_noise_final", -0.1), ("explore_noise_final", float("nan")),
    ("mu_flip", True), ("actor_q", "min"), ("time_limit", 0), ("time_limit", 17), ("time_limit", 4.5),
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


def test_lower_mu_dependent_lr_needs_a_cosine_schedule_to_zero():
    """A second lr group (agent_kwargs.mu_dependent_lr or critic_mu_dependent_lr < 1) is refused with
    lr_final_fraction > 0, whose single eta_min would not keep the groups' lr ratio; allowed with 0."""
    for key in ("mu_dependent_lr", "critic_mu_dependent_lr"):
        make_config("smoke", agent_kwargs={key: 0.1}, lr_final_fraction=0.0)
        with pytest.raises(ValueError, match="lr_final_fraction"):
            make_config("smoke", agent_kwargs={key: 0.1}, lr_final_fraction=0.1)
    make_config("smoke", agent_kwargs={"critic_mu_dependent_lr": 1.0}, lr_final_fraction=0.1)
