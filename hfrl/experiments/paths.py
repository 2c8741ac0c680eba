"""Repository paths: the checkout root and the figures folder.

Notebooks run from different working directories (JupyterLab: ``notebooks/``; papermill: wherever it
was started; nbmake in CI: the build folder), so they locate files with :func:`repo_root` and
:func:`figures_dir` rather than relative paths.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["repo_root", "figures_dir"]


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


def figures_dir() -> Path:
    """``<repo root>/figures`` (or ``$HFRL_FIGURES_DIR``), created if missing; notebooks save their figures here
    under stable names. The notebook smoke tests point HFRL_FIGURES_DIR at the build folder so that CI and
    ``make test`` never overwrite the committed figures."""
    override = os.environ.get("HFRL_FIGURES_DIR")
    path = Path(override) if override else repo_root() / "figures"
    path.mkdir(parents=True, exist_ok=True)
    return path
