"""Repository paths: the checkout root, the run store root and the figures folder.

Notebooks run from different working directories (JupyterLab: ``notebooks/``; papermill: wherever it
was started; nbmake in CI: the build folder), so they locate files with :func:`repo_root`, :func:`runs_root`
and :func:`figures_dir` rather than relative paths. A notebook resolves its ``profile`` parameter with
:func:`notebook_profile`, so that a ``smoke`` run's figures never land in the committed ``figures/``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from hfrl.experiments.profiles import resolve_profile

__all__ = ["repo_root", "runs_root", "figures_dir", "notebook_profile", "RUNS_ENV_VAR", "FIGURES_ENV_VAR",
           "SMOKE_FIGURES"]

RUNS_ENV_VAR = "HFRL_RUNS_DIR"
FIGURES_ENV_VAR = "HFRL_FIGURES_DIR"

#: Folder of the run store that receives a smoke run's figures (they are meaningless, and the committed
#: ``figures/`` hold the cpu-profile results).
SMOKE_FIGURES = "smoke-figures"

#: The profile of the notebook running in this process (:func:`notebook_profile`); None outside notebooks.
_notebook_profile: Optional[str] = None


def _is_repo_root(folder: Path) -> bool:
    return (folder / "pyproject.toml").is_file() and (folder / "hfrl" / "__init__.py").is_file()


def repo_root() -> Path:
    """The hfrl checkout: the folder holding ``pyproject.toml`` next to the ``hfrl/`` package.

    Looked up first from where ``hfrl`` is imported from (an editable install, or running inside the
    checkout), then from the current working directory and its parents. Raises FileNotFoundError if
    neither is inside a checkout (e.g. a regular, non-editable install used outside the repository).
    """
    package_parent = Path(__file__).resolve().parents[2]
    cwd = Path.cwd().resolve()
    for folder in (package_parent, cwd, *cwd.parents):
        if _is_repo_root(folder):
            return folder
    raise FileNotFoundError(
        f"cannot find the hfrl repository root (a folder with pyproject.toml and hfrl/__init__.py): "
        f"neither {package_parent} nor {cwd} or its parents qualifies; install hfrl editable "
        f"(pip install -e .) or run from inside the checkout"
    )


def runs_root() -> Path:
    """``$HFRL_RUNS_DIR`` if set (relative paths are taken from the current directory), else ``<repo>/runs``."""
    env = os.environ.get(RUNS_ENV_VAR, "")
    return Path(env).resolve() if env else repo_root() / "runs"


def notebook_profile(profile: str = "auto") -> str:
    """:func:`hfrl.experiments.profiles.resolve_profile` of a notebook's ``profile`` parameter, remembered as the
    profile whose figures :func:`figures_dir` (and so :func:`hfrl.plots.save`) writes from then on."""
    global _notebook_profile
    _notebook_profile = resolve_profile(profile)
    return _notebook_profile


def figures_dir(profile: Optional[str] = None) -> Path:
    """Where figures and tables are saved under stable names, created if missing: ``$HFRL_FIGURES_DIR`` if set
    (the notebook smoke tests point it at their build folder); else for the ``smoke`` profile ``<run store>/``
    :data:`SMOKE_FIGURES`, so a smoke run never overwrites the committed figures; else ``<repo root>/figures``.
    ``profile`` None: the running notebook's (:func:`notebook_profile`), outside a notebook the committed
    folder."""
    override = os.environ.get(FIGURES_ENV_VAR)
    profile = _notebook_profile if profile is None else resolve_profile(profile)
    if override:
        path = Path(override)
    elif profile == "smoke":
        path = runs_root() / SMOKE_FIGURES
    else:
        path = repo_root() / "figures"
    path.mkdir(parents=True, exist_ok=True)
    return path
