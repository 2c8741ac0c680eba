"""Seconds per gradient step and peak memory of one full TQC update (paper §2.4, Algorithm 1).

One update = target weights for the next state (no grad) → smoothed target action → pooled/truncated TQC
target; critic weights generated once → quantile Huber loss → AdamW step on the two critic hypernetworks;
actor weights generated once, critic-1 weights reused (detached) → actor loss → AdamW step; Polyak update
of all three target hypernetworks. Each configuration runs in its own subprocess so peak RSS is its own.

    python benchmarks/update_step.py --scale both --steps 3
    python benchmarks/update_step.py --scale cpu --device cuda
    python benchmarks/update_step.py --scale cpu --bf16      # adds the bfloat16-autocast update
    python benchmarks/update_step.py --scale paper --optimizers   # AdamW default vs foreach vs fused
    python benchmarks/update_step.py --scale paper --trainer      # also the real Trainer.update, uniform and
                                                                  # stratified sampling (--trainer-only: just those)
    python benchmarks/update_step.py --scale paper --trainer-only --compile default   # + compile_agent=default

Each scale also prints a roofline lower bound for its big-batch update, from two rates measured in the same
process: the update's FLOPs (:func:`update_flops`) at the measured fp32 GEMM rate, and the bytes the
optimiser and Polyak averaging must move (:func:`adamw_bytes`) at the measured copy bandwidth.

Scales: ``paper`` = Table 5 hypernetworks (3 × ~30M, widths 256/512/1024), B = 32768, 19 unique μ̃;
``cpu`` = the small-width CPU profile (widths 64/128/256). Each scale also runs the naive per-sample variant
(hypernetworks on every sample's μ̃, per-sample weights via bmm) on a small batch, with the grouped variant
on the same small batch beside it, as the ratio baseline.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from hfrl.agents.critics import actor_loss, quantile_huber_loss, smoothed_target_action, tqc_target  # noqa: E402
from hfrl.agents import build_agent, count_parameters, polyak_update  # noqa: E402
from hfrl.experiments.profiles import make_config  # noqa: E402
from hfrl.training.trainer import Trainer  # noqa: E402

SCALES = {"paper": dict(), "cpu": dict(widths=(64, 128, 256))}
N_UNIQUE = 19
TOP_DROP = 5


def make_batch(B, cfg, device, gen):
    mu_grid = torch.linspace(-10, 10, N_UNIQUE)
    mu = mu_grid[torch.arange(B) % N_UNIQUE][torch.randperm(B, generator=gen)]
    f = lambda *s: torch.randn(*s, generator=gen).to(device)  # noqa: E731
    return dict(obs=f(B, cfg.obs_dim), act=f(B, cfg.act_dim).clamp(-1, 1), r=f(B),
                disc=torch.full((B,), 0.97).to(device), next_obs=f(B, cfg.obs_dim), mu=mu.to(device))


def grouped_update(agent, target, opt_a, opt_c, b, tau=0.01, autocast=False):
    """One update; ``autocast=True`` runs the forward passes under bfloat16 autocast (losses in float32),
    as ``TrainConfig.autocast="bf16"`` does in the trainer."""
    mu_u = torch.unique(b["mu"])
    ac = lambda: torch.autocast(b["mu"].device.type, dtype=torch.bfloat16, enabled=autocast)  # noqa: E731
    with torch.no_grad(), ac():
        tw_a = target.actor_weights(mu_u)
        tw_c = target.critic_weights(mu_u)
        a2 = smoothed_target_action(target.act(b["next_obs"], b["mu"], tw_a).float())
        nq = target.q_values(b["next_obs"], a2, b["mu"], tw_c).float()
    y = tqc_target(nq, b["r"], b["disc"], TOP_DROP)
    with ac():
        cw = agent.critic_weights(mu_u)
        q = agent.q_values(b["obs"], b["act"], b["mu"], cw)
    loss_c = quantile_huber_loss(q.float(), y)
    opt_c.zero_grad(set_to_none=True)
    loss_c.backward()
    opt_c.step()
    with ac():
        aw = agent.actor_weights(mu_u)
        q1 = agent.q1(b["obs"], agent.act(b["obs"], b["mu"], aw), b["mu"], [w.detach() for w in cw])
    loss_a = actor_loss(q1.float())
    opt_a.zero_grad(set_to_none=True)
    loss_a.backward()
    opt_a.step()
    polyak_update(target, agent, tau)


def _per_sample_weights(hyper, mu):
    return hyper.heads(hyper.encoder(mu))  # B copies of every generated tensor


def _apply_per_sample(x, layers, spec):
    h = x
    for (W, b, s), (_, _, act) in zip(layers, spec):
        h = s * torch.bmm(W, h[:, :, None])[:, :, 0] + b
        h = torch.relu(h) if act == "relu" else (torch.nn.functional.softsign(h) if act == "softsign" else h)
    return h


def naive_update(agent, target, opt_a, opt_c, b, tau=0.01):
    cfg, mu = agent.config, b["mu"]
    A, Cs = cfg.actor_layers, cfg.critic_layers
    with torch.no_grad():
        a2 = smoothed_target_action(_apply_per_sample(b["next_obs"], _per_sample_weights(target.actor_hyper, mu), A))
        x2 = torch.cat([b["next_obs"], a2], 1)
        zq = torch.stack([_apply_per_sample(x2, _per_sample_weights(h, mu), Cs) for h in target.critic_hypers])
        y = tqc_target(zq, b["r"], b["disc"], TOP_DROP)
    cws = [_per_sample_weights(h, mu) for h in agent.critic_hypers]
    x = torch.cat([b["obs"], b["act"]], 1)
    loss_c = quantile_huber_loss(torch.stack([_apply_per_sample(x, w, Cs) for w in cws]), y)
    opt_c.zero_grad(set_to_none=True)
    loss_c.backward()
    opt_c.step()
    a = _apply_per_sample(b["obs"], _per_sample_weights(agent.actor_hyper, mu), A)
    w1 = [(W.detach(), bb.detach(), s.detach()) for W, bb, s in cws[0]]
    loss_a = actor_loss(_apply_per_sample(torch.cat([b["obs"], a], 1), w1, Cs))
    opt_a.zero_grad(set_to_none=True)
    loss_a.backward()
    opt_a.step()
    polyak_update(target, agent, tau)


def _make_opt(params):
    try:
        return torch.optim.AdamW(params, lr=3e-4, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=3e-4, foreach=True)


def _sync_for(device):
    """A function that waits for the device (CUDA) or does nothing (CPU), for honest wall-clock timings."""
    return torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)


def _peak_bytes(device):
    """Peak memory so far: CUDA max_allocated, or this process's peak RSS on CPU (see ``peak_kind``)."""
    if str(device).startswith("cuda"):
        return torch.cuda.max_memory_allocated()
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def gemm_gflops(device):
    """fp32 GEMM rate right now (the machine may be shared: report it next to the timings)."""
    a = torch.randn(2048, 2048, device=device)
    a @ a
    sync = _sync_for(device)
    sync()
    t0 = time.perf_counter()
    for _ in range(3):
        a @ a
    sync()
    return 3 * 2 * 2048 ** 3 / (time.perf_counter() - t0) / 1e9


