r"""``torch.compile`` of the agent (``TrainConfig.compile_agent``): graphs, compile time and speed.

Two trainers of the same profile and seed, stratified sampling, are filled by their own random phase: one
eager, one with ``compile_agent=MODE``. Printed, in the same process:

* what dynamo makes of the critic loss (``Trainer._critic_core``) on one batch: graphs and graph breaks
  (the trainer compiles with ``fullgraph=True``, so anything but 1 / 0 would already have raised);
* the compile time (the first env steps of the compiled trainer, which compile the acting policy and both
  losses);
* seconds per critic-loss forward + backward on one fixed batch, eager against compiled;
* seconds per vectorised env step of the real loop (act + env + GS updates), eager against compiled, both
  trainers starting from the same state.

    .venv/bin/python benchmarks/compile_probe.py --profile cpu --encoder mlp --steps 20 \
        [--mode reduce-overhead --device cuda]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hfrl.experiments.profiles import make_config  # noqa: E402
from hfrl.training.trainer import Trainer  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu", help="smoke | cpu (paper: only on a GPU, 4e6-transition buffer)")
    p.add_argument("--encoder", default="mlp", help="mlp | fourier | kan | concat")
    p.add_argument("--mode", default="default", help="compile_agent: default | reduce-overhead | max-autotune")
    p.add_argument("--backend", default="inductor", help="compile_backend")
    p.add_argument("--calls", type=int, default=30, help="timed critic-loss forward+backward calls per variant")
    p.add_argument("--steps", type=int, default=20, help="timed vectorised env steps per trainer")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    if a.calls < 1 or a.steps < 1:
        p.error("--calls and --steps must be >= 1")
    torch.set_num_threads(a.threads)
    cfg = make_config(a.profile, encoder=a.encoder, sampling="stratified", device=a.device)
    start = max(cfg.learning_starts_steps, cfg.random_steps)
    cfg = cfg.replace(total_env_steps=cfg.num_envs * (start + a.steps + 50))
    eager = Trainer(cfg)
    comp = Trainer(cfg.replace(compile_agent=a.mode, compile_backend=a.backend))
    sync = torch.cuda.synchronize if eager.device.type == "cuda" else (lambda: None)
    for tr in (eager, comp):
        while tr.step < start - 1:
            tr.env_step()

    # one fixed batch for the critic-loss timing
    b = eager.rb.sample(cfg.batch_size, eager.gen, envs=eager._strat_envs)
    tw_a, tw_c = eager.target_weights()
    noise = torch.randn(cfg.batch_size, eager.env.n_actuators, device=eager.device)
    args = (eager.normalize(b["obs"]), eager.normalize(b["next_obs"]), b["action"], eager._strat_mu,
            eager.critic_rewards(b["reward_n"]), b["discount"], noise,
            None if tw_a is None else tw_a.layers, [None if w is None else w.layers for w in tw_c])
    explain = torch._dynamo.explain(eager._critic_core)(*args)
    print(f"{a.profile}/{a.encoder} B={cfg.batch_size} envs={cfg.num_envs} gs={cfg.gs} device={eager.device} "
          f"threads={a.threads} mode={a.mode} backend={a.backend}")
    print(f"critic loss: {explain.graph_count} graph(s), {explain.graph_break_count} break(s)")

    t0 = time.perf_counter()
    for _ in range(2):  # acting policy + critic loss (+ actor loss at the second update)
        comp.env_step()
    sync()
    print(f"compile (first 2 env steps of the compiled trainer): {time.perf_counter() - t0:.1f} s", flush=True)
    for _ in range(2):
        eager.env_step()

    compiled_core = comp._critic_fn
    res = {}
    for name, fn in (("eager", eager._critic_core), ("compiled", compiled_core)):
        for _ in range(3):
            fn(*args)[0].backward()
        sync()
        t0 = time.perf_counter()
        for _ in range(a.calls):
            fn(*args)[0].backward()
        sync()
        res[name] = (time.perf_counter() - t0) / a.calls
    print(f"critic loss fwd+bwd: eager {res['eager'] * 1e3:.2f} ms, compiled {res['compiled'] * 1e3:.2f} ms, "
          f"{res['eager'] / res['compiled']:.2f}x")
    for tr in (eager, comp):  # the timing above accumulated gradients outside the optimisers
        tr.opt_critic.zero_grad(set_to_none=True)
        tr.opt_actor.zero_grad(set_to_none=True)

    steps = {}
    for name, tr in (("eager", eager), ("compiled", comp)):
        sync()
        t0 = time.perf_counter()
        for _ in range(a.steps):
            tr.env_step()
        sync()
        steps[name] = (time.perf_counter() - t0) / a.steps
    print(f"env step (act + env + {cfg.gs} update(s)): eager {steps['eager'] * 1e3:.1f} ms, compiled "
          f"{steps['compiled'] * 1e3:.1f} ms, {steps['eager'] / steps['compiled']:.2f}x; "
          f"{cfg.num_envs / steps['compiled']:,.0f} env-steps/s compiled")
    print(f"[load {os.getloadavg()[0]:.1f}]  (eager-vs-compiled equality is tested in tests/test_compile.py; over many "
          f"steps float rounding is amplified by the chaotic env)")


if __name__ == "__main__":
    main()
