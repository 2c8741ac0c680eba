"""torch.compile of the agent (fast path): the acting policy and the update's critic and actor losses
trace whole (fullgraph: a graph break is an error), compile once per run, and train like the eager path on CPU."""

import pytest
import torch
from torch._dynamo.utils import counters

from hfrl.experiments.profiles import make_config
from hfrl.training.config import ENCODERS
from hfrl.training.trainer import Trainer

SMALLEST = dict(widths=(4, 8), hidden=8, fourier_features=4, kan_basis=2)


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def _trainers(encoder, critic="tqc", symmetry="none", **compile_kw):
    cfg = make_config("smoke", encoder=encoder, critic=critic, sampling="stratified", agent_kwargs=SMALLEST,
                      symmetry=symmetry, obs_norm=symmetry != "equivariant")
    return Trainer(cfg), Trainer(cfg.replace(**compile_kw))


def _steps(tr, n_after_start):
    """Env steps through the random phase, then ``n_after_start`` more, each acting with the policy and
    followed by ``gs`` updates."""
    start = max(tr.cfg.learning_starts_steps, tr.cfg.random_steps)
    while tr.step < start + n_after_start:
        tr.env_step()


def _params(tr):
    return torch.cat([p.detach().flatten() for p in tr.agent.parameters()])


@pytest.mark.parametrize("encoder,symmetry", [(e, "none") for e in ENCODERS] + [("mlp", "equivariant")])
def test_compiled_update_is_one_graph_each_and_trains_like_eager(encoder, symmetry):
    eager, comp = _trainers(encoder, symmetry=symmetry, compile_agent="default", compile_backend="aot_eager")
    graphs0 = counters["stats"]["unique_graphs"]
    _steps(eager, 1)
    _steps(comp, 1)  # one policy action; gs = 2 updates: a critic and an actor step
    assert counters["stats"]["unique_graphs"] - graphs0 == 3  # fullgraph: one graph per function
    with torch._dynamo.config.patch(error_on_recompile=True):  # new batches, same graphs
        _steps(eager, 4)
        _steps(comp, 4)
    assert comp.grad_steps == eager.grad_steps and comp.actor_steps >= 5 and comp.step > comp.cfg.random_steps
    # aot_eager runs the traced graphs with the eager kernels: the same numbers
    torch.testing.assert_close(_params(comp), _params(eager), rtol=0, atol=1e-6)
    for k in ("critic_loss", "actor_loss", "q_mean"):
        torch.testing.assert_close(comp.acc[k], eager.acc[k], rtol=1e-6, atol=1e-9)


def test_inductor_compiled_update_matches_eager_within_tolerance():
    """The real backend (generated kernels, fused and reordered float32 reductions): tolerance 1e-4 relative
    on the losses and 1e-5 absolute on the parameters after 8 updates (measured: 3e-7)."""
    eager, comp = _trainers("mlp", compile_agent="default")
    _steps(eager, 3)
    _steps(comp, 3)
    assert comp.actor_steps == eager.actor_steps >= 4 and comp.step > comp.cfg.random_steps
    torch.testing.assert_close(_params(comp), _params(eager), rtol=1e-4, atol=1e-5)
    for k in ("critic_loss", "actor_loss"):
        torch.testing.assert_close(comp.acc[k], eager.acc[k], rtol=1e-4, atol=1e-6)


def test_compile_config_is_validated():
    with pytest.raises(ValueError, match="compile_agent"):
        make_config("smoke", compile_agent="fast")
    with pytest.raises(ValueError, match="compile_agent.*stratified"):
        make_config("smoke", encoder="mlp", compile_agent="default")  # uniform sampling: a recompile per batch
    with pytest.raises(ValueError, match="compile_backend"):
        make_config("smoke", encoder="concat", compile_agent="default", compile_backend="")
    make_config("smoke", encoder="concat", compile_agent="default")  # concat has no grouping: any sampler
