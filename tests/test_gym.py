"""The gymnasium front-ends (hfrl.physics.gym_env): check_env, registration, the vector adapter's conventions."""

import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from hfrl.physics.env import MU_TRAIN, KSControlEnv
from hfrl.physics.gym_env import ENV_ID, KSControlGymEnv, KSControlVectorEnv, make_vector_env

ROOT = Path(__file__).resolve().parents[1]


def test_single_env_passes_check_env_without_warnings():
    env = gymnasium.make(ENV_ID, case=2, mu=0.1125)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium reports its findings short of an error as warnings
        check_env(env.unwrapped)
    assert isinstance(env.observation_space, gymnasium.spaces.Box) and env.observation_space.shape == (64,)
    assert isinstance(env.action_space, gymnasium.spaces.Box) and env.action_space.shape == (8,)
    assert env.action_space.low.min() == -1.0 and env.action_space.high.max() == 1.0


def test_single_env_matches_the_batched_env_and_reports_mu():
    # the same seed and μ give the same initial field and the same transition as KSControlEnv with one env
    gym_env = gymnasium.make(ENV_ID, case=3, mu=-0.075)
    ref = KSControlEnv(num_envs=1, case=3, mu=-0.075, seed=7, staggered=False)
    obs, info = gym_env.reset(seed=7)
    y0, _ = ref.reset()
    np.testing.assert_array_equal(obs, y0[0].numpy())
    assert info["mu"] == pytest.approx(-0.075) and info["mu_tilde"] == pytest.approx(-0.075 * 10 / 0.225, rel=1e-6)
    a = np.linspace(-1, 1, 8, dtype=np.float32)
    obs, r, term, trunc, info = gym_env.step(a)
    y1, r1, *_ = ref.step(torch.from_numpy(a)[None])
    np.testing.assert_array_equal(obs, y1[0].numpy())
    assert r == float(r1[0]) and isinstance(r, float) and term is False and trunc is False
    assert set(info) == {"mu", "mu_tilde"}


def test_single_env_episode_ends_with_its_last_field_and_must_be_reset():
    env = gymnasium.make(ENV_ID, mu=0.0, time_limit=3)
    env.reset(seed=0)
    ref = KSControlEnv(num_envs=1, mu=0.0, seed=0, staggered=False, time_limit=3)
    ref.reset()
    zero = np.zeros(8, dtype=np.float32)
    for k in range(3):
        obs, r, term, trunc, info = env.step(zero)
        _, _, _, _, ref_info = ref.step(torch.zeros(1, 8))
        np.testing.assert_array_equal(obs, ref_info["final_obs"][0].numpy())  # the old episode's, not a reset field
    assert trunc is True and term is False
    assert info["episode_length"] == 3 and info["episode_return"] == pytest.approx(float(ref_info["episode_return"][0]))
    with pytest.raises(RuntimeError, match="call reset"):
        env.unwrapped.step(zero)
    env.reset()
    env.step(zero)


def test_single_env_mu_none_draws_from_the_training_grid_reproducibly():
    env = gymnasium.make(ENV_ID)
    mus = [env.reset(seed=s)[1]["mu"] for s in range(12)]
    again = [env.reset(seed=s)[1]["mu"] for s in range(12)]
    assert mus == again
    grid = np.asarray(MU_TRAIN, dtype=np.float32)
    assert all(np.isclose(grid, m).any() for m in mus) and len(set(mus)) > 3
    _, info = env.reset(options={"mu": 0.2})
    assert info["mu"] == pytest.approx(0.2)


@pytest.mark.parametrize("kwargs, match", [
    ({"mu": float("nan")}, "mu must be a finite number"),
    ({"mu": "0.1"}, "mu must be a finite number"),
    ({"num_envs": 4}, "num_envs is not an argument"),
    ({"seed": 3}, "seed with reset"),
    ({"render_mode": "human"}, "render_mode must be None"),
    ({"case": 4}, "case must be one of"),
])
def test_single_env_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        KSControlGymEnv(**kwargs)


