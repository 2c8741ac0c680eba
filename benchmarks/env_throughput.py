"""Env throughput (paper §2.1): control steps/s (4 ETDRK4 solver steps each, float32, 3/2 de-aliasing).

Prints hfrl's batched env for B = 1, 64, 1024, 16384 on the chosen device and, measured in the same run,
a plain per-environment numpy loop (complex rFFT ETDRK4, one env at a time) as the ratio baseline; with
``--peers`` also exponax (jax.vmap) and controlgym (one numpy env) where installed, with hfrl's bare solver
(no env bookkeeping) beside exponax as the like-for-like row. exponax is not a dependency: for the row in
docs/performance.md it was installed aside, ``pip install --target /tmp/exg exponax`` and ``PYTHONPATH=/tmp/exg``.

    .venv/bin/python benchmarks/env_throughput.py [--device cpu|cuda] [--sizes 1 64 1024 16384] [--compile] [--peers]
        [--backends matmul split]

With ``--peers`` every size prints, per solver back-end (``matmul``, the default and the committed runs' bits;
``split``, the opt-in radix-2 split of the padded transforms, half the GEMM work, last-bit changes), the env and the
bare solver with env / bare and, where exponax is installed, env / exponax and bare / exponax.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from hfrl.physics.env import MU_TRAIN, measure_throughput, periodic_gaussian_actuators


def numpy_loop_throughput(n_envs: int = 8, n_ctrl: int = 50, N: int = 64, L: float = 22.0, h: float = 0.05) -> float:
    """Baseline: the textbook Kassam–Trefethen ETDRK4 in numpy, stepping envs one after another."""
    x = L * np.arange(N) / N
    k = 2 * np.pi * np.fft.rfftfreq(N, d=L / N)
    Lk = k**2 - k**4
    E, E2 = np.exp(h * Lk), np.exp(h * Lk / 2)
    r = np.exp(1j * np.pi * (np.arange(1, 33) - 0.5) / 16)
    LR = h * Lk[:, None] + r[None, :]
    Q = h * np.real(np.mean((np.exp(LR / 2) - 1) / LR, axis=1))
    f1 = h * np.real(np.mean((-4 - LR + np.exp(LR) * (4 - 3 * LR + LR**2)) / LR**3, axis=1))
    f2 = h * np.real(np.mean((2 + LR + np.exp(LR) * (-2 + LR)) / LR**3, axis=1))
    f3 = h * np.real(np.mean((-4 - 3 * LR - LR**2 + np.exp(LR) * (4 - LR)) / LR**3, axis=1))
    g = -0.5j * k
    g[-1] = 0
    M = 3 * N // 2
    G = periodic_gaussian_actuators(torch.tensor(x), L).numpy()

    def nl(v):
        vp = np.zeros(M // 2 + 1, complex)
        vp[: N // 2 + 1] = v
        u = np.fft.irfft(vp, n=M) * (M / N)
        return g * np.fft.rfft(u * u)[: N // 2 + 1] * (N / M)

    rng = np.random.default_rng(0)
    states = [np.fft.rfft(np.sin(2 * np.pi * x / L + rng.random())) for _ in range(n_envs)]
    t = time.perf_counter()
    for _ in range(n_ctrl):
        for i in range(n_envs):
            u = rng.uniform(-1, 1, 8)
            fh = np.fft.rfft(MU_TRAIN[i % 19] * np.cos(4 * np.pi * x / L) + u @ G)
            v = states[i]
            for _ in range(4):
                Nv = nl(v) + fh
                a = E2 * v + Q * Nv
                Na = nl(a) + fh
                b = E2 * v + Q * Na
                Nb = nl(b) + fh
                c = E2 * a + Q * (2 * Nb - Nv)
                Nc = nl(c) + fh
                v = E * v + Nv * f1 + 2 * (Na + Nb) * f2 + Nc * f3
                v[0] = 0
            u_phys = np.fft.irfft(v, n=N)
            _ = -(L / N) * (u_phys @ u_phys)
            states[i] = v
    return n_envs * n_ctrl / (time.perf_counter() - t)


def solver_throughput(B: int, n_ctrl: int = 20, device="cpu", **ks_kwargs):
    """hfrl's bare solver on exponax's terms: ``KuramotoSivashinsky.step_spectral``, unforced, 4 steps of
    dt = 0.05 per control step, no env bookkeeping (no actuators, reward, resets or shadow states) — the
    like-for-like row beside the exponax peer."""
    from hfrl.physics.ks import KuramotoSivashinsky, random_spectral

    ks = KuramotoSivashinsky(22.0, 64, 0.05, device=device, **ks_kwargs)
    v = random_spectral(ks, B, generator=torch.Generator(device=ks.device).manual_seed(0))
    sync = torch.cuda.synchronize if ks.device.type == "cuda" else (lambda: None)
    v = ks.step_spectral(v, n_steps=4)
    sync()
    t = time.perf_counter()
    for _ in range(n_ctrl):
        v = ks.step_spectral(v, n_steps=4)
    sync()
    assert bool(torch.isfinite(v).all())
    return B * n_ctrl / (time.perf_counter() - t)


def exponax_throughput(B: int, n_ctrl: int = 20):
    """Peer (optional): exponax's KuramotoSivashinskyConservative (ETDRK4, its default 2/3 de-aliasing),
    L = 22, N = 64, dt = 0.05, jax.vmap over the batch, 4 steps per control step; unforced and without the
    env bookkeeping, so it is an upper bound for an exponax-based env. None if exponax/jax are not installed."""
    try:
        import exponax as ex
        import jax
        import jax.numpy as jnp
    except ImportError:
        return None
    ks = ex.stepper.KuramotoSivashinskyConservative(1, 22.0, 64, 0.05)

    @jax.jit
    def ctrl_step(u):
        for _ in range(4):
            u = jax.vmap(ks)(u)
        return u

    u = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (B, 1, 64))
    u = ctrl_step(u).block_until_ready()
    t = time.perf_counter()
    for _ in range(n_ctrl):
        u = ctrl_step(u)
    u.block_until_ready()
    assert bool(jnp.isfinite(u).all())
    return B * n_ctrl / (time.perf_counter() - t)


def controlgym_throughput(n_ctrl: int = 200):
    """Peer (optional): controlgym's ``kuramoto_sivashinsky`` env configured to L = 22, N = 64, integration
    time 0.05, sample (control) time 0.2, 8 actuators, full-state noiseless observation — one env, numpy,
    stepped with zero actions. controlgym has no batched env, so its rate is per env whatever B is. None if
    controlgym is not installed (``pip install --no-deps controlgym==1.0.0 gymnasium==0.29.1 cloudpickle
    farama-notifications`` avoids its numpy<2 pin; it ran with numpy 2.4 here)."""
    try:
        import controlgym
    except ImportError:
        return None
    env = controlgym.make("kuramoto_sivashinsky", domain_length=22.0, n_state=64, integration_time=0.05,
                          sample_time=0.2, n_observation=64, n_action=8, sensor_noise_cov=0.0, n_steps=n_ctrl + 1)
    env.reset(seed=0)
    a = np.zeros(8, dtype=np.float32)
    env.step(a)
    t = time.perf_counter()
    for _ in range(n_ctrl):
        obs = env.step(a)[0]
    assert np.isfinite(obs).all()
    return n_ctrl / (time.perf_counter() - t)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 16384], help="batch sizes B")
    p.add_argument("--steps", type=int, default=40, help="control steps timed per size")
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd solver")
    p.add_argument("--peers", action="store_true",
                   help="also time exponax and controlgym (each if installed) in the same run")
    p.add_argument("--backends", nargs="+", default=["matmul", "split"],
                   help="solver back-ends timed with --peers (matmul: the default; split: opt-in, last-bit changes)")
    a = p.parse_args()
    name = (torch.cuda.get_device_name(a.device) if a.device.startswith("cuda")
            else platform.processor() or platform.machine())
    print(f"device: {a.device} ({name}); torch {torch.__version__}; threads {torch.get_num_threads()}")
    base = numpy_loop_throughput()
    print(f"numpy per-env loop (baseline): {base:,.0f} control-steps/s")
    for B in a.sizes:
        steps = a.steps if B <= 4096 else max(5, a.steps // 4)
        r = measure_throughput(B, steps, a.device)
        print(f"hfrl KSControlEnv B={B:>6}: {r:>12,.0f} control-steps/s   ({r / base:,.1f}x baseline)")
        if a.compile:
            rc = measure_throughput(B, steps, a.device, compile=True)
            print(f"  with torch.compile'd solver:  {rc:>12,.0f} control-steps/s   ({rc / r:.2f}x eager)")
        if a.peers:
            rx = exponax_throughput(B)
            print(f"  peer exponax (vmap, 2/3 rule): " + ("not installed" if rx is None else
                  f"{rx:>12,.0f} control-steps/s"))
            for be in a.backends:
                re_ = r if be == "matmul" else measure_throughput(B, steps, a.device, backend=be)
                rs = solver_throughput(B, device=a.device, backend=be)
                if be == "matmul":
                    print(f"  hfrl bare solver (no env):     {rs:>12,.0f} control-steps/s")
                vs = "" if rx is None else f"   env / exponax {re_ / rx:.2f}, bare / exponax {rs / rx:.2f}"
                print(f"  backend {be:>6}: env {re_:>10,.0f}, bare solver (no env) {rs:>10,.0f} control-steps/s; "
                      f"env / bare {re_ / rs:.2f}{vs}")
    if a.peers:
        rc = controlgym_throughput()
        if rc is None:
            print("peer controlgym: not installed")
        else:
            print(f"peer controlgym (one numpy env, no batching): {rc:,.0f} control-steps/s; hfrl at the largest "
                  f"B above is {r / rc:,.0f}x that")


if __name__ == "__main__":
    main()
