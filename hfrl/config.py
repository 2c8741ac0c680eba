"""Run profiles and repository paths.

Every notebook's ``parameters`` cell has ``profile = "auto"``; :func:`resolve_profile` turns that into one
of three sizes of the same computation:

``smoke``
    Tiny sizes that exercise every code path; every notebook finishes in well under a minute on 2 CPU
    cores. Used by CI (``make test`` sets ``HFRL_PROFILE=smoke``). Results are meaningless.
``cpu``
    Real learning at laptop scale: a notebook takes at most about 15–30 minutes on a CPU. The default
    when no GPU is present.
``paper``
    The paper's full protocol (its Table 4: number of environments, steps, seeds...). The default on a
    CUDA machine.

``"auto"`` means: the environment variable ``HFRL_PROFILE`` if it is set (and non-empty), else ``paper``
when ``torch.cuda.is_available()`` and ``cpu`` otherwise. ``HFRL_PROFILE=auto`` is the same as leaving it
unset.

Notebooks run from different working directories (JupyterLab: ``notebooks/``; papermill: wherever it
was started; nbmake in CI: the build folder), so they locate files with :func:`repo_root` and
:func:`figures_dir` rather than relative paths.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PROFILES", "PROFILE_ENV_VAR", "resolve_profile", "repo_root", "figures_dir"]

#: The concrete profiles, smallest first.
PROFILES = ("smoke", "cpu", "paper")

#: Environment variable consulted by ``resolve_profile("auto")``.
PROFILE_ENV_VAR = "HFRL_PROFILE"


def resolve_profile(profile: str = "auto") -> str:
    """Return the concrete profile (``"smoke"``, ``"cpu"`` or ``"paper"``) for ``profile``.

    ``"auto"`` → ``$HFRL_PROFILE`` if set, else ``"paper"`` with CUDA available and ``"cpu"`` without.
    Raises ValueError for any other ``profile`` or an invalid ``HFRL_PROFILE`` value.
    """
    if profile in PROFILES:
        return profile
    if profile != "auto":
        raise ValueError(f"profile must be 'auto' or one of {PROFILES}, got {profile!r}")
    env = os.environ.get(PROFILE_ENV_VAR, "")
    if env not in ("", "auto"):
        if env not in PROFILES:
            raise ValueError(
                f"environment variable {PROFILE_ENV_VAR} must be one of {PROFILES} (or 'auto'/unset), got {env!r}"
            )
        return env
    import torch  # deferred: importing this module should not cost a torch import

    return "paper" if torch.cuda.is_available() else "cpu"


def _is_repo_root(folder: Path) -> bool:
    return (folder / "pyproject.toml").is_file() and (folder / "hfrl" / "__init__.py").is_file()


def repo_root() -> Path:
    """The hfrl checkout: the folder holding ``pyproject.toml`` next to the ``hfrl/`` package.

    Looked up first from where ``hfrl`` is imported from (an editable install, or running inside the
    checkout), then from the current working directory and its parents. Raises FileNotFoundError if
    neither is inside a checkout (e.g. a regular, non-editable install used outside the repository).
    """
    package_parent = Path(__file__).resolve().parent.parent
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
    """``<repo root>/figures``, created if missing; notebooks save their figures here under stable names."""
    path = repo_root() / "figures"
    path.mkdir(exist_ok=True)
    return path
