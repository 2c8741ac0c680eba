"""Critic parameterisations (the TQC critics of paper §2.2) fitted to a fixed teacher critic, supervised.

A diagnostic, added 2026-12-17 (e2b91e5).

The RL loop mixes how well a critic *can* represent Q with how it behaves under TD targets, a moving actor and
Polyak targets. This script takes the first part alone: it rolls out a trained run's policy (its own exploration
noise, the run's envs × ``--steps-data`` control steps), labels every (state, action, μ̃) with that run's critics' 2 × M
quantiles, and fits fresh students to them by MSE with the trainer's optimiser settings (Adam, lr 3·10⁻⁴, batch
256). It prints the held-out MSE (a quarter of the samples, at most 4,096) at each quarter of ``--steps`` and
the error of the actor's signal ∂Q/∂a (mean over critics and quantiles) at the data's actions, relative to the
teacher's.

    python benchmarks/critic_fit.py runs/<a cpu-profile run> --steps 3000
    python benchmarks/critic_fit.py RUN --variants plain gen_profile --steps 1000

Students (all with the teacher's profile ``agent_kwargs``, so the same widths and activations):
``plain`` concat's MLP critics (``plain_part="critics"``; torch's nn.Linear init, std 1/√(3 fan_in));
``plain_x3`` the same with weights × √3 (std 1/√fan_in, the generated networks' fan-in-correct scale);
``gen_profile`` the profile's generated critics.
"""

from __future__ import annotations

import argparse
import time

import torch

from hfrl.agents import build_agent
from hfrl.experiments.runner import load_trained

VARIANTS = {
    "plain": dict(plain_part="critics"),
    "plain_x3": dict(plain_part="critics"),
    "gen_profile": dict(),
}


def scale_plain_weights(agent, factor: float) -> None:
    with torch.no_grad():
        for net in agent.critic_hypers:
            for m in net:
                if isinstance(m, torch.nn.Linear):
                    m.weight.mul_(factor)


def dq_da(agent, obs, act, mu) -> torch.Tensor:
    act = act.clone().requires_grad_(True)
    with torch.enable_grad():
        q = agent.q_values(obs, act, mu).mean((0, 2)).sum()
        return torch.autograd.grad(q, act)[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a trained run folder (its policy makes the data, its critics the labels)")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps per student (default 3000)")
    p.add_argument("--steps-data", type=int, default=600, help="control steps of the 64-env rollout (default 600)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    if args.steps < 4:
        p.error("--steps must be >= 4")
    if args.steps_data < 1:
        p.error("--steps-data must be >= 1")
    torch.set_num_threads(args.threads)

    tr = load_trained(args.run_dir)
    torch.manual_seed(0)
    obs_l, act_l, mu_l = [], [], []
    obs = tr.obs
    for _ in range(args.steps_data):
        a = tr.act(obs)  # the run's exploring policy
        obs_l.append(tr.normalize(obs)); act_l.append(a); mu_l.append(tr.env.mu_tilde.clone())
        obs = tr.env.step(a)[0]
    O, A, M = torch.cat(obs_l), torch.cat(act_l), torch.cat(mu_l).reshape(-1)
    with torch.no_grad():
        Y = tr.agent.q_values(O, A, M)
    g = torch.Generator().manual_seed(1)
    perm = torch.randperm(O.shape[0], generator=g)
    n_test = min(4096, O.shape[0] // 4)  # held out
    test, train = perm[:n_test], perm[n_test:]
    G_teacher = dq_da(tr.agent, O[test], A[test], M[test])
    print(f"teacher {args.run_dir} ({tr.cfg.encoder}, plain_part={tr.cfg.agent_kwargs.get('plain_part', 'none')}); "
          f"{O.shape[0]} samples, {M.unique().numel()} μ̃, Q mean {float(Y.mean()):.3f} std {float(Y.std()):.3f}")
    print("| student | test MSE at 1/4, 1/2, 3/4, 1 of the steps | ∂Q/∂a rel. error | s |")
    print("|---|---|---|---|")
    base = {k: v for k, v in tr.cfg.agent_kwargs.items() if k != "plain_part"}
    encoder = "mlp" if tr.cfg.encoder == "concat" else tr.cfg.encoder
    for name in args.variants:
        torch.manual_seed(0)
        st = build_agent(encoder, tr.cfg.critic, n_quantiles=tr.cfg.n_quantiles, **{**base, **VARIANTS[name]})
        if name == "plain_x3":
            scale_plain_weights(st, 3 ** 0.5)
        st.train()
        opt = torch.optim.Adam(list(st.critic_parameters()), lr=3e-4)
        t0, curve = time.time(), []
        for s in range(args.steps):
            idx = train[torch.randint(train.numel(), (256,), generator=g)]
            loss = (st.q_values(O[idx], A[idx], M[idx]) - Y[:, idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if (s + 1) % (args.steps // 4) == 0 and len(curve) < 4:
                st.eval()
                with torch.no_grad():
                    curve.append(float((st.q_values(O[test], A[test], M[test]) - Y[:, test]).pow(2).mean()))
                st.train()
        st.eval()
        rel = float((dq_da(st, O[test], A[test], M[test]) - G_teacher).norm() / G_teacher.norm())
        print(f"| {name} | {' / '.join(f'{c:.4f}' for c in curve)} | {rel:.3f} | {time.time() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
