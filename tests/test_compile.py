"""torch.compile of the update (issue 6 §2, fast path): the critic and actor losses trace whole (fullgraph: a
graph break is an error), compile once per run, and train exactly like the eager path on CPU."""

import pytest
import torch
from torch._dynamo.utils import counters

from hfrl.config import ENCODERS, make_config
from hfrl.trainer import Trainer

SMALLEST = dict(widths=(4, 8), hidden=8, fourier_features=4, kan_basis=2)


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def _trainers(encoder, critic="tqc", **compile_kw):
    cfg = make_config("smoke", encoder=encoder, critic=critic, sampling="stratified", agent_kwargs=SMALLEST)
    return Trainer(cfg), Trainer(cfg.replace(**compile_kw))


def _steps(tr, n_after_start):
    """Env steps through the random phase, then ``n_after_start`` more (each with ``gs`` updates)."""
    while tr.step < tr.cfg.learning_starts_steps + n_after_start:
        tr.env_step()


def _params(tr):
    return torch.cat([p.detach().flatten() for p in tr.agent.parameters()])


@pytest.mark.parametrize("encoder", ENCODERS)
def test_compiled_update_is_one_graph_each_and_trains_like_eager(encoder):
    eager, comp = _trainers(encoder, compile_update="default", compile_backend="aot_eager")
    graphs0 = counters["stats"]["unique_graphs"]
    _steps(eager, 1)
    _steps(comp, 1)  # gs = 2: one critic and one actor step, i.e. both losses compiled
    assert counters["stats"]["unique_graphs"] - graphs0 == 2  # fullgraph: one graph per loss function
    with torch._dynamo.config.patch(error_on_recompile=True):  # new batches, same graphs
        _steps(eager, 4)
        _steps(comp, 4)
    assert comp.grad_steps == eager.grad_steps == 10 and comp.actor_steps == 5
    # aot_eager runs the traced graphs with the eager kernels: the same numbers
    torch.testing.assert_close(_params(comp), _params(eager), rtol=0, atol=1e-6)
    for k in ("critic_loss", "actor_loss", "q_mean"):
        torch.testing.assert_close(comp.acc[k], eager.acc[k], rtol=1e-6, atol=1e-9)


def test_inductor_compiled_update_matches_eager_within_tolerance():
    """The real backend (generated kernels, fused and reordered float32 reductions): tolerance 1e-4 relative
    on the losses and 1e-5 absolute on the parameters after 8 updates (measured: 3e-7)."""
    eager, comp = _trainers("mlp", compile_update="default")
    _steps(eager, 3)
    _steps(comp, 3)
    assert comp.actor_steps == eager.actor_steps == 4
    torch.testing.assert_close(_params(comp), _params(eager), rtol=1e-4, atol=1e-5)
    for k in ("critic_loss", "actor_loss"):
        torch.testing.assert_close(comp.acc[k], eager.acc[k], rtol=1e-4, atol=1e-6)


def test_compile_config_is_validated():
    with pytest.raises(ValueError, match="compile_update"):
        make_config("smoke", compile_update="fast")
    with pytest.raises(ValueError, match="compile_update.*stratified"):
        make_config("smoke", encoder="mlp", compile_update="default")  # uniform sampling: a recompile per batch
    with pytest.raises(ValueError, match="compile_backend"):
        make_config("smoke", encoder="concat", compile_update="default", compile_backend="")
    make_config("smoke", encoder="concat", compile_update="default")  # concat has no grouping: any sampler
