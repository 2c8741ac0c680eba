"""Probe (issue 6): what ``torch.compile`` does to the trainer's critic loss, forward + backward.

Not wired into the trainer yet. On one fixed stratified batch of a real ``Trainer`` (buffer filled by its own
random phase and a few updates), this prints the compile time, the number of graphs and graph breaks
dynamo makes of ``Trainer.critic_loss`` (with the break reasons and where they happen), and the time per
forward + backward, eager against compiled, in the same process. The same batch tensors are passed every
call, so nothing recompiles here; a trainer would pass new batch tensors, and the grouping cache's identity
checks are among the break reasons, so recompiles there are not ruled out by this probe.

    .venv/bin/python benchmarks/compile_probe.py --profile cpu --encoder mlp --calls 30
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hfrl.config import make_config  # noqa: E402
from hfrl.trainer import Trainer  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu", help="smoke | cpu | paper")
    p.add_argument("--encoder", default="mlp", help="mlp | fourier | kan | concat")
    p.add_argument("--calls", type=int, default=30, help="timed forward+backward calls per variant")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    if a.calls < 1:
        p.error("--calls must be >= 1")
    torch.set_num_threads(a.threads)
    cfg = make_config(a.profile, encoder=a.encoder, sampling="stratified", device=a.device)
    cfg = cfg.replace(total_env_steps=cfg.num_envs * (cfg.learning_starts_steps + 50))
    tr = Trainer(cfg)
    for _ in range(cfg.learning_starts_steps + 5):
        tr.env_step()
    b = tr.rb.sample(cfg.batch_size, tr.gen, envs=tr._strat_envs)
    args = (tr.normalize(b["obs"]), tr.normalize(b["next_obs"]), b["action"], tr._strat_mu,
            tr.critic_rewards(b["reward_n"]), b["discount"])
    sync = torch.cuda.synchronize if tr.device.type == "cuda" else (lambda: None)

    def loss_fn(*x):
        return tr.critic_loss(*x)[0]

    def step(fn):
        fn(*args).backward()

    explain = torch._dynamo.explain(loss_fn)(*args)
    where = collections.Counter()
    for r in explain.break_reasons:
        fr = r.user_stack[-1] if r.user_stack else None
        where[(r.reason.splitlines()[0][:80], f"{os.path.basename(fr.filename)}:{fr.lineno}" if fr else "?")] += 1
    print(f"{a.profile}/{a.encoder} B={cfg.batch_size} device={tr.device}: {explain.graph_count} graphs, "
          f"{explain.graph_break_count} breaks")
    for (reason, loc), n in where.most_common():
        print(f"  {n} x {loc}: {reason}")
    compiled = torch.compile(loss_fn)
    t0 = time.perf_counter()
    step(compiled)
    sync()
    print(f"compile (first call): {time.perf_counter() - t0:.1f} s", flush=True)
    res = {}
    for name, fn in (("eager", loss_fn), ("compiled", compiled)):
        for _ in range(3):
            step(fn)
        sync()
        t0 = time.perf_counter()
        for _ in range(a.calls):
            step(fn)
        sync()
        res[name] = (time.perf_counter() - t0) / a.calls
        print(f"{name:8s} {res[name] * 1e3:.2f} ms per critic-loss forward+backward", flush=True)
    print(f"eager / compiled = {res['eager'] / res['compiled']:.2f}x  [load {os.getloadavg()[0]:.1f}]")


if __name__ == "__main__":
    main()
