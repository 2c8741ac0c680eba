"""Reference experiment, not part of hfrl: a plain batched TD3 with μ̃ concatenated to the input.

The `cpu` profile is calibrated against a plain batched TD3 with μ concatenated (64 envs, 2 cores).
This script is that reference, written independently of hfrl's trainer (no hypernetwork, no n-step replay,
no normalisers, no TQC) on hfrl's own env and evaluation protocol, so its numbers can sit beside the
trainer's. It trains in about 1 min per 6000 vector steps on one core and prints the periodic evaluation
and the final test (9 μ, 4 episodes each, the same seeds as every hfrl policy). docs/experiments.md lists
what it measured.

    .venv/bin/python benchmarks/plain_td3.py steps=6000 rscale=10 layers=1 hidden=128
    .venv/bin/python benchmarks/plain_td3.py steps=6000 out=softsign muscale=1     # softsign, raw μ̃

Options (key=value): steps (vector steps, 6000), gs (updates per vector step, 1), batch (256), hidden (256),
layers (hidden layers, 2), out (tanh | softsign), rscale (critic reward factor, 1), muscale (μ̃ input factor,
0.1), expl (0.1), pn (target smoothing std, 0.2), lr (3e-4), eps (Adam ε, 1e-8), tau (0.005), gamma (0.99),
cos (1 = cosine lr decay), seed (0), save (path for the trained actor), act (hidden activation of actor and
critics: relu | silu | elu | tanh, relu).
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time

import torch
import torch.nn as nn

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hfrl.experiments import evaluation as evaluate  # noqa: E402
from hfrl.physics.env import KSControlEnv  # noqa: E402

DEFAULTS = dict(steps=6000, gs=1, batch=256, hidden=256, layers=2, out="tanh", rscale=1.0, muscale=0.1, expl=0.1,
                pn=0.2, lr=3e-4, eps=1e-8, tau=0.005, gamma=0.99, cos=0, seed=0, save="", act="relu")
ACTS = {"relu": nn.ReLU, "silu": nn.SiLU, "elu": nn.ELU, "tanh": nn.Tanh}
N_ENVS, RANDOM_STEPS, BUFFER = 64, 150, 200_000


def parse(argv):
    opts = dict(DEFAULTS)
    for a in argv:
        key, sep, val = a.partition("=")
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"bad option {a!r}; use key=value with key in {sorted(DEFAULTS)}")
        opts[key] = type(DEFAULTS[key])(val)
    if opts["out"] not in ("tanh", "softsign"):
        raise SystemExit(f"out must be tanh or softsign, got {opts['out']!r}")
    if opts["act"] not in ACTS:
        raise SystemExit(f"act must be one of {sorted(ACTS)}, got {opts['act']!r}")
    if opts["steps"] <= RANDOM_STEPS:
        raise SystemExit(f"steps must exceed the {RANDOM_STEPS} random-action steps")
    return opts


def mlp(n_in, n_out, o, squash=None):
    layers, d = [], n_in
    for _ in range(o["layers"]):
        layers += [nn.Linear(d, o["hidden"]), ACTS[o["act"]]()]
        d = o["hidden"]
    layers.append(nn.Linear(d, n_out))
    if squash is not None:
        layers.append(squash)
    return nn.Sequential(*layers)


def policy_for(actor, muscale):
    def make(env):
        m = env.mu_tilde.float()[:, None] * muscale
        return lambda obs: actor(torch.cat([obs.float(), m], 1)).to(obs.dtype)
    return make


def main():
    o = parse(sys.argv[1:])
    torch.set_num_threads(1)
    torch.manual_seed(o["seed"])
    env = KSControlEnv(N_ENVS, 1, mu=None, seed=o["seed"])
    obs, _ = env.reset(seed=o["seed"])
    mu = env.mu_tilde.float()[:, None] * o["muscale"]
    actor = mlp(65, 8, o, nn.Tanh() if o["out"] == "tanh" else nn.Softsign())
    q1, q2 = mlp(73, 1, o), mlp(73, 1, o)
    t_actor, t_q1, t_q2 = copy.deepcopy(actor), copy.deepcopy(q1), copy.deepcopy(q2)
    opt_a = torch.optim.Adam(actor.parameters(), lr=o["lr"], eps=o["eps"])
    opt_c = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=o["lr"], eps=o["eps"])
    n_upd = (o["steps"] - RANDOM_STEPS) * o["gs"]
    decay = lambda k: 0.5 * (1 + math.cos(math.pi * min(k, n_upd) / n_upd)) if o["cos"] else 1.0  # noqa: E731
    sched_a, sched_c = (torch.optim.lr_scheduler.LambdaLR(opt, decay) for opt in (opt_a, opt_c))
    cap = BUFFER // N_ENVS  # ring buffer of one-step transitions, (cap, envs, ...)
    O, O2 = torch.zeros(cap, N_ENVS, 64), torch.zeros(cap, N_ENVS, 64)
    A, R, D = torch.zeros(cap, N_ENVS, 8), torch.zeros(cap, N_ENVS), torch.zeros(cap, N_ENVS)
    ptr, full, it, t0 = 0, False, 0, time.time()
    for t in range(o["steps"]):
        with torch.no_grad():
            if t < RANDOM_STEPS:
                a = torch.rand(N_ENVS, 8) * 2 - 1
            else:
                a = (actor(torch.cat([obs.float(), mu], 1)) + o["expl"] * torch.randn(N_ENVS, 8)).clamp(-1, 1)
        nobs, r, term, _, info = env.step(a)
        # the terminal observation of finished envs, bootstrapped through truncation but not termination
        O[ptr], A[ptr], R[ptr] = obs.float(), a, r.float() * o["rscale"]
        O2[ptr], D[ptr] = info["final_obs"].float(), term.float()
        ptr = (ptr + 1) % cap
        full = full or ptr == 0
        obs = nobs
        n = cap if full else ptr
        for _ in range(o["gs"] if t >= RANDOM_STEPS else 0):
            it += 1
            i, j = torch.randint(0, n, (o["batch"],)), torch.randint(0, N_ENVS, (o["batch"],))
            s, act, rew, s2, done, m = O[i, j], A[i, j], R[i, j], O2[i, j], D[i, j], mu[j]
            with torch.no_grad():
                noise = (o["pn"] * torch.randn(o["batch"], 8)).clamp(-0.5, 0.5)
                a2 = (t_actor(torch.cat([s2, m], 1)) + noise).clamp(-1, 1)
                x2 = torch.cat([s2, a2, m], 1)
                y = rew + o["gamma"] * (1 - done) * torch.min(t_q1(x2), t_q2(x2))[:, 0]
            x = torch.cat([s, act, m], 1)
            loss_c = ((q1(x)[:, 0] - y) ** 2).mean() + ((q2(x)[:, 0] - y) ** 2).mean()
            opt_c.zero_grad()
            loss_c.backward()
            opt_c.step()
            sched_c.step()
            if it % 2 == 0:  # delayed actor update and Polyak averaging
                loss_a = -q1(torch.cat([s, actor(torch.cat([s, m], 1)), m], 1)).mean()
                opt_a.zero_grad()
                loss_a.backward()
                opt_a.step()
                sched_a.step()
                sched_a.step()  # the actor's schedule counts updates, as the critic's does
                with torch.no_grad():
                    for net, tnet in ((actor, t_actor), (q1, t_q1), (q2, t_q2)):
                        for p, tp in zip(net.parameters(), tnet.parameters()):
                            tp.lerp_(p, o["tau"])
        if (t + 1) % 500 == 0:
            res = evaluate.periodic_eval(policy_for(actor, o["muscale"]), 1, n_episodes=10)
            print(f"{t + 1} eval {res['mean']:.3f} min {res['min']:.3f} wall {time.time() - t0:.0f} s", flush=True)
    if o["save"]:
        torch.save(actor.state_dict(), o["save"])
    res = evaluate.final_test(policy_for(actor, o["muscale"]), 1, episodes_per_mu=4)
    print(f"test {res['mean']:.3f} per-mu", [round(x, 2) for x in res["per_mu_mean"]])


if __name__ == "__main__":
    main()
