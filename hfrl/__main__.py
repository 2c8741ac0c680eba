"""Command line of hfrl: ``python -m hfrl train | evaluate | baselines | compare``.

    python -m hfrl train --profile cpu --encoder kan --gs 2 --seed 0 --case 1 [--set field=value ...] [--force]
    python -m hfrl evaluate RUN_DIR
    python -m hfrl baselines --case 1
    python -m hfrl compare [RUN_DIR ...] [--profile cpu] [--wide [E] [--ensemble]]

Bad input (an option, a ``--set`` value, a run folder's files, a device this machine lacks, a folder that cannot be
written) is one line ``error: …`` on stderr and exit code 2, with nothing created in the run store.

``train`` resolves a :class:`hfrl.training.config.TrainConfig` (profile + options), trains it with
:func:`hfrl.experiments.runner.train` (resuming a killed run, reusing a completed one) and prints the run folder.
``evaluate`` re-runs the final test protocol (:func:`hfrl.experiments.evaluation.final_test`) on a run's checkpoint and
rewrites its ``test.json``. ``baselines`` evaluates the classical baselines of :mod:`hfrl.physics.baselines` on the same
protocol and prints a table of per-μ mean returns. ``compare`` groups finished runs by the overrides they were
trained with and compares each variant with LQR on the same test episodes (:func:`hfrl.analysis.compare.compare_runs`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from hfrl.analysis.compare import compare_runs
from hfrl.experiments import evaluation as evaluate
from hfrl.experiments.profiles import PROFILES, make_config
from hfrl.experiments.runner import check_device_here, final_test, load_trained, read_finetune_rows, train
from hfrl.experiments.runs import RunFolderError, RunLockedError, RunStore, atomic_write
from hfrl.physics import baselines
from hfrl.plots import table_markdown


def _error(message) -> int:
    """One line on stderr, exit code 2 (argparse's code for bad usage)."""
    print(f"error: {message}", file=sys.stderr)
    return 2


def _parse_sets(items):
    """``--set`` items as TrainConfig overrides; a malformed one → ValueError naming it."""
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--set expects field=value, got {it!r}")
        k, v = it.split("=", 1)
        k = k.strip()
        if k in ("agent_kwargs", "env_kwargs"):
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                raise ValueError(f"--set {k}= expects a JSON object, e.g. {k}='{{\"hidden\": 64}}', or use "
                                 f"--set {k}.FIELD=VALUE; got {v!r}") from None
            if not isinstance(out[k], dict):
                raise ValueError(f"--set {k}= expects a JSON object, e.g. {k}='{{\"hidden\": 64}}'; got {v!r}")
        elif "." in k and k.split(".", 1)[0] in ("agent_kwargs", "env_kwargs"):
            head, sub = k.split(".", 1)
            try:
                val = json.loads(v)
            except json.JSONDecodeError:
                val = v
            if isinstance(val, list):
                val = tuple(val)
            out.setdefault(head, {})[sub] = val
        else:
            out[k] = v
    return out


def _table(rows, mus):
    head = f"{'policy':<14}" + "".join(f"{m:>9.4f}" for m in mus) + f"{'mean':>9}"
    lines = [head, "-" * len(head)]
    for name, vals, mean in rows:
        lines.append(f"{name:<14}" + "".join(f"{v:>9.3f}" for v in vals) + f"{mean:>9.3f}")
    return "\n".join(lines)


def cmd_train(args) -> int:
    try:  # every check before a run folder exists
        kw = _parse_sets(args.set)
        for name in ("algorithm", "encoder", "critic", "gs", "seed", "case", "device"):
            v = getattr(args, name)
            if v is not None:
                kw[name] = v
        cfg = make_config(args.profile, **kw)
        check_device_here(cfg.device)
    except ValueError as e:
        return _error(e)
    try:
        res = train(cfg, run_dir=args.run_dir, progress=not args.no_progress, force=args.force)
    except (RunLockedError, RunFolderError, OSError) as e:  # trained elsewhere now; an unusable or unwritable folder
        return _error(e)
    if res.cached:
        print("completed run with identical config found; reused (use --force to retrain)", file=sys.stderr)
    if res.metrics:
        m = res.metrics[-1]
        print(f"final periodic eval: mean {m['eval_mean']:.3f} [min {m['eval_min']:.3f}, max {m['eval_max']:.3f}]"
              f" after {m['env_steps']} env steps, {m['wall_s']:.0f} s", file=sys.stderr)
    if cfg.finetune_iters and res.completed:
        rows = read_finetune_rows(res.run_dir)
        print(f"then fine-tuned through the solver: validation return {rows[0]['val_return']:.4f} → "
              f"{rows[-1]['val_return']:.4f} over {rows[-1]['iteration']} iterations, {rows[-1]['wall_s']:.0f} s "
              f"(the test below is the fine-tuned policy's)", file=sys.stderr)
    if res.test and "per_mu_mean" in res.test:
        print(_table([("test", res.test["per_mu_mean"], res.test["mean"])], res.test["test_mu"]), file=sys.stderr)
    print(res.run_dir)
    return 0


def cmd_evaluate(args) -> int:
    store = RunStore(args.run_dir)
    if not store.path.is_dir():
        return _error(f"run folder {args.run_dir} does not exist")
    if not store.config_path.is_file():
        return _error(f"{args.run_dir} is not a run folder (no config.json)")
    if not store.is_complete():
        # test.json marks a run complete (train() would then never resume it): only re-test finished runs
        return _error(f"{args.run_dir} is not a finished run (no test.json); resume it with `python -m hfrl train`")
    if not os.access(store.path, os.W_OK):  # before the test's minutes of work
        return _error(f"cannot write {store.test_path}: the run folder is read-only")
    try:
        old = store.read_test()
        tr = load_trained(args.run_dir, device=args.device)  # refuses a config.json edited after training
    except (ValueError, OSError) as e:  # RunFolderError, a bad --device, an unreadable file
        return _error(e)
    test = final_test(tr)
    if "train_wall_s" in old:
        test["train_wall_s"] = old["train_wall_s"]
    try:
        store.write_test(test)
    except OSError as e:  # a read-only run store
        return _error(e)
    print(_table([(f"{tr.cfg.encoder}/{tr.cfg.critic}", test["per_mu_mean"], test["mean"])], test["test_mu"]))
    print(store.test_path)
    return 0


def cmd_baselines(args) -> int:
    names = args.only or list(baselines.BASELINES)
    rows, results, mus = [], {}, None
    unknown = [name for name in names if name not in baselines.BASELINES]
    if unknown:
        return _error(f"unknown baseline(s) {unknown}; allowed: {sorted(baselines.BASELINES)}")
    try:
        check_device_here(args.device)
    except ValueError as e:
        return _error(e)
    for name in names:
        b = baselines.BASELINES[name]()
        res = evaluate.final_test(b.policy_for, args.case, episodes_per_mu=args.episodes, device=args.device,
                                  dense_mu=None)
        mus = res["test_mu"]
        rows.append((name, res["per_mu_mean"], res["mean"]))
        results[name] = res
    print(_table(rows, mus))
    if args.json:
        try:
            atomic_write(args.json, json.dumps(results, indent=2))
        except OSError as e:
            return _error(e)
    return 0


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive int, got {text!r}")
    return v


def cmd_compare(args) -> int:
    try:
        if args.wide == 0:  # --wide without a number (E itself must be >= 1)
            args.wide = evaluate.WIDE_EPISODES
        table = compare_runs(args.run_dirs or None, profile=args.profile, z=args.z, wide_episodes=args.wide,
                             ensemble=args.ensemble)
    except (ValueError, OSError) as e:  # a bad run folder or option; a read-only run store (its caches)
        return _error(e)
    if table.empty:
        print("no finished runs to compare", file=sys.stderr)
        return 1
    print(table_markdown(table, floatfmt="{:.4f}"))
    if args.csv:
        try:
            atomic_write(args.csv, table.to_csv(index=False))
        except OSError as e:
            return _error(e)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hfrl", description="hyperFastRL reimplementation: train, evaluate, "
                                "baselines (paper Algorithm 1; protocol of §2.5).")
    sub = p.add_subparsers(dest="command", required=True)
    gs_defaults = " / ".join(f"{name} {make_config(name).gs}" for name in PROFILES)
    t = sub.add_parser("train", help="train one configuration (resumes a killed run, reuses a completed one)",
                       description="Train one configuration and print its run folder. Results go to "
                                   "$HFRL_RUNS_DIR (default <repo>/runs)/<encoder>-<critic>_gs<GS>_s<seed>_c<case>_<hash>/.")
    t.add_argument("--profile", default="auto", choices=["auto", "smoke", "cpu", "paper"],
                   help="size preset: smoke (<1 min, mechanics only), cpu (sized for ~15 min a run on 2 cores; 12-31 min "
                        "measured, README), paper (Table 4); "
                        "auto = $HFRL_PROFILE, else paper with CUDA and cpu without (default: auto)")
    t.add_argument("--algorithm", choices=["paper", "extended"], default=None,
                   help="paper: Algorithm 1 with Table 4's choices; extended: the additions that reach LQR at cpu "
                        "scale (default: the profile's, smoke paper / cpu extended / paper paper)")
    t.add_argument("--encoder", choices=["mlp", "fourier", "kan", "concat"], default=None,
                   help="hypernetwork encoder (concat = plain MLPs with mu concatenated; default: mlp)")
    t.add_argument("--critic", choices=["tqc", "td3"], default=None,
                   help="distributional TQC critic or the TD3 twin-critic baseline (default: tqc)")
    t.add_argument("--gs", type=int, default=None, help=f"gradient steps per vectorised env step (default: the profile's, {gs_defaults})")
    t.add_argument("--seed", type=int, default=None, help="random seed of env, networks and sampling (default: 0)")
    t.add_argument("--case", type=int, choices=[1, 2, 3], default=None,
                   help="control case: 1 zero reference, 2 cosine reference, 3 reference with mean (default: 1)")
    t.add_argument("--device", default=None,
                   help="torch device, e.g. cpu, cuda, cuda:1 or auto (default: the profile's, paper auto, else cpu)")
    t.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="override any TrainConfig field (repeatable), e.g. --set batch_size=2048 "
                        "--set total_env_steps=1e6 --set agent_kwargs.hidden=64; values are parsed as JSON "
                        "when possible")
    t.add_argument("--run-dir", default=None, help="explicit run folder instead of the hashed default")
    t.add_argument("--force", action="store_true", help="delete an existing result for this config and retrain")
    t.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="re-run the final test protocol on a run folder's checkpoint",
                       description="Load RUN_DIR/checkpoint.pt, run hfrl.experiments.evaluation.final_test and rewrite test.json.")
    e.add_argument("run_dir", metavar="RUN_DIR", help="a run folder written by `train`")
    e.add_argument("--device", default=None, help="evaluate on this device instead of the run's")
    e.set_defaults(func=cmd_evaluate)

    b = sub.add_parser("baselines", help="evaluate uncontrolled / random / LQR baselines on the test protocol",
                       description="Evaluate the classical baselines of hfrl.physics.baselines with hfrl.experiments.evaluation.final_test "
                                   "(the 9 test mu values, fixed seeds) and print per-mu mean returns.")
    b.add_argument("--case", type=int, choices=[1, 2, 3], default=1, help="control case (default: 1)")
    b.add_argument("--episodes", type=int, default=5, help="episodes per test mu (default: 5)")
    b.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    b.add_argument("--only", nargs="+", metavar="NAME", help="subset of baselines: uncontrolled random lqr")
    b.add_argument("--json", metavar="FILE", help="also write the full results as JSON to FILE")
    b.set_defaults(func=cmd_baselines)

    c = sub.add_parser("compare", help="group finished runs by variant and compare them with LQR",
                       description="Group finished runs (default: every one in the run store) by policy, critic, "
                                   "case, GS and the fields they override in PROFILE, and print per variant the "
                                   "seeds, test means, and at how many test mu it is worse / level / better than "
                                   "LQR on the same test episodes (hfrl.analysis.compare.compare_runs).")
    c.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="finished run folders (default: all in the store)")
    c.add_argument("--profile", default="auto", choices=["auto", "smoke", "cpu", "paper"],
                   help="the profile the overrides are read against (default: auto, as train)")
    c.add_argument("--z", type=float, default=2.0, help="standard errors for worse / better (default: 2)")
    c.add_argument("--wide", nargs="?", type=_positive_int, const=0, default=None, metavar="E",
                   help="pair on the wide test instead of the runs' final test: E fresh initial states per test mu "
                        "(default E: 64, hfrl.experiments.evaluation.WIDE_EPISODES; computed once per run and cached in its "
                        "folder, seconds per run)")
    c.add_argument("--ensemble", action="store_true",
                   help="with --wide: also pair the mean-action ensemble of each variant's seeds with LQR "
                        "(hfrl.analysis.wide.ensemble_wide_test; what the seeds share, without their scatter; cached "
                        "under runs/ensembles/)")
    c.add_argument("--csv", metavar="FILE", help="also write the table as CSV to FILE")
    c.set_defaults(func=cmd_compare)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
