"""The benchmark scripts run as README says, with tiny sizes: each is started as a subprocess
and must exit 0 and print its figures (finite, positive rates). Timings themselves are never asserted —
speed is measured by running the scripts, not by tests."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def run_script(*args: str, timeout: float = 240) -> str:
    out = _run(*args, timeout=timeout)
    assert out.returncode == 0, f"{args} exited {out.returncode}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


def _rate(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"no match for {pattern!r} in:\n{text}"
    v = float(m.group(1).replace(",", ""))
    assert math.isfinite(v) and v > 0, v
    return v


def test_env_throughput_prints_rates_and_ratio():
    out = run_script("benchmarks/env_throughput.py", "--sizes", "1", "8", "--steps", "2", "--peers")
    base = _rate(r"numpy per-env loop \(baseline\): ([\d,]+)", out)
    for B in (1, 8):
        r = _rate(rf"B=\s*{B}: +([\d,]+) control-steps/s", out)
        ratio = _rate(rf"B=\s*{B}: +[\d,]+ control-steps/s +\(([\d,.]+)x baseline\)", out)
        assert abs(ratio - r / base) <= 0.06 + 0.001 * ratio  # the printed ratio is the printed rates' ratio
    assert len(re.findall(r"hfrl bare solver \(no env\): +[\d,]+ control-steps/s", out)) == 2  # --peers: per B
    assert "peer controlgym" in out


def test_full_run_split_and_torch_profile(tmp_path):
    trace = tmp_path / "trace.json"
    out = run_script("benchmarks/full_run.py", "--profile", "smoke", "--steps", "2", "--torch-profile", "1",
                     "--rows", "5", "--trace", str(trace))
    _rate(r"([\d,.]+) env-steps/s", out)
    shares = [float(s) for s in re.findall(r"^\s+[a-z ]+?\s+[\d.]+ s\s+(-?[\d.]+) %$", out, flags=re.M)]
    assert len(shares) >= 5 and abs(sum(shares) - 100.0) < 1.0, shares  # the split adds up to the total
    assert "torch.profiler, 1 env steps" in out and "Self CPU" in out
    assert trace.stat().st_size > 0


def test_full_run_alternate_times_the_serial_and_the_overlapped_update_on_one_trainer():
    out = run_script("benchmarks/full_run.py", "--profile", "smoke", "--steps", "2", "--alternate", "2")
    ms = {on: [float(v) for v in re.search(rf"overlap_updates={on}\s*: ms per env step ([\d. ]+);", out).group(1).split()]
          for on in ("False", "True")}
    ratios = [float(v) for v in re.search(r"pair by pair: ([\d. ]+);", out).group(1).split()]
    assert len(ms["False"]) == len(ms["True"]) == len(ratios) == 2
    assert all(abs(r - s / o) <= 0.01 + 0.01 * r for r, s, o in zip(ratios, ms["False"], ms["True"]))
    refused = _run("benchmarks/full_run.py", "--profile", "smoke", "--encoder", "concat", "--steps", "1",
                   "--alternate", "1", timeout=120)
    assert refused.returncode != 0 and "plain networks" in refused.stderr


def test_full_run_rejects_trace_without_profile():
    out = _run("benchmarks/full_run.py", "--profile", "smoke", "--trace", "x.json", timeout=120)
    assert out.returncode != 0 and "--trace needs --torch-profile" in out.stderr


def test_update_step_cpu_scale():
    out = run_script("benchmarks/update_step.py", "--scale", "cpu", "--steps", "1", "--batch", "512",
                     "--naive-batch", "16", "--threads", "1")
    _rate(r"cpu +grouped +B= +512 .* ([\d.]+) s/step", out)
    grouped16 = _rate(r"cpu +grouped +B= +16 .* ([\d.]+) s/step", out)
    naive16 = _rate(r"cpu +naive +B= +16 .* ([\d.]+) s/step", out)
    _rate(r"lower bound max/sum [\d.]+/([\d.]+) s", out)
    ratio = _rate(r"naive/grouped at B=16: ([\d.]+)x", out)
    assert abs(ratio - naive16 / grouped16) <= 0.06  # the printed ratio is the printed timings' ratio


def test_env_soak_reports_no_nonfinite():
    out = run_script("benchmarks/env_soak.py", "--envs", "8", "--steps", "30", "--device", "cpu")
    counts = [int(c) for c in re.findall(r"non-finite values (\d+)", out)]
    assert len(counts) == 3 and counts == [0, 0, 0], out


def test_critic_fit_prints_a_row_per_student(tmp_path):
    from hfrl.experiments.profiles import make_config
    from hfrl.experiments.runner import train

    run = tmp_path / "teacher"
    train(make_config("smoke", encoder="mlp", final_test=False), run_dir=run, progress=False)
    out = run_script("benchmarks/critic_fit.py", str(run), "--steps", "8", "--steps-data", "12")
    assert "96 samples" in out  # 12 control steps × the smoke profile's 8 envs
    for name in ("plain", "plain_x3", "gen_profile"):
        row = re.search(rf"^\| {name} \| ([^|]+) \| ([\d.]+) \|", out, flags=re.M)
        assert row, f"no row for {name}:\n{out}"
        mse = [float(x) for x in row.group(1).split(" / ")]
        assert len(mse) == 4 and all(math.isfinite(v) and v > 0 for v in mse)
