"""End-to-end wall clock of the real training loop (paper §2.4, Algorithm 1), split by component.

Runs ``hfrl.training.trainer.Trainer`` for N vectorised env steps of a profile (after its random phase, so every
step includes GS updates) and attributes the time to: env (KS solver + resets), replay (add + sample),
hypernet (weight generation, online and target), target nets (applying generated actor/critic weights),
losses (TQC/TD3 targets and losses), backward, optimiser (AdamW + cosine LR + Polyak), other. Timers are
exclusive (a component's time excludes the components called inside it); on CUDA each timer
synchronises, which costs a little but makes the split meaningful. With ``--set compile_agent=...`` the
functions inside the compiled losses cannot be timed one by one (a timer is a graph break): their time, the
compiled forward passes, shows as "other" (the first warm-up updates pay the compile).

With ``overlap_updates`` (on in the cpu profile) the critic step and half of the critics' passes run on a second
thread: their components are timed on that thread, so the split sums both threads' time and "other" (wall time
minus that sum) can be negative (``--set overlap_updates=false`` gives the serial split). ``--alternate N``
instead times N pairs of blocks of ``--steps`` env steps on one trainer, the update serial and then overlapped
(``overlap_updates`` trains bit for bit the same, so one trainer serves both and the machine's drift hits both
alike), and prints each block and the median ratio.

``--torch-profile K`` then runs K more env steps under ``torch.profiler`` (CPU, and CUDA kernels on a GPU)
and prints the operators with the largest self time — the op-level view behind the component split;
``--trace PATH`` also writes a Chrome trace (open it in chrome://tracing or Perfetto).

    .venv/bin/python benchmarks/full_run.py --profile cpu --encoder mlp --steps 50 [--set gs=4 ...]
    .venv/bin/python benchmarks/full_run.py --profile cpu --steps 20 --torch-profile 5 [--trace /tmp/t.json]
    .venv/bin/python benchmarks/full_run.py --profile cpu --encoder kan --steps 30 --alternate 5
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import threading
import time
from collections import defaultdict

import torch

from hfrl.agents import agent as hypernet, critics
from hfrl.experiments.profiles import make_config
from hfrl.physics.env import KSControlEnv
from hfrl.training import replay

TIMES = defaultdict(float)
_LOCAL = threading.local()  # per-thread timer stack: with overlap_updates the critic step times on its own thread
_SYNC = [False]
_TIMES_LOCK = threading.Lock()


def _stack():
    if not hasattr(_LOCAL, "stack"):
        _LOCAL.stack = []
    return _LOCAL.stack


def _now():
    if _SYNC[0]:
        torch.cuda.synchronize()
    return time.perf_counter()


def timed(category, fn):
    @functools.wraps(fn)
    def wrapper(*a, **k):
        t0 = _now()
        stack = _stack()
        stack.append(0.0)
        try:
            return fn(*a, **k)
        finally:
            inner = stack.pop()
            dt = _now() - t0
            with _TIMES_LOCK:
                TIMES[category] += dt - inner
            if stack:
                stack[-1] += dt
    return wrapper


def instrument(inside_losses: bool = True):
    KSControlEnv.step = timed("env", KSControlEnv.step)
    replay.NStepReplay.add = timed("replay", replay.NStepReplay.add)
    replay.NStepReplay.sample = timed("replay", replay.NStepReplay.sample)
    if inside_losses:
        A = hypernet.HyperAgent if hasattr(hypernet, "HyperAgent") else type(hypernet.build_agent("concat"))
        for name in ("actor_weights", "critic_weights"):
            setattr(A, name, timed("hypernet", getattr(A, name)))
        for name in ("act", "q_values", "q1"):
            setattr(A, name, timed("target nets", getattr(A, name)))
        for name in ("tqc_target", "quantile_huber_loss", "td3_target", "td3_loss", "actor_loss",
                     "smoothed_target_action"):
            setattr(critics, name, timed("losses", getattr(critics, name)))
    torch.Tensor.backward = timed("backward", torch.Tensor.backward)
    torch.optim.AdamW.step = timed("optimiser", torch.optim.AdamW.step)
    import hfrl.training.trainer as T

    T.polyak_update = timed("optimiser", T.polyak_update)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="cpu", help="smoke | cpu | paper")
    p.add_argument("--encoder", default="mlp", help="mlp | fourier | kan | concat")
    p.add_argument("--critic", default="tqc", help="tqc | td3")
    p.add_argument("--steps", type=int, default=50, help="vectorised env steps to time (after warm-up)")
    p.add_argument("--device", default=None, help="torch device (default: the profile's)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="TrainConfig overrides")
    p.add_argument("--torch-profile", type=int, default=0, metavar="K",
                   help="afterwards, K env steps under torch.profiler: top operators by self time")
    p.add_argument("--rows", type=int, default=15, help="operators listed by --torch-profile")
    p.add_argument("--trace", default=None, metavar="PATH", help="with --torch-profile: write a Chrome trace")
    p.add_argument("--alternate", type=int, default=0, metavar="N",
                   help="N pairs of --steps blocks, overlap_updates off then on, on one trainer; prints the ratio")
    a = p.parse_args()
    if a.alternate < 0:
        p.error(f"--alternate must be >= 0, got {a.alternate}")
    if a.torch_profile < 0:
        p.error(f"--torch-profile must be >= 0, got {a.torch_profile}")
    if a.trace and not a.torch_profile:
        p.error("--trace needs --torch-profile K (K >= 1)")
    over = dict(kv.split("=", 1) for kv in a.set)
    if a.device:
        over["device"] = a.device
    cfg = make_config(a.profile, encoder=a.encoder, critic=a.critic, **over)
    from hfrl.training.trainer import Trainer

    instrument(inside_losses=cfg.compile_agent == "none")
    tr = Trainer(cfg)
    _SYNC[0] = tr.device.type == "cuda"
    # Fill the buffer and leave the random phase quickly: jump the step counter past it.
    while tr.step < cfg.learning_starts_steps:
        tr.env_step()
    tr.step = max(tr.step, cfg.random_steps)
    for _ in range(3):
        tr.env_step()  # warm-up with updates
    if a.alternate:
        alternate(tr, a.alternate, a.steps)
        return
    TIMES.clear()
    t0 = _now()
    for _ in range(a.steps):
        tr.env_step()
    total = _now() - t0
    dev = (torch.cuda.get_device_name(tr.device) if tr.device.type == "cuda"
           else (platform.processor() or platform.machine()))
    print(f"{cfg.encoder}/{cfg.critic} profile={a.profile} device={tr.device} ({dev}) "
          f"threads={torch.get_num_threads()} envs={cfg.num_envs} batch={cfg.batch_size} gs={cfg.gs} "
          f"sampling={cfg.sampling} compile={cfg.compile_agent}")
    n_env, n_grad = a.steps * cfg.num_envs, a.steps * cfg.gs
    print(f"{a.steps} vector steps in {total:.2f} s: {n_env / total:,.0f} env-steps/s, "
          f"{n_grad / total:.2f} grad-steps/s")
    print(f"extrapolated {cfg.total_env_steps:,} env steps: {cfg.total_env_steps / (n_env / total) / 60:.1f} min")
    other = total - sum(TIMES.values())
    for k, v in sorted(list(TIMES.items()) + [("other", other)], key=lambda kv: -kv[1]):
        print(f"  {k:<12} {v:8.3f} s  {100 * v / total:5.1f} %")
    if a.torch_profile:
        torch_profile(tr, a.torch_profile, a.rows, a.trace)


def alternate(tr, pairs: int, steps: int) -> None:
    """``pairs`` × (``steps`` env steps serial, ``steps`` overlapped) on one trainer: ms per env step and ratio."""
    from hfrl.training.trainer import overlap_blocker

    why = overlap_blocker(tr.cfg, tr.agent, tr.device)
    if why is not None:
        raise SystemExit(f"--alternate: overlap_updates cannot apply to this run: {why}")
    ms = {False: [], True: []}
    for _ in range(pairs):
        for on in (False, True):
            tr.sync()  # nothing of the other mode's update is still running
            tr._overlap = on
            t0 = _now()
            for _ in range(steps):
                tr.env_step()
            ms[on].append((_now() - t0) / steps * 1e3)
    cfg = tr.cfg
    for on in (False, True):
        med = statistics.median(ms[on])
        print(f"overlap_updates={on!s:<5}: ms per env step {' '.join(f'{v:.1f}' for v in ms[on])}; median {med:.1f} "
              f"→ {cfg.total_env_steps / cfg.num_envs * med / 6e4:.1f} min for {cfg.total_env_steps:,} env steps")
    ratios = [s / o for s, o in zip(ms[False], ms[True])]
    print(f"serial / overlapped, pair by pair: {' '.join(f'{r:.2f}' for r in ratios)}; median "
          f"{statistics.median(ratios):.2f}")


def torch_profile(tr, k: int, rows: int, trace=None):
    """``k`` env steps of ``tr`` under torch.profiler; prints the top ``rows`` operators by self time."""
    from torch.profiler import ProfilerActivity, profile

    cuda = tr.device.type == "cuda"
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=acts) as prof:
        for _ in range(k):
            tr.env_step()
        if cuda:
            torch.cuda.synchronize()
    key = "self_cuda_time_total" if cuda else "self_cpu_time_total"
    print(f"\ntorch.profiler, {k} env steps, top {rows} operators by {key}:")
    print(prof.key_averages().table(sort_by=key, row_limit=rows))
    if trace:
        prof.export_chrome_trace(trace)
        print(f"Chrome trace written to {trace}")


if __name__ == "__main__":
    main()
