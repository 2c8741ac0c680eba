"""The deterministic policy of a trained agent, as the evaluation protocol runs it (paper §2.5: no exploration
noise): actor weights generated once per μ̃, the observation normaliser, and with the symmetry group the
group-averaged (equivariant) actor."""

from __future__ import annotations

from typing import Optional

from hfrl.training.normalizers import RunningMeanStd
from hfrl.training.symmetry import KSSymmetry

__all__ = ["make_policy_for"]


def make_policy_for(agent, obs_rms: Optional[RunningMeanStd], symmetry: Optional[KSSymmetry] = None):
    """Deterministic ``policy_for(env)`` of :mod:`hfrl.experiments.evaluation`: actor weights generated once for the env's μ̃
    (regenerated if the env was reset with other μ), applied to the z-scored observation; averaged over
    ``symmetry``'s group if given (the equivariant policy of :mod:`hfrl.training.symmetry`)."""

    flip = symmetry is not None and symmetry.mu_flip

    def policy_for(env):
        def cached():  # the env's policy, and with mu_flip the same at −μ̃ (for the μ-flipping elements)
            return {"mu": env.mu, "pol": agent.policy_for(env.mu_tilde),
                    "flip": agent.policy_for(-env.mu_tilde) if flip else None}

        state = cached()

        def policy(obs):
            if env.mu is not state["mu"]:
                state.update(cached())
            def pi(y, key="pol"):
                x = obs_rms.normalize(y) if obs_rms is not None else y
                return state[key](x.to(next(agent.parameters()).dtype)).to(obs.dtype)

            if symmetry is None:
                return pi(obs)
            return symmetry.average(pi, obs, (lambda y: pi(y, "flip")) if flip else None)

        return policy

    return policy_for
