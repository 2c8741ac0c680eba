"""The KS control task (paper §2.1, §2.5) in the gymnasium 1.x API: a registered single environment and a
:class:`gymnasium.vector.VectorEnv` adapter of the batched :class:`~hfrl.physics.env.KSControlEnv`.

* ``gymnasium.make("hfrl/KSControl-v0", case=1, mu=0.1125)`` → :class:`KSControlGymEnv`: one environment,
  numpy in and out, ``Box`` spaces (the field y on the N = 64 grid in [−max_abs_y, max_abs_y]; 8 actuator
  amplitudes in [−1, 1]), μ and μ̃ in every ``info``. ``mu=None`` draws μ from the training grid at every reset
  (from the env's ``np_random``); ``reset(options={"mu": m})`` sets it for one episode. Episodes start at
  t = 0 (no staggered clocks) and end by truncation after ``time_limit`` (250) steps or by termination when
  the field leaves ±max_abs_y; stepping again before ``reset()`` is an error, as the episode is over.
* ``gymnasium.make_vec("hfrl/KSControl-v0", num_envs=1024, device="cuda")`` → :class:`KSControlVectorEnv`
  around a new :class:`KSControlEnv` (:func:`make_vector_env`); ``KSControlVectorEnv(env)`` wraps an existing
  one. Actions, observations, rewards, flags and infos are torch tensors on the env's device; ``numpy=True``
  takes and returns numpy arrays instead.

Autoreset: ``metadata["autoreset_mode"] = AutoresetMode.SAME_STEP``, which is what KSControlEnv does. A step
in which an env terminates or truncates returns, for that env, the *new* episode's first observation in
``obs``, the old episode's last one in ``info["final_obs"]`` and ``info["_final_obs"]`` = True, and the old
episode's return and length in ``info["final_info"]``. Where gymnasium's SyncVectorEnv gives ``final_obs`` as an
object array with None for unfinished envs, this adapter gives the dense (num_envs, N) array KSControlEnv
makes (rows of unfinished envs equal ``obs``; read them only where ``_final_obs`` is True), so nothing leaves
the device. Every other info key ``k`` has gymnasium's mask ``_k``.

Seeding: ``reset(seed=s)`` seeds the env's torch generator with s (so the initial fields equal those of
``KSControlEnv(seed=s)``) and gymnasium's ``np_random``; unseeded resets continue the generator. The single env's
first unseeded reset seeds its generator from ``np_random`` (random, as gymnasium expects); the vector adapter's
continues the wrapped env's own seed (0 unless given).

Registration: importing this module (``import hfrl.physics`` does) registers ``hfrl/KSControl-v0``;
``gymnasium.make("hfrl.physics:hfrl/KSControl-v0")`` imports it on the way. gymnasium 1.x has no entry-point
plugin discovery (the ``gymnasium.envs`` entry-point group of gym 0.2x was removed), so a bare
``gymnasium.make("hfrl/KSControl-v0")`` needs hfrl imported first.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hfrl.physics.devices import resolve_device
from hfrl.physics.env import MU_TRAIN, KSControlEnv

__all__ = ["ENV_ID", "KSControlGymEnv", "KSControlVectorEnv", "make_vector_env", "register"]

ENV_ID = "hfrl/KSControl-v0"
RESET_OPTIONS = ("mu",)


def _numpy_dtype(dtype: torch.dtype) -> np.dtype:
    return torch.empty((), dtype=dtype).numpy().dtype


def _spaces(env: KSControlEnv) -> tuple[spaces.Box, spaces.Box]:
    """(observation, action) space of one env: the field within ±max_abs_y (a non-terminal field stays inside,
    a terminal one is clipped to it), the actuator amplitudes in [−1, 1]."""
    dt = _numpy_dtype(env.ks.dtype)
    m = env.max_abs_y
    return (spaces.Box(-m, m, shape=(env.N,), dtype=dt),
            spaces.Box(-1.0, 1.0, shape=(env.n_actuators,), dtype=dt))


def _reset_mu(options: dict | None, default):
    """The μ a reset asks for: ``options["mu"]`` if given, else ``default``; unknown options are refused."""
    if options is None:
        return default
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown:
        raise ValueError(f"options has unknown keys {unknown}; allowed: {list(RESET_OPTIONS)}")
    return options.get("mu", default)


class KSControlGymEnv(gymnasium.Env):
    """One KS control problem as a :class:`gymnasium.Env` (see module docstring). ``env_kwargs`` go to
    :class:`KSControlEnv` (e.g. ``time_limit``, ``dtype``), except its batch and seed arguments."""

    metadata = {"render_modes": []}

    def __init__(self, case: int = 1, mu: float | None = None, device="cpu", render_mode: str | None = None,
                 **env_kwargs):
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (this env has no render modes), got {render_mode!r}")
        for name in ("num_envs", "seed", "check_actions_every"):
            if name in env_kwargs:
                hint = ("use gymnasium.make_vec for a batch" if name == "num_envs"
                        else "seed with reset(seed=...)" if name == "seed" else "actions are checked every step")
                raise ValueError(f"{name} is not an argument of the single env; {hint}")
        self._mu = self._check_mu(mu)
        env_kwargs.setdefault("staggered", False)  # one env: every episode starts at t = 0
        self.env = KSControlEnv(num_envs=1, case=case, device=resolve_device(device), seed=None,
                                check_actions_every=1, **env_kwargs)
        self.observation_space, self.action_space = _spaces(self.env)
        self.render_mode = None
        self._generator_seeded = False
        self._episode_over = True

    @staticmethod
    def _check_mu(mu):
        if mu is None:
            return None
        number = isinstance(mu, (int, float, np.integer, np.floating)) and not isinstance(mu, bool)
        if not (number and math.isfinite(float(mu))):
            raise ValueError(f"mu must be a finite number or None (None: drawn from the training grid), got {mu!r}")
        return float(mu)

    def _obs(self, y: torch.Tensor) -> np.ndarray:
        return y[0].detach().cpu().numpy().copy()  # a copy: the caller keeps it

    def _info(self, info: dict) -> dict[str, Any]:
        return {"mu": float(info["mu"][0]), "mu_tilde": float(info["mu_tilde"][0])}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.generator.manual_seed(int(seed))
        elif not self._generator_seeded:
            self.env.generator.manual_seed(int(self.np_random.integers(2 ** 63 - 1)))
        self._generator_seeded = True
        mu = self._check_mu(_reset_mu(options, self._mu))
        if mu is None:
            grid = self.env.mu_grid
            mu = grid[int(self.np_random.integers(len(grid)))]
        obs, info = self.env.reset(mu=mu)
        self._episode_over = False
        return self._obs(obs), self._info(info)

    def step(self, action):
        if self._episode_over:
            raise RuntimeError("the episode is over (or was never started): call reset() before step()")
        a = np.asarray(action)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"action must be numeric, got dtype {a.dtype}")
        if not np.isfinite(a).all():
            raise ValueError("action must be finite (got NaN or inf); allowed: finite values, clipped to [-1, 1]")
        u = torch.as_tensor(a, dtype=self.env.ks.dtype).reshape(1, -1).to(self.env.device)
        _, reward, terminated, truncated, info = self.env.step(u)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        out = self._info(info)
        if term or trunc:
            self._episode_over = True
            out["episode_return"] = float(info["episode_return"][0])
            out["episode_length"] = int(info["episode_length"][0])
        # The env has already reset itself (same-step autoreset); a single env returns the episode's last field.
        return self._obs(info["final_obs"]), float(reward[0]), term, trunc, out


class KSControlVectorEnv(VectorEnv):
    """:class:`KSControlEnv` as a :class:`gymnasium.vector.VectorEnv` with same-step autoreset (see module
    docstring). Torch tensors on the env's device throughout; ``numpy=True``: numpy actions and results."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env: KSControlEnv, *, numpy: bool = False):
        if not isinstance(env, KSControlEnv):
            raise ValueError(f"env must be a KSControlEnv, got {type(env).__name__}")
        self.env, self.numpy = env, bool(numpy)
        self.num_envs = env.num_envs
        self.single_observation_space, self.single_action_space = _spaces(env)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None

    def _out(self, x):
        return x.detach().cpu().numpy() if self.numpy else x

    def _with_masks(self, info: dict[str, torch.Tensor], mask: torch.Tensor) -> dict[str, Any]:
        """gymnasium's vector-info layout: every key ``k`` with a boolean (num_envs,) mask ``_k``."""
        out: dict[str, Any] = {}
        for k, v in info.items():
            out[k], out["_" + k] = self._out(v), self._out(mask.clone())
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, mu=_reset_mu(options, None))
        every = torch.ones(self.num_envs, dtype=torch.bool, device=obs.device)
        return self._out(obs), self._with_masks(
            {"mu": info["mu"].clone(), "mu_tilde": info["mu_tilde"], "t": info["t"]}, every)

    def step(self, actions):
        if self.numpy:
            a = np.asarray(actions)
            if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
                raise ValueError(f"actions must be numeric, got dtype {a.dtype}")
            actions = torch.as_tensor(a, dtype=self.env.ks.dtype).to(self.env.device)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        done = info["done"]
        every = torch.ones_like(done)
        out = self._with_masks({"mu": info["mu"].clone(), "mu_tilde": info["mu_tilde"]}, every)
        out.update(self._with_masks({"final_obs": info["final_obs"], "burn_in": info["burn_in"]}, done))
        out["final_info"] = self._with_masks(
            {"episode_return": info["episode_return"], "episode_length": info["episode_length"]}, done)
        out["_final_info"] = self._out(done.clone())
        return self._out(obs), self._out(reward), self._out(terminated), self._out(truncated), out


def make_vector_env(num_envs: int = 1024, case: int = 1, mu=None, device="cpu", *, numpy: bool = False,
                    **env_kwargs) -> KSControlVectorEnv:
    """A new :class:`KSControlEnv` (``device`` resolved by :func:`~hfrl.physics.devices.resolve_device`, so
    ``"cuda"`` works as ``"cuda:0"``) in a :class:`KSControlVectorEnv`; gymnasium's ``vector_entry_point``."""
    env = KSControlEnv(num_envs=num_envs, case=case, mu=mu, device=resolve_device(device), **env_kwargs)
    return KSControlVectorEnv(env, numpy=numpy)


def register() -> None:
    """Register ``hfrl/KSControl-v0`` with gymnasium (once; importing this module calls it)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="hfrl.physics.gym_env:KSControlGymEnv",
                           vector_entry_point="hfrl.physics.gym_env:make_vector_env")


register()
