"""Tests for hfrl.nbio.JupytextHandler: papermill runs jupytext text notebooks given any local path.

The CLI tests run the real ``papermill`` console script of this environment, so they also check that the
``papermill.io`` entry points in pyproject.toml are installed and catch relative and absolute paths.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from papermill.iorw import HttpHandler, LocalHandler, S3Handler, StreamHandler, papermill_io

from hfrl.nbio import JupytextHandler, read_text_notebook

PAPERMILL = str(Path(sys.executable).parent / "papermill")

NOTEBOOK_PY = '''\
# %% [markdown]
# A tiny notebook for the papermill handler test.

# %% tags=["parameters"]
x = 1

# %%
print(f"x squared is {x * x}")
'''

NOTEBOOK_MD = """\
# A markdown text notebook

```python tags=["parameters"]
x = 1
```

```python
print(f"x squared is {x * x}")
```
"""


def _run_papermill(cwd: Path, src: str, dst: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PAPERMILL, src, dst, *extra],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _stdout_of(nb: dict) -> str:
    return "".join(
        "".join(out.get("text", ""))
        for cell in nb["cells"]
        if cell["cell_type"] == "code"
        for out in cell.get("outputs", [])
    )


def _tags(nb: dict) -> list[list[str]]:
    return [cell["metadata"].get("tags", []) for cell in nb["cells"]]


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "tiny.py").write_text(NOTEBOOK_PY)
    return tmp_path


@pytest.mark.parametrize("form", ["subdir", "bare", "dot", "absolute"])
def test_papermill_cli_runs_py_notebook_with_parameter(workdir: Path, form: str):
    src = {
        "subdir": "sub/tiny.py",  # like notebooks/01_ks_solver.py from the repo root
        "bare": "tiny.py",  # like 01_ks_solver.py from inside notebooks/
        "dot": "./sub/tiny.py",
        "absolute": str(workdir / "sub" / "tiny.py"),
    }[form]
    cwd = workdir / "sub" if form == "bare" else workdir
    res = _run_papermill(cwd, src, str(workdir / "out.ipynb"), "-p", "x", "3")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "does not end in one of" not in res.stderr  # the extension warning is silenced for .py
    nb = json.loads((workdir / "out.ipynb").read_text())
    assert "x squared is 9" in _stdout_of(nb)  # 3 * 3: the injected value took effect
    tags = _tags(nb)
    # the parameters tag survived the conversion, so papermill injected right after that cell
    assert tags.index(["injected-parameters"]) == tags.index(["parameters"]) + 1


def test_papermill_cli_runs_ipynb_through_own_handler(workdir: Path):
    nb = read_text_notebook(workdir / "sub" / "tiny.py")
    nbformat.write(nb, str(workdir / "tiny.ipynb"))
    res = _run_papermill(workdir, "tiny.ipynb", "out.ipynb", "-p", "x", "4")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "x squared is 16" in _stdout_of(json.loads((workdir / "out.ipynb").read_text()))


def test_papermill_cli_runs_md_notebook(workdir: Path):
    (workdir / "tiny.md").write_text(NOTEBOOK_MD)
    res = _run_papermill(workdir, "tiny.md", "out.ipynb", "-p", "x", "5")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "x squared is 25" in _stdout_of(json.loads((workdir / "out.ipynb").read_text()))


def test_papermill_cli_missing_input_fails(workdir: Path):
    res = _run_papermill(workdir, "sub/missing.py", "out.ipynb")
    assert res.returncode != 0
    assert "missing.py" in res.stderr
    assert not (workdir / "out.ipynb").exists()


@pytest.mark.parametrize(
    "path", ["notebooks/01_ks_solver.py", "01_ks_solver.py", "/abs/x.py", "./x.py", "../x.py", "x.ipynb"]
)
def test_local_paths_are_routed_to_the_handler(path: str):
    assert papermill_io.get_handler(path) is JupytextHandler
    assert isinstance(JupytextHandler._delegate(path), LocalHandler)


def test_other_schemes_are_delegated_to_papermill_handlers():
    assert JupytextHandler._delegate("s3://bucket/x.ipynb") is S3Handler
    assert JupytextHandler._delegate("https://example.org/x.py") is HttpHandler
    assert isinstance(papermill_io.get_handler("-"), StreamHandler)
    # papermill's local_file_io_cwd asks for the "local" handler and calls .cwd(); we forward it
    assert isinstance(JupytextHandler._delegate("local"), LocalHandler)


def test_read_converts_text_and_keeps_parameters_tag(tmp_path: Path):
    src = tmp_path / "tiny.py"
    src.write_text(NOTEBOOK_PY)
    nb = nbformat.reads(JupytextHandler.read(str(src)), as_version=4)
    assert [c.cell_type for c in nb.cells] == ["markdown", "code", "code"]
    assert nb.cells[1].metadata["tags"] == ["parameters"]
    assert nb.cells[1].source == "x = 1"
    assert nb.metadata["kernelspec"]["name"] == "python3"  # default for a header-less Python notebook


def test_read_keeps_an_explicit_kernelspec(tmp_path: Path):
    src = tmp_path / "k.py"
    header = (
        "# ---\n# jupyter:\n#   kernelspec:\n#     display_name: Other\n#     language: python\n"
        "#     name: otherkernel\n# ---\n\n"
    )
    src.write_text(header + NOTEBOOK_PY)
    nb = nbformat.reads(JupytextHandler.read(str(src)), as_version=4)
    assert nb.metadata["kernelspec"]["name"] == "otherkernel"


def test_ipynb_read_and_all_writes_are_passed_through(tmp_path: Path):
    ipynb = tmp_path / "a.ipynb"
    text = nbformat.writes(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("1")]))
    ipynb.write_text(text)
    assert JupytextHandler.read(str(ipynb)) == text  # unchanged bytes, no conversion
    JupytextHandler.write("not converted", str(tmp_path / "out.py"))
    assert (tmp_path / "out.py").read_text() == "not converted"


def test_read_respects_papermill_local_cwd(tmp_path: Path):
    (tmp_path / "tiny.py").write_text(NOTEBOOK_PY)
    old = JupytextHandler.cwd(str(tmp_path))
    try:
        assert os.getcwd() != str(tmp_path)
        nb = nbformat.reads(JupytextHandler.read("tiny.py"), as_version=4)
    finally:
        JupytextHandler.cwd(old)
    assert nb.cells[1].metadata["tags"] == ["parameters"]


def test_read_text_notebook_rejects_other_extensions(tmp_path: Path):
    with pytest.raises(ValueError, match=r"path must end in one of \('.py', '.md'\)"):
        read_text_notebook(tmp_path / "x.ipynb")