def copy_bandwidth_gbs(device, mib=256):
    """Memory bandwidth right now: bytes read + written per second by a large tensor copy."""
    n = mib * 2 ** 20 // 4
    a, b = torch.ones(n, device=device), torch.empty(n, device=device)
    b.copy_(a)
    sync = _sync_for(device)
    sync()
    t0 = time.perf_counter()
    for _ in range(5):
        b.copy_(a)
    sync()
    return 5 * 2 * n * 4 / (time.perf_counter() - t0) / 1e9


def update_flops(cfg, batch, n_unique, n_params):
    """FLOPs of one update (multiply-add = 2): generated networks on the batch — target actor and critics
    forward; online critics forward + backward (×3); actor forward + backward and critic 1 forward + backward
    to the action (×3 each) — plus the hypernetworks on the unique μ̃ (target forward, online forward +
    backward for the critics every step and the actor every second step: ≈ 3.5 passes over all parameters)."""
    a = sum(i * o for i, o, _ in cfg.actor_layers)
    c = sum(i * o for i, o, _ in cfg.critic_layers)
    per_sample = a + 2 * c + 3 * 2 * c + (3 * a + 3 * c) / 2
    return 2 * batch * per_sample + 2 * n_unique * n_params * 3.5


def adamw_bytes(n_critic, n_actor):
    """Bytes the optimiser and Polyak averaging must move per update at best: fused AdamW reads p, g, m, v and
    writes p, m, v (7 × 4 bytes per float32 parameter) for the critics every update and the actor every second
    update; Polyak reads target and online and writes target (3 × 4 bytes) every second update."""
    return 28 * (n_critic + n_actor / 2) + 12 * (n_critic + n_actor) / 2


