"""Command line: help texts, smoke training, evaluate, baselines."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args, tmp_path, timeout=300):
    env = dict(os.environ, HFRL_RUNS_DIR=str(tmp_path / "runs"), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "hfrl", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("sub", [[], ["train"], ["evaluate"], ["baselines"], ["compare"]])
def test_help_explains_options(sub, tmp_path):
    r = _run([*sub, "--help"], tmp_path)
    assert r.returncode == 0, r.stderr
    if sub == ["train"]:
        for opt in ("--profile", "--encoder", "--gs", "--seed", "--case", "--set", "--force", "--critic"):
            assert opt in r.stdout
        assert "smoke" in r.stdout and "Table 4" in r.stdout
        from hfrl.experiments.profiles import PROFILES, make_config

        text = " ".join(r.stdout.split())  # argparse wraps the help
        assert all(f"{name} {make_config(name).gs}" in text for name in PROFILES), text  # --gs's default per profile


def test_train_smoke_prints_run_folder_then_reuses_and_evaluates(tmp_path):
    args = ["train", "--profile", "smoke", "--encoder", "kan", "--gs", "1", "--seed", "3", "--case", "1",
            "--set", "agent_kwargs.hidden=8", "--set", "rollout_mu=[]", "--no-progress"]
    r = _run(args, tmp_path)
    assert r.returncode == 0, r.stderr
    run_dir = Path(r.stdout.strip().splitlines()[-1])
    assert run_dir.parent == tmp_path / "runs" and run_dir.name.startswith("kan-tqc_gs1_s3_c1_")
    for f in ("config.json", "metrics.csv", "checkpoint.pt", "test.json"):
        assert (run_dir / f).is_file(), f
    again = _run(args, tmp_path)
    assert again.returncode == 0 and "reused" in again.stderr and again.stdout.strip() == r.stdout.strip()
    ev = _run(["evaluate", str(run_dir)], tmp_path)
    assert ev.returncode == 0, ev.stderr
    assert "test.json" in ev.stdout
    cmp = _run(["compare", "--profile", "smoke"], tmp_path)  # the run against the smoke profile, with LQR
    assert cmp.returncode == 0, cmp.stderr
    row = next(l for l in cmp.stdout.splitlines() if l.startswith("| 1 | kan |"))
    assert "agent_kwargs.hidden=8" in row and "rollout_mu=[]" in row and "| 3 |" in row
    for wide, E in ((["--wide", "3"], 3), (["--wide"], 64)):  # pairs on the wide test, cached in the run folder
        w = _run(["compare", "--profile", "smoke", *wide], tmp_path)
        assert w.returncode == 0, w.stderr
        assert (run_dir / f"wide_test_E{E}_s20252.json").is_file()
        assert f"| {E} |" in next(l for l in w.stdout.splitlines() if l.startswith("| 1 | kan |"))
    ens = _run(["compare", "--profile", "smoke", "--wide", "3", "--ensemble"], tmp_path)
    assert ens.returncode == 0, ens.stderr
    assert "ensemble_mean_gap" in ens.stdout  # one seed: the ensemble columns stay empty
    no_wide = _run(["compare", "--profile", "smoke", "--ensemble"], tmp_path)
    assert no_wide.returncode == 2 and "needs wide_episodes" in no_wide.stderr
    bad = _run(["compare", str(tmp_path)], tmp_path)
    assert bad.returncode == 2 and "not a finished run" in bad.stderr


def test_bad_set_value_is_a_clear_error(tmp_path):
    r = _run(["train", "--profile", "smoke", "--set", "gs=0"], tmp_path)
    assert r.returncode == 2 and "TrainConfig.gs=0" in r.stderr


def test_train_of_a_run_another_process_is_training_is_a_clear_error(tmp_path):
    import socket

    run_dir = tmp_path / "locked"
    run_dir.mkdir()
    (run_dir / ".lock").write_text(f"{socket.gethostname()} {os.getpid()}\n")  # this test's process is alive
    r = _run(["train", "--profile", "smoke", "--run-dir", str(run_dir), "--no-progress"], tmp_path)
    assert r.returncode == 2 and "is being trained by process" in r.stderr and "Traceback" not in r.stderr
    assert sorted(p.name for p in run_dir.iterdir()) == [".lock"]


def test_baselines_table(tmp_path):
    r = _run(["baselines", "--case", "1", "--episodes", "1", "--only", "uncontrolled", "lqr"], tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("policy") and any(l.startswith("lqr") for l in lines)
    unc = [float(x) for x in next(l for l in lines if l.startswith("uncontrolled")).split()[1:]]
    lqr = [float(x) for x in next(l for l in lines if l.startswith("lqr")).split()[1:]]
    assert all(b > a for a, b in zip(unc, lqr))  # LQR beats doing nothing at every test mu


def test_train_with_finetune_trains_its_base_then_reports_the_stage(tmp_path):
    args = ["train", "--profile", "smoke", "--encoder", "concat", "--set", "rollout_mu=[]", "--set", "finetune_iters=3",
            "--set", "finetune_horizon=4", "--set", "finetune_batch=4", "--no-progress"]
    r = _run(args, tmp_path)
    assert r.returncode == 0, r.stderr
    assert "then fine-tuned through the solver: validation return" in r.stderr and "over 3 iterations" in r.stderr
    run_dir = Path(r.stdout.strip().splitlines()[-1])
    assert (run_dir / "finetune.csv").is_file() and (run_dir / "test.json").is_file()
    assert len(list((tmp_path / "runs").iterdir())) == 2  # the fine-tuned run and its base
    ev = _run(["evaluate", str(run_dir)], tmp_path)
    assert ev.returncode == 0, ev.stderr


def test_bad_input_is_one_line_and_exit_code_2_for_the_process(tmp_path):
    for args in (["train", "--profile", "smoke", "--set", "env_kwargs=notjson"], ["evaluate", str(tmp_path / "gone")]):
        r = _run(args, tmp_path)
        assert r.returncode == 2 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "runs").exists()
