"""Soak test of the control env (paper §2.1): many envs × many control steps of random actions, all three cases.

Counts non-finite observations/rewards (must be 0), terminations and episode returns, and prints the
throughput. Larger than the unit test (1024 × 2000):

    .venv/bin/python benchmarks/env_soak.py [--envs 4096] [--steps 10000] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import torch

from hfrl.physics.env import KSControlEnv


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=4096, help="parallel envs")
    p.add_argument("--steps", type=int, default=10000, help="control steps per case")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    a = p.parse_args()
    for case in (1, 2, 3):
        env = KSControlEnv(num_envs=a.envs, case=case, device=a.device, seed=case)
        env.reset()
        g = torch.Generator(device=env.device).manual_seed(case)
        bad = torch.zeros((), dtype=torch.long, device=env.device)
        n_term = torch.zeros_like(bad)
        t = time.perf_counter()
        for _ in range(a.steps):
            obs, r, term, trunc, info = env.step(torch.rand(a.envs, 8, generator=g, device=env.device) * 2 - 1)
            bad += (~torch.isfinite(obs)).sum() + (~torch.isfinite(r)).sum()
            n_term += term.sum()
        dt = time.perf_counter() - t
        print(f"case {case}: {a.envs} envs x {a.steps} steps: non-finite values {int(bad)}, "
              f"terminations {int(n_term)}, {a.envs * a.steps / dt:,.0f} control-steps/s")


if __name__ == "__main__":
    main()