@pytest.mark.parametrize("action, match", [
    (np.zeros(7), r"shape \(8,\)"),
    (np.full(8, np.nan), "must be finite"),
    (np.array(["a"] * 8), "must be numeric"),
])
def test_single_env_refuses_bad_actions_and_keeps_its_state(action, match):
    env = KSControlGymEnv(mu=0.0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    ref = KSControlGymEnv(mu=0.0)
    ref.reset(seed=0)
    np.testing.assert_array_equal(env.step(np.zeros(8))[0], ref.step(np.zeros(8))[0])


def test_reset_refuses_unknown_options():
    with pytest.raises(ValueError, match=r"unknown keys \['mu_tilde'\]; allowed: \['mu'\]"):
        KSControlGymEnv().reset(options={"mu_tilde": 1.0})
    with pytest.raises(ValueError, match="unknown keys"):
        make_vector_env(num_envs=2).reset(options={"seed": 1})


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_registration_in_a_fresh_interpreter():
    # gymnasium 1.x has no entry-point plugins: registration comes from importing hfrl.physics, which
    # gymnasium.make does itself for a "module:" prefixed id
    code = ("import gymnasium, sys; e = gymnasium.make('hfrl.physics:hfrl/KSControl-v0', mu=0.0); "
            "o, i = e.reset(seed=0); print(o.shape, i['mu'])")
    assert _run(code) == "(64,) 0.0"
    code = ("import gymnasium, hfrl.physics; v = gymnasium.make_vec('hfrl/KSControl-v0', num_envs=3); "
            "print(type(v).__name__, v.metadata['autoreset_mode'].name)")
    assert _run(code) == "KSControlVectorEnv SAME_STEP"


def test_vector_env_spaces_shapes_dtypes_and_device():
    v = gymnasium.make_vec(ENV_ID, num_envs=5, case=2, vectorization_mode="vector_entry_point")
    assert isinstance(v, KSControlVectorEnv) and v.num_envs == 5
    assert v.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    assert v.observation_space.shape == (5, 64) and v.action_space.shape == (5, 8)
    assert v.single_observation_space.shape == (64,) and v.single_action_space.shape == (8,)
    obs, info = v.reset(seed=0)
    assert obs.shape == (5, 64) and obs.dtype == torch.float32 and obs.device == torch.device("cpu")
    assert info["_mu"].all() and torch.allclose(info["mu_tilde"], info["mu"] * 10 / 0.225)
    out = v.step(torch.zeros(5, 8))
    obs, r, term, trunc, info = out
    for x in (obs, r, term, trunc, info["final_obs"], info["mu"]):
        assert isinstance(x, torch.Tensor) and x.device == torch.device("cpu")
    assert r.shape == term.shape == trunc.shape == (5,) and term.dtype == trunc.dtype == torch.bool
    assert obs.numpy() in v.observation_space
    # every info key has its mask, as gymnasium's vector envs give them
    assert all(("_" + k) in info for k in info if not k.startswith("_"))
    assert all(("_" + k) in info["final_info"] for k in info["final_info"] if not k.startswith("_"))


def test_vector_env_numpy_mode():
    v = make_vector_env(num_envs=3, mu=0.05, numpy=True)
    obs, info = v.reset(seed=1)
    assert isinstance(obs, np.ndarray) and obs.dtype == np.float32 and isinstance(info["mu"], np.ndarray)
    v.action_space.seed(0)
    obs, r, term, trunc, info = v.step(v.action_space.sample())
    assert all(isinstance(x, np.ndarray) for x in (obs, r, term, trunc, info["final_obs"], info["_final_obs"]))
    assert obs in v.observation_space and term.dtype == np.bool_


def _solve(env: KSControlEnv, y: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """One control step of the dynamics from the fields y, computed apart from the env's step()."""
    v = env.ks.step_spectral(env.ks.to_spectral(y), env.forcing_spectral(env.mu, a), env.substeps, mean=env.mean)
    return env.ks.to_physical(v)


def test_vector_env_same_step_autoreset():
    # time_limit 3 with staggered clocks: envs finish at different steps. On a done step final_obs is the old
    # episode's last field (one solver step from the previous obs), obs the new episode's first field (the
    # next step continues from it), and final_info carries the old episode's length and return.
    v = make_vector_env(num_envs=6, case=2, mu=0.1, time_limit=3)
    prev, info = v.reset(seed=4)
    t0 = info["t"].clone()
    assert sorted(set(t0.tolist())) != [0]  # staggered
    a = torch.linspace(-0.5, 0.5, 8).expand(6, 8)
    length, ret = 3 - t0, torch.zeros(6)
    since_start, seen_done = torch.zeros(6, dtype=torch.long), torch.zeros(6, dtype=torch.long)
    for _ in range(7):
        expected = _solve(v.env, prev, a)
        obs, r, term, trunc, info = v.step(a)
        done = term | trunc
        since_start, ret = since_start + 1, ret + r
        assert torch.equal(info["_final_obs"], done) and torch.equal(info["_final_info"], done)
        assert torch.equal(info["final_info"]["_episode_length"], done)
        torch.testing.assert_close(info["final_obs"], expected, atol=1e-4, rtol=0)
        torch.testing.assert_close(obs[~done], expected[~done], atol=1e-4, rtol=0)
        if done.any():
            assert ((obs[done] - expected[done]).abs().amax(-1) > 0.1).all()  # a new field, not the old one
            # the first episode starts at its staggered clock t0 and ends after 3 − t0 steps, later ones after 3;
            # episode_length is KSControlEnv's clock, so 3 for every episode
            assert torch.equal(since_start[done], torch.where(seen_done[done] == 0, length[done], 3))
            assert (info["final_info"]["episode_length"][done] == 3).all()
            torch.testing.assert_close(info["final_info"]["episode_return"][done], ret[done])
        assert torch.equal(trunc, done) and not term.any()  # no blow-up at these amplitudes
        since_start = torch.where(done, 0, since_start)
        ret = torch.where(done, torch.zeros_like(ret), ret)
        seen_done += done
        prev = obs
    assert (seen_done >= 2).all()  # every env went through at least two resets


def test_vector_env_seeding_is_reproducible():
    v = make_vector_env(num_envs=4, case=1)
    a = torch.full((4, 8), -0.2)
    runs = []
    for seed in (11, 11, 12):
        obs, _ = v.reset(seed=seed)
        runs.append(torch.cat([obs] + [v.step(a)[0] for _ in range(5)]))
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])
    # reset(seed=s) gives KSControlEnv(seed=s)'s initial fields
    assert torch.equal(v.reset(seed=11)[0], KSControlEnv(num_envs=4, case=1, seed=11).reset()[0])


