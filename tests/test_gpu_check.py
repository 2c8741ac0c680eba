"""benchmarks/gpu_check.py: its ``--smoke`` run goes through every section on CPU and writes finite rows to
``--out`` only; its rows land under the "GPU check" heading; bad arguments get one line; and it, with the core
it uses, runs on an interpreter that has only torch, numpy and their own requirements (a bare GPU machine)."""

from __future__ import annotations

import ast
import importlib.util
import math
import os
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"
HEADER = "| date | commit | device | torch | figure | value |"
CORE = ("hfrl.physics", "hfrl.agents", "hfrl.training", "hfrl.training.trainer", "hfrl.experiments.profiles",
        "hfrl.experiments.evaluation")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@pytest.fixture(scope="module")
def bare_site(tmp_path_factory) -> Path:
    """A site folder with only torch, numpy and what their metadata requires (no extras), linked from this
    interpreter's site-packages: run with ``python -S -s`` and PYTHONPATH=<it>:<repo>, nothing else imports."""
    site = tmp_path_factory.mktemp("bare_site")
    todo, seen = ["torch", "numpy"], set()
    while todo:
        name = _norm(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:  # a requirement for another platform (e.g. CUDA runtime wheels)
            continue
        todo += [re.match(r"[A-Za-z0-9_.-]+", r).group() for r in dist.requires or [] if "extra ==" not in r]
        for top in {f.parts[0] for f in dist.files or []} - {"..", "__pycache__"}:
            if not (site / top).exists():
                (site / top).symlink_to(dist.locate_file(top))
    assert (site / "torch").exists() and (site / "numpy").exists()
    return site


def _bare(site: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{ROOT}", "OMP_NUM_THREADS": "1",
           "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-S", "-s", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_the_bare_site_lacks_the_book_packages(bare_site):
    # the fixture is a real restriction: the packages the notebooks need are missing there, torch is present
    out = _bare(bare_site, "-c", "import importlib.util as u; print([m for m in ('tqdm', 'pandas', 'matplotlib', "
                                 "'papermill', 'jupytext', 'submitit', 'scipy', 'pytest') if u.find_spec(m)], "
                                 "u.find_spec('torch') is not None)")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "True"]


def test_core_and_check_import_with_only_torch_and_numpy(bare_site):
    code = ("import sys, importlib; sys.path.insert(0, 'benchmarks'); "
            f"[importlib.import_module(m) for m in {CORE!r} + ('gpu_check',)]; "
            "std = set(sys.stdlib_module_names); "
            "print(sorted({m.split('.')[0] for m in sys.modules} - std))")
    out = _bare(bare_site, "-c", code)
    assert out.returncode == 0, out.stderr[-3000:]
    tops = set(ast.literal_eval(out.stdout.strip().splitlines()[-1]))
    assert {"torch", "numpy", "hfrl", "gpu_check", "update_step"} <= tops
    assert not tops & {"tqdm", "pandas", "matplotlib", "papermill", "jupytext", "submitit", "scipy", "IPython"}


def _cuda_tests_by_ast() -> set[str]:
    """Tests decorated with skipif(not torch.cuda.is_available(), ...), found from the syntax tree."""
    ids = set()
    for f in (ROOT / "tests").glob("test_*.py"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                for d in node.decorator_list:
                    src = ast.unparse(d)
                    if "skipif" in src and "not torch.cuda.is_available()" in src:
                        ids.add(f"tests/{f.name}::{node.name}")
    return ids


def _rows(path: Path) -> list[list[str]]:
    lines = path.read_text(encoding="utf-8").split("\n")
    i = lines.index(HEADER, lines.index("## GPU check")) + 2
    rows = []
    while i < len(lines) and lines[i].startswith("|"):
        rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
        i += 1
    return rows


def test_smoke_runs_every_section_and_writes_finite_rows(bare_site, tmp_path):
    perf = (ROOT / "docs" / "performance.md").read_bytes()
    out_file = tmp_path / "gpu_check.md"
    # under the bare interpreter: the check's children and the core they run need nothing else either
    out = _bare(bare_site, str(SCRIPT), "--smoke", "--out", str(out_file), timeout=300)
    text = out.stdout
    assert out.returncode == 0, f"{text[-4000:]}\n{out.stderr[-3000:]}"
    assert (ROOT / "docs" / "performance.md").read_bytes() == perf  # smoke never writes to docs/

    listed = re.search(r"CUDA-only tests \((\d+)\): (.*)", text)
    ids = set(listed.group(2).split())
    assert ids == _cuda_tests_by_ast() and len(ids) == int(listed.group(1)) >= 3

    rows = _rows(out_file)
    assert rows and all(len(r) == 6 for r in rows)
    assert {r[3] for r in rows} == {torch.__version__} and all(re.fullmatch(r"\d{4}-\d\d-\d\d", r[0]) for r in rows)
    fig = {r[4]: r[5] for r in rows}
    assert fig["tests status"].startswith("listed") and fig["cuda tests listed"] == str(len(ids))
    for section in ("env", "eager uniform", "eager stratified", "compiled default", "cudagraphs", "run"):
        assert fig[f"{section} status"] == "ok", (section, fig.get(f"{section} status"))
    numbers = {k: float(v.replace(",", "")) for k, v in fig.items() if not k.endswith("status")}
    assert all(math.isfinite(v) for v in numbers.values()), numbers
    rates = [k for k in numbers if k.startswith("env control-steps/s B=")]
    assert sorted(rates) == [f"env control-steps/s B={b}" for b in (16, 32, 8)]
    positive = rates + [k for k in numbers if k.startswith("update s (")] + [
        "run env steps/s", "run s per vector step", "run ratio to paper 2351 s"]
    assert len(positive) == 3 + 4 + 3 and all(numbers[k] > 0 for k in positive)
    for name in ("compiled default", "cudagraphs", "eager uniform"):  # ratio rows are the time rows' ratios
        ratio = numbers[f"update speed-up {name} vs eager stratified"]
        assert ratio == pytest.approx(numbers["update s (eager stratified)"] / numbers[f"update s ({name})"], rel=2e-3)
    curve = [k for k in numbers if k.startswith("run eval_mean at ")]
    assert len(curve) >= 2  # a learning curve: an evaluation after calibration and at least one more
    steps = [int(re.search(r"at (\d+) env", k).group(1)) for k in curve]
    assert steps == sorted(steps) and steps[-1] == numbers["run env steps"]
    # the printed figures are the written ones
    for b in (8, 16, 32):
        printed = float(re.search(rf"env control-steps/s B={b}: ([\d,.e+]+)", text).group(1).replace(",", ""))
        assert printed == pytest.approx(numbers[f"env control-steps/s B={b}"], rel=1e-3)
    assert re.search(r"ratio [\d.]+", text) and "every section ran" in text


def _gpu_check_module():
    spec = importlib.util.spec_from_file_location("gpu_check_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    saved = list(sys.path)
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path[:] = saved
    return mod


def test_rows_go_under_the_heading_and_the_rest_of_the_file_stays(tmp_path):
    gc = _gpu_check_module()
    doc = tmp_path / "performance.md"
    doc.write_text("# Performance\n\ntext\n", encoding="utf-8")
    doc.chmod(0o644)
    gc.add_rows(doc, ["| d | c | dev | t | a | 1 |"])
    gc.add_rows(doc, ["| d | c | dev | t | b | 2 |", "| d | c | dev | t | c | 3 |"])
    text = doc.read_text(encoding="utf-8")
    assert text.startswith("# Performance\n\ntext\n\n## GPU check\n") and text.count("## GPU check") == 1
    assert [r[4] for r in _rows(doc)] == ["a", "b", "c"]
    assert (doc.stat().st_mode & 0o777) == 0o644 and [p.name for p in tmp_path.iterdir()] == ["performance.md"]
    # a section after the table stays after it; the merge of one file's rows into another keeps their order
    doc.write_text(text + "\n## Later\n\nmore\n", encoding="utf-8")
    other = tmp_path / "out.md"
    gc.add_rows(other, ["| d | c | dev | t | x | 9 |"])
    gc.add_rows(doc, gc.table_rows(other))
    assert [r[4] for r in _rows(doc)] == ["a", "b", "c", "x"]
    assert doc.read_text(encoding="utf-8").endswith("\n## Later\n\nmore\n")
    # a heading without its table gets one
    bare = tmp_path / "bare.md"
    bare.write_text("## GPU check\n\nnothing yet\n\n## Next\n", encoding="utf-8")
    gc.add_rows(bare, ["| d | c | dev | t | y | 1 |"])
    assert [r[4] for r in _rows(bare)] == ["y"] and bare.read_text(encoding="utf-8").rstrip().endswith("## Next")


@pytest.mark.parametrize("args, message", [
    (["--smoke"], "--smoke writes only to --out FILE"),
    (["--smoke", "--out", "x.md", "--sections", "env,nope"], "--sections must be a comma-separated subset"),
    (["--smoke", "--out", "x.md", "--budget-s", "0"], "--budget-s must be > 0"),
    (["--smoke", "--out", "/nonexistent/dir/x.md"], "--out: folder /nonexistent/dir does not exist"),
    (["--smoke", "--out", "x.md", "--set", "gs"], "--set takes FIELD=VALUE"),
    (["--smoke", "--out", "x.md", "--set", "sampling=sideways"], "--set: "),
    (["--merge", "no_such_file.md"], "--merge: no_such_file.md is not a file"),
    ([], "CUDA is not available"),
])
def test_bad_arguments_get_one_line_and_exit_2(args, message, tmp_path):
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # the last case: as on a machine without CUDA
    out = subprocess.run([sys.executable, str(SCRIPT), *args], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and not list(tmp_path.iterdir())
