"""One prepared GPU check of the paper's headline (§2.4–2.5, §3): 1024 GPU-native envs, three ~30M-parameter
hypernetworks, a 7.5·10⁶-step run (MLP, GS 2) in 39 min 11 s (2351 s) on one H100.

    python -u benchmarks/gpu_check.py                            # CUDA machine, ≤ --budget-s (300 s); rows →
                                                                 # docs/performance.md, heading "GPU check"
    python -u benchmarks/gpu_check.py --out $OUT/gpu_check.md    # the rows to that file instead
    python benchmarks/gpu_check.py --merge gpu_check.md          # a returned file's rows → docs/performance.md
    python benchmarks/gpu_check.py --smoke --out /tmp/g.md       # the same code paths on CPU, toy sizes (< 1 min)

Sections, each in its own subprocess with a time limit, so that a failure, a hang or a broken CUDA context in
one is printed with its reason and the rest still run (exit code 1 if any failed):

1. ``tests``: the tests that skip without CUDA (found by their ``skipif(not torch.cuda.is_available()``), run by
   pytest; ``--smoke`` only lists them;
2. ``env``: :class:`hfrl.physics.env.KSControlEnv` throughput at B = 1024, 16384, 65536 (random actions; warm-up,
   device synchronised around the timed loop: :func:`hfrl.physics.env.measure_throughput`);
3. ``update``: the paper-profile ``Trainer.update`` (MLP, GS 2, batch 32768; ``benchmarks/update_step.py``'s
   :func:`time_trainer_update`): eager with uniform and with stratified sampling, ``compile_agent="default"`` and
   ``"reduce-overhead"`` (CUDA graphs; both need stratified sampling), each against stratified eager;
4. ``run``: a paper-profile MLP GS 2 training for the rest of the budget (at least 60 s), driving
   :class:`hfrl.training.trainer.Trainer` directly with a periodic evaluation every N env steps; its learning
   curve and the extrapolated time to 7.5·10⁶ env steps beside the paper's 2351 s.

It imports only torch, numpy and the standard library (tests/test_gpu_check.py checks it), so nothing but the
checkout must travel to a GPU machine that has torch.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from update_step import time_trainer_update, trainer_update_config  # noqa: E402
from hfrl.experiments import evaluation  # noqa: E402
from hfrl.experiments.profiles import make_config  # noqa: E402
from hfrl.physics.env import measure_throughput  # noqa: E402
from hfrl.training.config import TrainConfig  # noqa: E402
from hfrl.training.trainer import Trainer  # noqa: E402

PAPER_ENV_STEPS = 7_500_000
PAPER_WALL_S = 39 * 60 + 11  # Table 3's MLP GS 2 run on one H100
SECTIONS = ("tests", "env", "update", "run")
#: the update variants: (name, sampling, compile_agent), the first stratified one is the ratios' baseline
UPDATE_VARIANTS = (("eager uniform", "uniform", "none"), ("eager stratified", "stratified", "none"),
                   ("compiled default", "stratified", "default"), ("cudagraphs", "stratified", "reduce-overhead"))
#: share of the budget each child may take at most; the run takes what is left (≥ RUN_MIN_S)
SHARES = {"tests": 0.10, "env": 0.08, "eager uniform": 0.08, "eager stratified": 0.08, "compiled default": 0.25,
          "cudagraphs": 0.25}
RUN_MIN_S = 60.0
HEADING = "## GPU check"
INTRO = ("Written by `benchmarks/gpu_check.py` (environment-notes.md, \"GPU check\"): one row per figure, a failed "
         "section's row says why; rates are per second, times in seconds. Newest rows last.")
HEADER = "| date | commit | device | torch | figure | value |"
RULE = "|---|---|---|---|---|---|"
FIG = "@@"  # a child's machine-readable line: @@{"figure": ..., "value": ...} or @@{"error": ...}


def say(*a):
    print(*a, flush=True)


# ---------------------------------------------------------------------------------------------- the children
def emit(name: str, value, text: str | None = None):
    """Print one figure for a person and for the parent."""
    say(text if text is not None else f"  {name}: {value:,.6g}" if isinstance(value, float) else f"  {name}: {value}")
    say(FIG + json.dumps({"figure": name, "value": value}))


def child_env(smoke: bool):
    sizes, steps, warmup = ((8, 16, 32), 5, 2) if smoke else ((1024, 16384, 65536), 50, 10)
    device = "cpu" if smoke else "cuda"
    for B in sizes:
        r = measure_throughput(B, n_steps=steps, device=device, warmup=warmup)
        emit(f"env control-steps/s B={B}", r)


def child_update(smoke: bool, variant: str):
    _, sampling, mode = next(v for v in UPDATE_VARIANTS if v[0] == variant)
    if smoke:  # the "eager" backend: the same torch.compile calls and fullgraph tracing, no code generation
        extra = dict(compile_backend="eager") if mode != "none" else {}
        cfg = trainer_update_config("smoke", 32, "cpu", 8, sampling, mode, **extra)
        steps, warmup = 2, 1
    else:
        cfg = trainer_update_config("paper", 32768, "cuda", 1024, sampling, mode)
        steps, warmup = 10, (1 if mode == "none" else 3)  # CUDA graphs record on a later call than the compile
    t, _ = time_trainer_update(cfg, steps, warmup_pairs=warmup)
    say(f"  {variant}: batch {cfg.batch_size}, {t['params']:,} parameters, {t['updates']} updates timed after "
        f"{t['warmup_s']:.1f} s of warm-up")
    emit(f"update build+fill+compile s ({variant})", t["fill_s"])
    emit(f"update s ({variant})", t["s_per_step"])
    emit(f"update peak GB ({variant})", t["peak_mem_gb"])


def run_config(smoke: bool, sets: list[str]) -> TrainConfig:
    """The run section's config: the profile's MLP GS 2, then the ``--set FIELD=VALUE`` overrides."""
    kw = dict(encoder="mlp", gs=2, device="cpu" if smoke else "cuda")
    kw.update(s.split("=", 1) for s in sets)
    return make_config("smoke" if smoke else "paper", **kw)


def child_run(smoke: bool, budget_s: float, sets: list[str]):
    """A paper-profile MLP GS 2 training for ``budget_s`` seconds: calibrate the step time after the first
    updates, evaluate once, then evaluate every N vector steps so that about five more evaluations fit."""
    t_start = time.perf_counter()
    deadline = t_start + budget_s
    cfg = run_config(smoke, sets)
    tr = Trainer(cfg)
    sync = torch.cuda.synchronize if tr.device.type == "cuda" else (lambda: None)
    say(f"  run: {cfg.num_envs} envs, batch {cfg.batch_size}, GS {cfg.gs}, sampling {cfg.sampling}, "
        f"compile {cfg.compile_agent}, built in {time.perf_counter() - t_start:.1f} s")
    train_s = eval_s = 0.0
    n_evals = 0

    def steps(n):
        nonlocal train_s
        t0 = time.perf_counter()
        for _ in range(n):
            if tr.step >= cfg.vector_steps:
                break
            tr.env_step()
        sync()
        dt = time.perf_counter() - t0
        train_s += dt
        tr.wall_s = train_s
        return dt

    def evaluate():
        nonlocal eval_s, n_evals
        t0 = time.perf_counter()
        tr.sync()  # as hfrl.experiments.runner does: no second-thread work in flight while evaluating
        res = evaluation.periodic_eval(tr.policy_for(), cfg.case, n_episodes=cfg.eval_episodes, device=tr.device,
                                       episode_steps=cfg.episode_steps, env_kwargs=tr.env_kwargs, mu_grid=cfg.mu_grid)
        row = tr.eval_row(res)
        eval_s += time.perf_counter() - t0
        n_evals += 1
        emit(f"run eval_mean at {row['env_steps']} env steps", row["eval_mean"],
             f"  env steps {row['env_steps']:>10,}  eval mean {row['eval_mean']:+.4f}  train s {train_s:7.1f}")
        return time.perf_counter() - t0

    steps(cfg.learning_starts_steps)  # random phase up to the first updates
    k = 3
    s_step = steps(k) / k  # the first updates: calibration
    t_eval = evaluate()
    n_target = 5
    left = deadline - time.perf_counter()
    every = max(1, int((left - n_target * t_eval) / max(n_target * s_step, 1e-9)))
    say(f"  calibration: {s_step:.4f} s per vector step, {t_eval:.2f} s per evaluation; evaluating every "
        f"{every} vector steps ({every * cfg.num_envs:,} env steps)")
    steady_steps, steady_s = 0, 0.0
    while tr.step < cfg.vector_steps:
        left = deadline - time.perf_counter()
        n = min(every, int((left - t_eval) / max(s_step, 1e-9)))
        if n < 1:
            break
        s0 = tr.step
        dt = steps(n)
        steady_steps += tr.step - s0
        steady_s += dt
        s_step = steady_s / max(steady_steps, 1)
        evaluate()
    per_step = steady_s / steady_steps if steady_steps else s_step
    remaining = max(0, -(-PAPER_ENV_STEPS // cfg.num_envs) - tr.step)
    extrap = train_s + remaining * per_step
    paper_evals = PAPER_ENV_STEPS // TrainConfig().eval_every  # Table 4's cadence
    extrap_evals = extrap + paper_evals * eval_s / n_evals
    emit("run env steps", tr.env_steps)
    emit("run train s", train_s)
    emit("run env steps/s", steady_steps * cfg.num_envs / steady_s if steady_s else tr.env_steps / train_s)
    emit("run s per vector step", per_step)
    emit("run s per evaluation", eval_s / n_evals)
    emit("run extrapolated s to 7.5e6 env steps (training)", extrap)
    emit(f"run extrapolated s to 7.5e6 env steps (+{paper_evals} evals)", extrap_evals)
    emit("run ratio to paper 2351 s", extrap_evals / PAPER_WALL_S,
         f"  extrapolated to {PAPER_ENV_STEPS:,} env steps: {extrap:,.0f} s training, {extrap_evals:,.0f} s with "
         f"{paper_evals} evaluations; paper {PAPER_WALL_S} s (39 min 11 s): ratio {extrap_evals / PAPER_WALL_S:.2f}")


def child_main(args):
    try:
        if args.child == "env":
            child_env(args.smoke)
        elif args.child == "run":
            child_run(args.smoke, args.limit_s, args.set)
        else:
            child_update(args.smoke, args.child)
    except BaseException as e:  # the parent prints the reason; the traceback goes to the log
        traceback.print_exc()
        say(FIG + json.dumps({"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:300]}))
        sys.exit(1)


# ---------------------------------------------------------------------------------------------- the parent
def python() -> list[str]:
    """This interpreter with its site flags (-S, -s), so that the children see the packages the parent sees."""
    return [sys.executable] + [f for on, f in ((sys.flags.no_site, "-S"), (sys.flags.no_user_site, "-s")) if on]


def stream(cmd, limit_s: float, env=None):
    """Run ``cmd``, echo its output line by line, stop it after ``limit_s``: (returncode, lines, timed_out)."""
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                         env=env, start_new_session=True)
    lines = []

    def read():
        for line in p.stdout:
            line = line.rstrip("\n")
            lines.append(line)
            if not line.startswith(FIG):
                say(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        p.wait(timeout=max(1.0, limit_s))
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, 9)  # the child and whatever it started (compile workers, pytest)
        p.wait()
        timed_out = True
    reader.join(timeout=10)
    return p.returncode, lines, timed_out


def cuda_tests() -> list[str]:
    """Node ids of the tests that skip without CUDA."""
    ids = []
    for f in sorted((ROOT / "tests").glob("test_*.py")):
        marked = False
        for line in f.read_text(encoding="utf-8").split("\n"):
            if re.match(r"\s*@pytest\.mark\.skipif\(\s*not torch\.cuda\.is_available\(\)", line):
                marked = True
            m = re.match(r"def (test_\w+)", line)
            if m and marked:
                ids.append(f"tests/{f.name}::{m.group(1)}")
                marked = False
    return ids


class Check:
    def __init__(self, args):
        self.args, self.figures, self.failed = args, [], []
        self.t0 = time.perf_counter()
        self.deadline = self.t0 + args.budget_s

    def left(self):
        return self.deadline - time.perf_counter()

    def fail(self, section, reason):
        say(f"  {section}: FAILED ({reason})")
        self.failed.append(section)
        self.figures.append((f"{section} status", f"failed: {reason}"))

    def child(self, section, limit_s, *extra):
        cmd = [*python(), "-u", __file__, "--child", section, "--limit-s", f"{limit_s:.1f}", *extra]
        cmd += ["--smoke"] if self.args.smoke else []
        t0 = time.perf_counter()
        rc, lines, timed_out = stream(cmd, limit_s + (5 if section != "run" else 30))
        records = [json.loads(s[len(FIG):]) for s in lines if s.startswith(FIG)]
        figs = [(r["figure"], r["value"]) for r in records if "figure" in r]
        bad = [v for _, v in figs if isinstance(v, float) and not math.isfinite(v)]
        errors = [r["error"] for r in records if "error" in r]
        self.figures += figs
        if timed_out:
            self.fail(section, f"timed out after {limit_s:.0f} s")
        elif rc != 0:
            self.fail(section, errors[0] if errors else f"exit code {rc}: {lines[-1] if lines else 'no output'}")
        elif bad:
            self.fail(section, f"{len(bad)} non-finite figure(s)")
        else:
            self.figures.append((f"{section} status", "ok"))
        say(f"  [{section}: {time.perf_counter() - t0:.1f} s]")
        return dict(figs)

    def limit(self, name):
        """The share of the budget ``name`` may take, never eating into the run's minimum."""
        return max(1.0, min(SHARES[name] * self.args.budget_s, self.left() - RUN_MIN_S))

    def tests(self):
        ids = cuda_tests()
        say(f"CUDA-only tests ({len(ids)}): " + " ".join(ids))
        if self.args.smoke:
            self.figures += [("cuda tests listed", len(ids)), ("tests status", "listed, not run (--smoke)")]
            return
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
        env = {**os.environ, "HFRL_PROFILE": "smoke", "PYTHONPATH": path}
        lim = self.limit("tests")
        rc, lines, timed_out = stream([*python(), "-m", "pytest", "-q", "-p", "no:cacheprovider", *ids], lim, env)
        counts = {k: 0 for k in ("passed", "failed", "skipped", "error")}
        for line in lines[-5:]:
            for n, k in re.findall(r"(\d+) (passed|failed|skipped|error)", line):
                counts[k] = int(n)
        self.figures += [(f"cuda tests {k}", v) for k, v in counts.items()]
        if timed_out:
            self.fail("tests", f"timed out after {lim:.0f} s")
        elif rc != 0 or counts["passed"] != len(ids):
            self.fail("tests", f"pytest exit code {rc}; " + ", ".join(f"{v} {k}" for k, v in counts.items()))
        else:
            self.figures.append(("tests status", "ok"))

    def env(self):
        say("KSControlEnv throughput (random actions, control steps summed over envs):")
        self.child("env", self.limit("env"))

    def update(self):
        say("Trainer.update, paper profile (MLP, GS 2):" if not self.args.smoke else "Trainer.update, smoke profile:")
        got = {}
        for name, _, _ in UPDATE_VARIANTS:
            got.update(self.child(name, self.limit(name)))
        base = got.get("update s (eager stratified)")
        for name, _, _ in UPDATE_VARIANTS:
            t = got.get(f"update s ({name})")
            if base and t and name != "eager stratified":
                self.figures.append((f"update speed-up {name} vs eager stratified", base / t))
                say(f"  {name}: {t:.4f} s per update, {base / t:.2f}x eager stratified ({base:.4f} s)")

    def run(self):
        budget = 5.0 if self.args.smoke else max(RUN_MIN_S, self.left())
        say(f"Training run, paper profile MLP GS 2, {budget:.0f} s:" if not self.args.smoke else
            f"Training run, smoke profile, {budget:.0f} s:")
        self.child("run", budget, *[a for s in self.args.set for a in ("--set", s)])


