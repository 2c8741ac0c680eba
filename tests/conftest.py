"""Fixtures and helpers shared by several test files."""

import pytest
import torch


@pytest.fixture
def runs_dir(tmp_path, monkeypatch):
    """An empty run store for the test (``HFRL_RUNS_DIR``)."""
    monkeypatch.setenv("HFRL_RUNS_DIR", str(tmp_path / "runs"))
    return tmp_path / "runs"


def capturing(store, action=0.0):
    """A ``policy_for`` that records each env's initial field, μ, staggering and clocks in ``store`` and then acts
    with the constant ``action``."""
    def policy_for(env):
        store.append({"y0": env.ks.to_physical(env.v).clone(), "mu": env.mu.clone(), "staggered": env.staggered,
                      "t": env.t.clone()})

        def policy(obs):
            return torch.full((obs.shape[0], 8), action, dtype=obs.dtype, device=obs.device)

        return policy

    return policy_for