def test_vector_env_resolves_the_device_name():
    # "cpu:0" is not the device a CPU tensor reports; the factory resolves it as "cuda" → "cuda:N" is resolved
    v = make_vector_env(num_envs=2, device="cpu:0")
    v.reset(seed=0)
    obs, *_ = v.step(torch.zeros(2, 8))
    assert obs.device == v.env.device == torch.device("cpu")


def test_vector_adapter_refuses_other_envs():
    with pytest.raises(ValueError, match="env must be a KSControlEnv"):
        KSControlVectorEnv(gymnasium.make(ENV_ID))


def test_readme_snippet_runs():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = [b.split("```", 1)[0] for b in text.split("```python\n")[1:]]
    (snippet,) = [b for b in blocks if "hfrl/KSControl-v0" in b]
    assert len(snippet.strip().splitlines()) <= 12
    scope: dict = {}
    exec(compile(snippet, "README.md", "exec"), scope)
    assert scope["obs"].shape == (1024, 64) and scope["info"]["final_obs"].shape == (1024, 64)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_single_env_runs_under_gymnasiums_sync_vector_env(mode):
    v = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                           mu=0.0, time_limit=2)
    v.reset(seed=0)
    zero = np.zeros((2, 8), dtype=np.float32)
    v.step(zero)
    obs, r, term, trunc, info = v.step(zero)
    assert trunc.all() and not term.any() and obs.shape == (2, 64)
    if mode is AutoresetMode.SAME_STEP:
        assert info["_final_obs"].all() and not np.array_equal(info["final_obs"][0], obs[0])
    v.step(zero)  # the vector env has reset the finished envs, so stepping goes on