def git_commit() -> str:
    try:
        h = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                           timeout=10)
        if h.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return h.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:,.0f}"
    return f"{v:,}" if isinstance(v, int) else str(v)


def table_rows(path: Path) -> list[str]:
    """The rows (lines) of the GPU-check table in ``path``."""
    lines = path.read_text(encoding="utf-8").split("\n")
    if HEADING not in lines or HEADER not in lines:
        return []
    i = lines.index(HEADER, lines.index(HEADING)) + 2
    rows = []
    while i < len(lines) and lines[i].startswith("|"):
        rows.append(lines[i])
        i += 1
    return rows


def add_rows(path: Path, rows: list[str]) -> None:
    """Append ``rows`` to the GPU-check table of ``path`` (made with its heading if missing), atomically."""
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    if HEADING not in text.split("\n"):
        text = (text.rstrip("\n") + "\n\n" if text.strip() else "") + f"{HEADING}\n\n{INTRO}\n\n{HEADER}\n{RULE}\n"
    lines = text.split("\n")
    h = lines.index(HEADING)
    nxt = next((j for j in range(h + 1, len(lines)) if lines[j].startswith("## ")), len(lines))
    if HEADER not in lines[h:nxt]:  # a heading without its table: the table at the section's end
        lines[nxt:nxt] = [HEADER, RULE, ""]
    i = lines.index(HEADER, h) + 2
    while i < len(lines) and lines[i].startswith("|"):
        i += 1
    lines[i:i] = rows
    mode = path.stat().st_mode & 0o777 if path.exists() else 0o644  # mkstemp's file is 0600
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, mode)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("\n".join(lines))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget-s", type=float, default=300.0, help="wall-clock budget of the whole check (s)")
    ap.add_argument("--smoke", action="store_true", help="CPU, toy sizes, CUDA tests only listed; needs --out")
    ap.add_argument("--out", type=Path, help="write the rows to this file instead of docs/performance.md")
    ap.add_argument("--merge", type=Path, metavar="FILE",
                    help="append the rows of FILE (an earlier --out) to docs/performance.md and exit")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"a comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="TrainConfig override for the run section, e.g. sampling=stratified (repeatable)")
    ap.add_argument("--commit", default=None, help="the commit to record (default: git rev-parse --short HEAD)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--limit-s", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return args
    if not args.budget_s > 0:
        ap.error(f"--budget-s must be > 0, got {args.budget_s}")
    secs = [s for s in args.sections.split(",") if s]
    if not secs or any(s not in SECTIONS for s in secs):
        ap.error(f"--sections must be a comma-separated subset of {','.join(SECTIONS)}, got {args.sections!r}")
    args.sections = secs
    if args.smoke and args.out is None and args.merge is None:
        ap.error("--smoke writes only to --out FILE (never to docs/performance.md)")
    if args.out is not None and not args.out.resolve().parent.is_dir():
        ap.error(f"--out: folder {args.out.resolve().parent} does not exist")
    if args.merge is not None and not (args.merge.is_file() and table_rows(args.merge)):
        ap.error(f"--merge: {args.merge} is not a file with a '{HEADING}' table of rows")
    bad = [s for s in args.set if "=" not in s]
    if bad:
        ap.error(f"--set takes FIELD=VALUE, got {bad[0]!r}")
    try:
        run_config(args.smoke, args.set)
    except ValueError as e:
        ap.error(f"--set: {e}")
    if not args.smoke and args.merge is None and not torch.cuda.is_available():
        ap.error("CUDA is not available: run on a GPU machine, or pass --smoke (CPU, toy sizes) with --out FILE")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.child:
        return child_main(args)
    if args.merge is not None:
        rows = table_rows(args.merge)
        add_rows(ROOT / "docs" / "performance.md", rows)
        say(f"{len(rows)} rows from {args.merge} appended to docs/performance.md under '{HEADING}'")
        return 0
    device = torch.cuda.get_device_name(0) if not args.smoke else f"cpu ({os.cpu_count()} cores)"
    commit = args.commit or git_commit()
    date = datetime.date.today().isoformat()
    say(f"GPU check {'(smoke) ' if args.smoke else ''}{date} {commit} on {device}, torch {torch.__version__}, "
        f"budget {args.budget_s:.0f} s")
    check = Check(args)
    for section in SECTIONS:
        if section in args.sections:
            t0 = time.perf_counter()
            getattr(check, section)()
            check.figures.append((f"section {section} wall s", time.perf_counter() - t0))
    total = time.perf_counter() - check.t0
    check.figures.append(("check total s", total))
    rows = [f"| {date} | {commit} | {device} | {torch.__version__} | {name} | {fmt(v)} |" for name, v in check.figures]
    path = args.out if args.out is not None else ROOT / "docs" / "performance.md"
    add_rows(path, rows)
    say(f"{len(rows)} rows written to {path}; {total:.0f} s in all; "
        + (f"FAILED: {', '.join(check.failed)}" if check.failed else "every section ran"))
    return 1 if check.failed else 0


if __name__ == "__main__":
    sys.exit(main())
