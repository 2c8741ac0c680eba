"""The notebooks' smoke test: a jupytext notebook converted and run headless under ``pytest --nbmake`` at the
``smoke`` profile, in its own process group with an overall time limit (tests/test_notebooks.py, CI).

nbmake executes a notebook with cwd = the folder of its ``.ipynb`` (the build folder), so notebooks must not rely
on their cwd: they locate files through :func:`hfrl.experiments.paths.repo_root` / ``figures_dir``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import nbformat

from hfrl.experiments.paths import repo_root
from hfrl.experiments.profiles import PROFILES
from hfrl.nbio import read_text_notebook

__all__ = ["SmokeRun", "execute_notebook_smoke"]


@dataclass
class SmokeRun:
    """Result of :func:`execute_notebook_smoke`."""

    notebook: Path
    ipynb: Path
    returncode: int | None  # None when killed on timeout
    output: str
    timed_out: bool = False

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.timed_out


def execute_notebook_smoke(
    path,
    build_dir,
    *,
    timeout: float = 300,
    profile: str = "smoke",
    cwd=None,
) -> SmokeRun:
    """Convert the text notebook ``path`` to ``build_dir/<stem>.ipynb`` and run it with ``pytest --nbmake``.

    The subprocess gets ``HFRL_PROFILE=profile`` and runs with cwd = ``cwd`` (default: the repo root).
    ``timeout`` bounds the whole run (pytest + kernel start + every cell; nbmake's per-cell limit is set
    slightly lower); on expiry the process group is killed and the run reported as failed. A failing cell makes
    nbmake's pytest exit non-zero, i.e. ``SmokeRun.ok`` is False; the pytest output is in ``.output``.
    """
    path = Path(path)
    build_dir = Path(build_dir)
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    if "_build" in build_dir.resolve().parts:
        raise ValueError(f"build_dir must not contain a folder named '_build' (nbmake skips it), got {build_dir}")
    if not timeout > 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")

    nb = read_text_notebook(path)
    build_dir.mkdir(parents=True, exist_ok=True)
    ipynb = build_dir / f"{path.stem}.ipynb"
    nbformat.write(nb, str(ipynb))

    env = dict(os.environ, HFRL_PROFILE=profile)
    # Smoke runs must not overwrite the committed figures/ nor reuse a researcher's runs/.
    env.setdefault("HFRL_FIGURES_DIR", str(Path(build_dir).resolve() / "figures"))
    env.setdefault("HFRL_RUNS_DIR", str(Path(build_dir).resolve() / "runs"))
    # One torch thread in the kernel: smoke notebooks step one or a few tiny envs, where a second intra-op
    # thread only contends (notebook 03's action-value check: 15.9 s → 3.6 s beside two trainings on 2 cores).
    env.setdefault("OMP_NUM_THREADS", "1")
    # nbmake's per-cell limit sits a little below the overall one, so a hanging cell is usually reported
    # by nbmake (with the cell) before the process-group kill below has to step in.
    cell_timeout = max(1, int(timeout - min(30.0, timeout / 4)))
    cmd = [
        sys.executable, "-m", "pytest", "--nbmake", f"--nbmake-timeout={cell_timeout}",
        "-q", "-p", "no:cacheprovider", str(ipynb),
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd,
        cwd=str(cwd if cwd is not None else repo_root()),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # own process group, so a timeout also ends the kernel it started
    )
    try:
        output, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        if hasattr(os, "killpg"):
            os.killpg(proc.pid, signal.SIGKILL)
        else:  # pragma: no cover - non-POSIX
            proc.kill()
        output, _ = proc.communicate()
        return SmokeRun(path, ipynb, None, f"{output}\n[timed out after {timeout} s]", timed_out=True)
    return SmokeRun(path, ipynb, proc.returncode, output)
