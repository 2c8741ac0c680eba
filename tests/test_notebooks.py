"""CI notebook smoke harness: every ``notebooks/*.py`` must run top to bottom under ``HFRL_PROFILE=smoke``.

Each notebook is converted with jupytext to ``build/nb/<name>.ipynb`` (gitignored; not ``_build/``, which
nbmake skips) and executed by ``python -m pytest --nbmake`` in a subprocess with cwd = repo root and a
300 s limit (see ``hfrl.experiments.notebook_smoke.execute_notebook_smoke``). A failing cell fails the test. The harness itself
is checked on throw-away notebooks in ``tmp_path``: one that passes, one with a broken cell.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import papermill.inspection as inspection
import pytest

from hfrl.experiments.paths import figures_dir, repo_root
from hfrl.experiments.profiles import PROFILES, resolve_profile
from hfrl.experiments.notebook_smoke import execute_notebook_smoke
from hfrl.nbio import read_text_notebook

REPO = repo_root()
BUILD_DIR = REPO / "build" / "nb"
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.py"))
TIMEOUT_S = 300
# Runs cached by an earlier `make test` could hide a regression (the cache key is the config, not the code).
shutil.rmtree(BUILD_DIR / "runs", ignore_errors=True)

_params = [pytest.param(p, id=p.stem) for p in NOTEBOOKS] or [
    pytest.param(None, id="none", marks=pytest.mark.skip(reason="no notebooks/*.py yet"))
]


@pytest.mark.parametrize("notebook", _params)
def test_notebook_runs_under_smoke_profile(notebook: Path):
    run = execute_notebook_smoke(notebook, BUILD_DIR, timeout=TIMEOUT_S)
    assert run.ok, f"{notebook.name} failed under HFRL_PROFILE=smoke:\n{run.output[-8000:]}"


GOOD = '''\
# %% tags=["parameters"]
profile = "auto"

# %%
import os
from pathlib import Path

from hfrl.experiments.paths import figures_dir, repo_root
from hfrl.experiments.profiles import resolve_profile

assert os.environ["HFRL_PROFILE"] == "smoke"
assert resolve_profile(profile) == "smoke"
assert repo_root() == Path({repo!r})
# smoke runs write figures and runs into the build folder, never into the committed figures/ or runs/
assert figures_dir() == Path(os.environ["HFRL_FIGURES_DIR"]) and figures_dir().is_dir()
assert Path({repo!r}) / "figures" != figures_dir()
assert os.environ["HFRL_RUNS_DIR"].startswith(str(Path(os.environ["HFRL_FIGURES_DIR"]).parent))
# one intra-op thread in the kernel (tiny tensors: a second thread only contends)
import torch
assert torch.get_num_threads() == 1, torch.get_num_threads()
print("harness-ok")
'''

BROKEN = '''\
# %%
x = 1

# %%
raise RuntimeError("deliberately broken cell")

# %%
print("never reached")
'''


def test_harness_passes_a_good_notebook(tmp_path: Path):
    src = tmp_path / "good.py"
    src.write_text(GOOD.format(repo=str(REPO)))
    run = execute_notebook_smoke(src, tmp_path / "build", timeout=120)
    assert run.ok, run.output
    assert run.ipynb == tmp_path / "build" / "good.ipynb" and run.ipynb.is_file()
    assert "1 passed" in run.output


def test_harness_fails_on_a_broken_cell(tmp_path: Path):
    src = tmp_path / "broken.py"
    src.write_text(BROKEN)
    run = execute_notebook_smoke(src, tmp_path / "build", timeout=120)
    assert not run.ok
    assert run.returncode == 1 and not run.timed_out
    assert "deliberately broken cell" in run.output
    assert "1 failed" in run.output


def test_harness_rejects_a_build_dir_that_nbmake_would_skip(tmp_path: Path):
    src = tmp_path / "broken.py"
    src.write_text(BROKEN)
    with pytest.raises(ValueError, match="build_dir must not contain a folder named '_build'"):
        execute_notebook_smoke(src, tmp_path / "_build" / "nb")


def test_harness_rejects_unknown_profile(tmp_path: Path):
    with pytest.raises(ValueError, match=r"profile must be one of \('smoke', 'cpu', 'paper'\)"):
        execute_notebook_smoke(tmp_path / "x.py", tmp_path / "build", profile="fast")


# --- hfrl.training.config: what every notebook's parameters cell (profile = "auto") relies on -----------------


@pytest.mark.parametrize("profile", ["smoke", "cpu", "paper"])
def test_explicit_profile_is_returned_as_is(profile: str, monkeypatch):
    monkeypatch.setenv("HFRL_PROFILE", "paper" if profile != "paper" else "smoke")  # env must not win
    assert resolve_profile(profile) == profile


@pytest.mark.parametrize("value", ["smoke", "cpu", "paper"])
def test_auto_uses_environment_variable(value: str, monkeypatch):
    monkeypatch.setenv("HFRL_PROFILE", value)
    assert resolve_profile() == value
    assert resolve_profile("auto") == value


@pytest.mark.parametrize("cuda", [True, False])
def test_auto_without_environment_variable_follows_cuda(cuda: bool, monkeypatch):
    import torch

    monkeypatch.delenv("HFRL_PROFILE", raising=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert resolve_profile("auto") == ("paper" if cuda else "cpu")
    monkeypatch.setenv("HFRL_PROFILE", "")  # empty counts as unset
    assert resolve_profile("auto") == ("paper" if cuda else "cpu")


@pytest.mark.parametrize("bad", ["fast", "Smoke", "", None, 1])
def test_bad_profile_argument_is_rejected(bad):
    with pytest.raises(ValueError, match=r"profile must be 'auto' or one of \('smoke', 'cpu', 'paper'\)"):
        resolve_profile(bad)


def test_bad_environment_variable_is_rejected(monkeypatch):
    monkeypatch.setenv("HFRL_PROFILE", "gpu")
    with pytest.raises(ValueError, match=r"HFRL_PROFILE must be one of \('smoke', 'cpu', 'paper'\).*'gpu'"):
        resolve_profile()


def test_profiles_constant():
    assert PROFILES == ("smoke", "cpu", "paper")


def test_repo_root_and_figures_dir_do_not_depend_on_cwd(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside the checkout: found from hfrl's install location
    monkeypatch.delenv("HFRL_FIGURES_DIR", raising=False)
    root = repo_root()
    assert (root / "pyproject.toml").is_file() and (root / "hfrl" / "training" / "config.py").is_file()
    assert root == Path(__file__).resolve().parent.parent
    assert figures_dir() == root / "figures" and (root / "figures").is_dir()


def test_figures_dir_override(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("HFRL_FIGURES_DIR", str(tmp_path / "figs"))
    assert figures_dir() == tmp_path / "figs" and (tmp_path / "figs").is_dir()


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=lambda p: p.name)
def test_papermill_infers_every_parameter(notebook: Path):
    """papermill's parameter parser skips a line it cannot read (e.g. an ``=`` inside the comment) with only a log
    warning, and ``papermill --help-notebook`` then leaves that parameter out: every assignment of the parameters
    cell must come back from its inference."""
    nb = read_text_notebook(notebook)
    for c in nb.cells:  # as papermill's own loader leaves them
        c.metadata.setdefault("tags", [])
    cell = next(c for c in nb.cells if "parameters" in c.metadata.tags)
    assigned = [t.id for node in ast.parse(cell.source).body if isinstance(node, ast.Assign) for t in node.targets]
    inferred = [p.name for p in inspection._infer_parameters(nb)]
    assert inferred == assigned