def time_optimizers(scale, device, steps=3):
    """Seconds per AdamW step over the critic hypernetworks' parameters: torch's default, foreach, fused."""
    agent = build_agent("mlp", "tqc", device=device, **SCALES[scale])
    params = list(agent.critic_parameters())
    for p in params:
        p.grad = torch.randn_like(p) * 1e-3
    sync = _sync_for(device)
    out = {}
    for name, kw in (("default", {}), ("foreach", dict(foreach=True)), ("fused", dict(fused=True))):
        opt = torch.optim.AdamW(params, lr=3e-4, **kw)
        opt.step()
        sync()
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            opt.step()
            sync()
            times.append(time.perf_counter() - t0)
        out[name] = min(times)
        del opt
    return dict(params=sum(p.numel() for p in params), **out)


def trainer_update_config(profile, batch, device, num_envs, sampling="uniform", compile_mode="none", **overrides):
    """The ``profile``'s TrainConfig for timing ``Trainer.update`` at batch ``batch`` with ``num_envs`` envs: its
    buffer holds just enough n-step windows for ``batch`` when updates start (a small buffer, little memory).
    ``overrides`` go to :func:`make_config` (e.g. ``agent_kwargs``, ``compile_backend``)."""
    per_env = -(-batch // num_envs) + 4
    return make_config(profile, device=device, batch_size=batch, buffer_size=per_env * num_envs, num_envs=num_envs,
                       sampling=sampling, compile_agent=compile_mode, **overrides)


def time_trainer_update(cfg, steps, warmup_pairs=1):
    """Seconds per ``hfrl.training.trainer.Trainer.update`` of ``cfg`` (fused AdamW, target weights once per
    Polyak step, replay sampling and normalisation included) on a trainer whose buffer was filled by its own
    random phase; the mean over whole actor/critic pairs (the two kinds of update differ) after
    ``warmup_pairs`` untimed pairs (CUDA-graph recording). ``fill_s``: building the trainer and its random phase,
    whose last step runs the first updates (optimiser state, compilation). Returns the trainer too."""
    t0 = time.perf_counter()
    torch.manual_seed(0)
    tr = Trainer(cfg)
    for _ in range(cfg.learning_starts_steps):  # random-action transitions; the last step runs the first
        tr.env_step()                            # GS updates (warm-up: optimiser state, compilation)
    sync = _sync_for(tr.device)
    sync()
    fill_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(2 * warmup_pairs):
        tr.update()
    sync()
    warmup_s = time.perf_counter() - t0
    pairs = max(1, steps // 2)
    t0 = time.perf_counter()
    for _ in range(2 * pairs):
        tr.update()
    sync()
    dt = (time.perf_counter() - t0) / (2 * pairs)
    return dict(fill_s=fill_s, warmup_s=warmup_s, s_per_step=dt, updates=2 * pairs,
                peak_mem_gb=_peak_bytes(tr.device) / 1e9, params=count_parameters(tr.agent)["trainable"]), tr


def run_trainer(scale, batch, steps, device, sampling="uniform", compile_mode="none"):
    """The real ``Trainer.update`` on a paper-profile trainer (:func:`time_trainer_update`).
    ``sampling`` is the TrainConfig field: "stratified" batches arrive grouped by μ̃ (no per-batch grouping);
    ``compile_mode`` is ``compile_agent`` (the random phase's last step, with the first updates, pays the compile)."""
    cfg = trainer_update_config("paper", batch, device, 1024, sampling, compile_mode, agent_kwargs=SCALES[scale])
    t, _ = time_trainer_update(cfg, steps)
    return dict(scale=scale, variant="trainer", sampling=sampling, compile=compile_mode, batch=batch,
                gemm_gflops=gemm_gflops(device), loadavg=os.getloadavg()[0], threads=torch.get_num_threads(), **t)


def run_one(scale, variant, batch, steps, device, dtype):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    agent = build_agent("mlp", "tqc", device=device, dtype=dtype, **SCALES[scale])
    target = copy.deepcopy(agent)
    opt_a, opt_c = _make_opt(list(agent.actor_parameters())), _make_opt(list(agent.critic_parameters()))
    b = make_batch(batch, agent.config, device, gen)
    b = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in b.items()}
    if variant == "grouped-bf16":
        step = lambda *a: grouped_update(*a, autocast=True)  # noqa: E731
    else:
        step = grouped_update if variant == "grouped" else naive_update
    sync = _sync_for(device)
    step(agent, target, opt_a, opt_c, b)  # warm-up (allocates optimiser state)
    sync()
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step(agent, target, opt_a, opt_c, b)
        sync()
        times.append(time.perf_counter() - t0)
    peak = _peak_bytes(device)
    n_critic = sum(p.numel() for p in agent.critic_parameters())
    n_actor = sum(p.numel() for p in agent.actor_parameters())
    return dict(scale=scale, variant=variant, batch=batch, unique_mu=N_UNIQUE, device=str(device),
                gflop=update_flops(agent.config, batch, N_UNIQUE, n_critic + n_actor) / 1e9,
                opt_gb=adamw_bytes(n_critic, n_actor) / 1e9, copy_gbs=copy_bandwidth_gbs(device),
                gemm_gflops=gemm_gflops(device), loadavg=os.getloadavg()[0],
                threads=torch.get_num_threads(), params=count_parameters(agent)["trainable"],
                s_per_step=min(times), s_per_step_median=sorted(times)[len(times) // 2],
                peak_mem_gb=peak / 1e9, peak_kind="cuda max_allocated" if str(device).startswith("cuda") else "RSS")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", choices=["paper", "cpu", "both"], default="both")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32768)
    ap.add_argument("--naive-batch", type=int, default=256)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument("--bf16", action="store_true", help="also time the grouped update under bfloat16 autocast")
    ap.add_argument("--optimizers", action="store_true",
                    help="also time one AdamW step over the critic hypernetworks: torch default, foreach, fused")
    ap.add_argument("--trainer", action="store_true",
                    help="also time the real Trainer.update (paper profile, buffer filled by its random phase)")
    ap.add_argument("--trainer-only", action="store_true",
                    help="time only the real Trainer.update rows (uniform and stratified sampling)")
    ap.add_argument("--compile", default=None, metavar="MODE",
                    help="with --trainer/--trainer-only: also time the stratified Trainer.update with "
                         "compile_agent=MODE")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.steps < 1 or args.batch < 1 or args.naive_batch < 1:
        ap.error("--steps, --batch and --naive-batch must be >= 1")
    dtype = getattr(torch, args.dtype)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.child:
        scale, variant, batch = args.child.split(":")
        if variant == "optimizers":
            print(json.dumps(time_optimizers(scale, args.device, args.steps)))
        elif variant.startswith("trainer"):
            sampling, _, mode = (variant.partition("-")[2] or "uniform").partition("+")
            print(json.dumps(run_trainer(scale, int(batch), args.steps, args.device, sampling, mode or "none")))
        else:
            print(json.dumps(run_one(scale, variant, int(batch), args.steps, args.device, dtype)))
        return
    scales = ["paper", "cpu"] if args.scale == "both" else [args.scale]
    rows = []

    def child(scale, variant, batch):
        cmd = [sys.executable, os.path.abspath(__file__), "--child", f"{scale}:{variant}:{batch}",
               "--steps", str(args.steps), "--device", args.device, "--dtype", args.dtype,
               "--threads", str(args.threads)]
        # passive OpenMP waiting: on a shared CPU, spinning workers of a descheduled team made every small
        # op wait for a time slice (2-thread runs became 3-10x slower than 1-thread ones under load)
        env = dict(os.environ)
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        out = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if out.returncode != 0:
            print(out.stderr, file=sys.stderr)
            raise SystemExit(f"{scale}/{variant}/B={batch} failed")
        return json.loads(out.stdout.strip().splitlines()[-1])

    for scale in scales:
        if args.optimizers:
            o = child(scale, "optimizers", 0)
            print(f"{scale:5s} AdamW step over {o['params']:,} critic parameters: default {o['default']:.4f} s, "
                  f"foreach {o['foreach']:.4f} s, fused {o['fused']:.4f} s "
                  f"(fused {o['default'] / o['fused']:.1f}x faster than the default)", flush=True)
        if args.trainer or args.trainer_only:
            ts = {}
            for sampling in ("uniform", "stratified") + ((f"stratified+{args.compile}",) if args.compile else ()):
                t = ts[sampling] = child(scale, f"trainer-{sampling}", args.batch)
                print(f"{scale:5s} Trainer.update sampling={sampling:10s} B={args.batch:6d} params={t['params']:,} "
                      f"{t['s_per_step']:.4f} s/update (mean over actor+critic pairs) peak {t['peak_mem_gb']:.2f} GB "
                      f"threads={t['threads']} warm-up {t['warmup_s']:.1f} s "
                      f"[GEMM {t['gemm_gflops']:.0f} GFLOP/s, load {t['loadavg']:.1f}]", flush=True)
            print(f"{scale:5s} stratified / uniform: "
                  f"{ts['stratified']['s_per_step'] / ts['uniform']['s_per_step']:.3f}", flush=True)
            if args.compile:
                print(f"{scale:5s} compiled ({args.compile}) / stratified eager: "
                      f"{ts['stratified+' + args.compile]['s_per_step'] / ts['stratified']['s_per_step']:.3f}",
                      flush=True)
            if args.trainer_only:
                continue
        variants = [("grouped", args.batch)] + ([("grouped-bf16", args.batch)] if args.bf16 else [])
        for variant, batch in variants + [("grouped", args.naive_batch), ("naive", args.naive_batch)]:
            row = child(scale, variant, batch)
            rows.append(row)
            print(f"{scale:5s} {variant:12s} B={batch:6d} U={N_UNIQUE} params={row['params']:,} "
                  f"{row['s_per_step']:.4f} s/step (median {row['s_per_step_median']:.4f}) "
                  f"peak {row['peak_mem_gb']:.2f} GB ({row['peak_kind']}) threads={row['threads']} "
                  f"[GEMM {row['gemm_gflops']:.0f} GFLOP/s, load {row['loadavg']:.1f}]", flush=True)
        g_big = next(r for r in rows if r["scale"] == scale and r["variant"] == "grouped" and r["batch"] == args.batch)
        t_flop = g_big["gflop"] / g_big["gemm_gflops"]
        t_mem = g_big["opt_gb"] / g_big["copy_gbs"]
        print(f"{scale:5s} roofline at B={args.batch}: {g_big['gflop']:.1f} GFLOP at the measured GEMM rate = "
              f"{t_flop:.3f} s; "
              f"optimiser + Polyak >= {g_big['opt_gb']:.2f} GB at the measured copy bandwidth "
              f"{g_big['copy_gbs']:.1f} GB/s = {t_mem:.3f} s; lower bound max/sum {max(t_flop, t_mem):.3f}/"
              f"{t_flop + t_mem:.3f} s against {g_big['s_per_step']:.3f} s measured", flush=True)
        g_small = next(r for r in rows
                       if r["scale"] == scale and r["variant"] == "grouped" and r["batch"] == args.naive_batch)
        n_small = next(r for r in rows if r["scale"] == scale and r["variant"] == "naive")
        print(f"{scale:5s} naive/grouped at B={args.naive_batch}: "
              f"{n_small['s_per_step'] / g_small['s_per_step']:.1f}x; "
              f"per-sample cost naive {n_small['s_per_step'] / args.naive_batch * 1e6:.1f} us vs grouped "
              f"{g_big['s_per_step'] / args.batch * 1e6:.2f} us at B={args.batch} "
              f"({n_small['s_per_step'] / args.naive_batch / (g_big['s_per_step'] / args.batch):.0f}x)")


if __name__ == "__main__":
    main()
