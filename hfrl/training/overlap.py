"""The optional second-thread scheduler of a CPU run (``TrainConfig.overlap_updates``; not in the paper).

On a CPU one training run can use two cores without changing a bit of its results: a second thread takes the
work that touches state disjoint from the main thread's. Per update (:meth:`hfrl.training.trainer.Trainer.update`):

* critic 1's forward runs beside critic 2's (:func:`twin_forward`): two hypernetworks that share no tensor;
* at an actor step the whole critic step (backward, AdamW, LR step) and then the target critics' Polyak step run
  as a pending job beside the actor step, which reads the critics' generated weights from before the step (as in
  the serial order), and beside the next env step, which reads only the actor;
* without an actor step critic 1's backward runs beside critic 2's (:func:`twin_critic_step`), then AdamW and the
  LR step as a pending job beside the next env step and the next update's target.

The same arithmetic in the same order, so the same bits (tests/test_trainer.py). :func:`overlap_blocker` says
where that does not hold, and the update then stays serial.
"""

from __future__ import annotations

import concurrent.futures
import threading
from typing import Callable, ContextManager, Optional

import torch

from hfrl.agents import HyperAgent, batch_groups

__all__ = ["SecondThread", "overlap_blocker", "twin_forward", "twin_critic_step", "THREAD_NAME"]

#: Name prefix of the second thread (tests check on which thread each backward pass ran).
THREAD_NAME = "hfrl-critic-step"

_EXECUTOR: Optional[concurrent.futures.ThreadPoolExecutor] = None
_EXECUTOR_LOCK = threading.Lock()


def _executor() -> concurrent.futures.ThreadPoolExecutor:
    """The process's one worker thread (made on first use; trainers share it, and each waits for its own job
    within the update, so a second Trainer only queues behind the first)."""
    global _EXECUTOR
    with _EXECUTOR_LOCK:
        if _EXECUTOR is None:
            _EXECUTOR = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=THREAD_NAME)
        return _EXECUTOR


def overlap_blocker(cfg, agent, device: torch.device) -> Optional[str]:
    """Why ``overlap_updates`` cannot overlap the critic and actor steps of this run (None: it can). The actor
    step may run beside the critic step only if it reads no critic parameter: generated critics reach it as
    detached weights."""
    if device.type != "cpu":
        return "a CUDA device queues kernels asynchronously already"
    if cfg.compile_agent != "none":
        return "compile_agent is not 'none'"
    if not isinstance(agent, HyperAgent) or agent.config.plain_part == "critics":
        return "the critics are plain networks, which the actor step reads"
    first, second = ({id(p) for p in h.parameters()} for h in agent.critic_hypers)
    if first & second:
        return "the twin critics share a parameter (their passes run side by side)"
    return None


class SecondThread:
    """One trainer's jobs on the second thread: at most one :attr:`pending` job between updates."""

    def __init__(self, autocast: Callable[[], ContextManager]):
        self._autocast = autocast
        self.pending: Optional[concurrent.futures.Future] = None

    def submit(self, fn, *args) -> concurrent.futures.Future:
        """``fn(*args)`` as a job of the second thread, under this thread's torch thread count (MKL's is per
        thread), grad mode and autocast (both thread-local)."""
        n, grad = torch.get_num_threads(), torch.is_grad_enabled()

        def job():
            if torch.get_num_threads() != n:
                torch.set_num_threads(n)
            with torch.set_grad_enabled(grad), self._autocast():
                return fn(*args)

        return _executor().submit(job)

    def side_by_side(self, there, here):
        """``there()`` on the second thread beside ``here()`` on this one; returns (``there()``, ``here()``) once
        both have finished (an error of either is raised only after the second thread's job is done)."""
        first = self.submit(there)
        try:
            mine = here()
        finally:
            theirs = first.result()
        return theirs, mine

    def sync(self) -> None:
        """Wait for the pending job (and raise its error, if any)."""
        if self.pending is not None:
            job, self.pending = self.pending, None
            job.result()


def twin_forward(second: SecondThread, agent, mu_all, groups, o, act, mu):
    """The online critics' weights and quantiles, critic 1's on the second thread beside critic 2's here — the
    same arithmetic as ``critic_weights`` + ``q_values``. Returns ([weights 1, weights 2], (q1, q2)), each q (B, M)."""
    g = groups if groups is not None else batch_groups(mu, mu_all)  # once, for both

    def one(c):
        w = agent.critic_hypers[c](mu_all)
        return w, agent.critic_q(c, o, act, mu, w, groups=g)

    (w1, q1), (w2, q2) = second.side_by_side(lambda: one(0), lambda: one(1))
    return [w1, w2], (q1, q2)


def twin_critic_step(second: SecondThread, loss_c, q_parts, opt, step) -> concurrent.futures.Future:
    """An update without an actor step (the main thread would otherwise wait for the critic step): the loss's
    gradient w.r.t. each critic's quantiles ``q_parts``, then the two critics' backward passes side by side
    (critic 1's on the second thread) — the gradients ``loss_c.backward()`` gives, as the critics' graphs share no
    tensor — then ``step()`` (AdamW and the LR step) as a second-thread job, returned (pending)."""
    opt.zero_grad(set_to_none=True)
    grads = torch.autograd.grad(loss_c, q_parts)
    second.side_by_side(lambda: torch.autograd.backward(q_parts[0], grads[0]),
                        lambda: torch.autograd.backward(q_parts[1], grads[1]))
    return second.submit(step)
