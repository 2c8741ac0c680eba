"""Tests for hfrl.nbio.JupytextHandler: papermill runs jupytext text notebooks given any local path.

The CLI tests run the real ``papermill`` console script of this environment, so they also check that the
one ``papermill.io`` entry point in pyproject.toml is installed and catches relative, absolute and
non-ASCII paths. The lookup tests ask papermill's global handler registry, and a fresh one set up the way
papermill sets up its own, which handler each path form gets.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import entrypoints
import nbformat
import pytest
from papermill.iorw import HttpHandler, LocalHandler, PapermillIO, S3Handler, StreamHandler, papermill_io

from hfrl.nbio import JupytextHandler, claim_local_paths, read_text_notebook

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


@pytest.mark.parametrize("form", ["subdir", "bare", "dot", "absolute", "non-ascii"])
def test_papermill_cli_runs_py_notebook_with_parameter(workdir: Path, form: str):
    if form == "non-ascii":
        (workdir / "sub" / "ü_tiny.py").write_text(NOTEBOOK_PY)
    src = {
        "subdir": "sub/tiny.py",  # like notebooks/01_ks_solver.py from the repo root
        "bare": "tiny.py",  # like 01_ks_solver.py from inside notebooks/
        "dot": "./sub/tiny.py",
        "absolute": str(workdir / "sub" / "tiny.py"),
        "non-ascii": "ü_tiny.py",  # no scheme starts with ü: only papermill's local fallback catches it
    }[form]
    cwd = workdir / "sub" if form in ("bare", "non-ascii") else workdir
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


LOCAL_PATHS = [
    "notebooks/01_ks_solver.py", "01_ks_solver.py", "/abs/x.py", "./x.py", "../x.py", "~/x.py", "x.ipynb",
    "ü/x.py", "local/x.md",
]  # fmt: skip


def test_one_entry_point_is_installed():
    ours = [ep for ep in entrypoints.get_group_all("papermill.io") if ep.module_name == "hfrl.nbio"]
    assert [(ep.name, ep.object_name) for ep in ours] == [("local", "papermill_local_handler")]
    assert ours[0].load() is JupytextHandler


def test_papermill_falls_back_to_the_handler_once():
    local = [handler for scheme, handler in papermill_io._handlers if scheme == "local"]
    assert local[-1] is JupytextHandler  # the fallback of papermill's lookup
    assert sum(isinstance(handler, LocalHandler) for handler in local) == 1  # papermill's own stays, as delegate
    entrypoints.get_single("papermill.io", "local").load()  # papermill loading it again claims nothing more
    assert [handler for scheme, handler in papermill_io._handlers if scheme == "local"] == local


@pytest.mark.parametrize("path", LOCAL_PATHS)
def test_local_paths_are_routed_to_the_handler(path: str):
    assert papermill_io.get_handler(path) is JupytextHandler
    assert isinstance(JupytextHandler._delegate(path), LocalHandler)


def _fresh_papermill_io() -> PapermillIO:
    """A registry set up like papermill's global one, its entry-point step done as hfrl's entry point does."""
    io = PapermillIO()
    io.register("local", LocalHandler())
    io.register("s3://", S3Handler)
    io.register("https://", HttpHandler)
    io.register("-", StreamHandler())
    io.register("local", claim_local_paths(io))  # = io.register(entrypoint.name, entrypoint.load())
    return io


@pytest.mark.parametrize("path", LOCAL_PATHS)
def test_claimed_registry_routes_local_paths_to_the_handler(path: str):
    assert _fresh_papermill_io().get_handler(path) is JupytextHandler


def test_claimed_registry_keeps_remote_schemes_and_claims_once():
    io = _fresh_papermill_io()
    assert io.get_handler("s3://bucket/x.py") is S3Handler
    assert io.get_handler("https://example.org/x.py") is HttpHandler
    assert isinstance(io.get_handler("-"), StreamHandler)
    before = list(io._handlers)
    assert claim_local_paths(io) is JupytextHandler
    assert io._handlers == before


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
