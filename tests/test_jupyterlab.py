"""The book opens in JupyterLab as notebooks: a double click on ``notebooks/NN_*.py`` shows a notebook panel.

``make setup`` copies ``jupyterlab/hfrl.json`` into the venv's ``share/jupyter/lab/settings/overrides.d/``; the
JupyterLab server reads every file there as default settings, so the Document Manager's ``defaultViewers`` maps
the file type ``python`` to jupytext's viewer factory "Jupytext Notebook" (environment-notes.md, "Opening the
book in JupyterLab"). These tests start the venv's own ``jupyter lab`` (this interpreter's) headless on a free
localhost port with a random token and every per-user Jupyter directory in ``tmp_path``, so nothing in the home
directory is read or written, and stop it afterwards. The REST check runs wherever JupyterLab is installed; the
browser check needs a Chromium (``apt-get install chromium``) and is skipped without one.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = "03_arch_comparison.py"
NOTEBOOK_TITLE = "Encoder comparison"  # words from the notebook's first markdown cell
FACTORY = "Jupytext Notebook"  # the viewer factory jupytext's lab extension registers
START_TIMEOUT_S = 90  # JupyterLab takes about 5 s to start on two busy cores
BROWSER_TIMEOUT_S = 90
CHROMIUMS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

needs_lab = pytest.mark.skipif(importlib.util.find_spec("jupyterlab") is None, reason="jupyterlab is not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen, grace_s: float = 20.0) -> None:
    """SIGTERM (the server then shuts its kernels down), then SIGKILL the process group it leads."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(grace_s)


class Lab:
    """A running ``jupyter lab``: its base URL, token and log file."""

    def __init__(self, url: str, token: str, log: Path):
        self.url, self.token, self.log = url, token, log

    def get(self, path: str, method: str = "GET"):
        req = urllib.request.Request(self.url + path, method=method,
                                     headers={"Authorization": f"token {self.token}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            body = r.read()
        return json.loads(body) if body else None

    def log_tail(self, n: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-n:]


@contextlib.contextmanager
def jupyter_lab(root: Path, tmp: Path):
    """``jupyter lab`` of this interpreter's environment serving ``root``; always stopped on exit."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("JUPYTER_PATH", "JUPYTER_CONFIG_PATH", "JUPYTERLAB_DIR", "JUPYTER_TOKEN")}
    # Per-user directories in tmp: the user's own settings neither leak into the check nor get written.
    for var in ("JUPYTER_CONFIG_DIR", "JUPYTER_DATA_DIR", "JUPYTER_RUNTIME_DIR", "JUPYTERLAB_SETTINGS_DIR",
                "JUPYTERLAB_WORKSPACES_DIR", "IPYTHONDIR"):
        env[var] = str(tmp / var.lower())
    token, port = secrets.token_hex(16), _free_port()
    log = tmp / "jupyter-lab.log"
    cmd = [sys.executable, "-m", "jupyterlab", "--no-browser", "--allow-root", "--ip=127.0.0.1", f"--port={port}",
           "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}"]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                cwd=tmp, start_new_session=True)
    lab = Lab(f"http://127.0.0.1:{port}", token, log)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"jupyter lab exited with {proc.returncode}:\n{lab.log_tail()}")
            try:
                lab.get("/api/status")
                break
            except (urllib.error.URLError, OSError):
                if time.monotonic() > deadline:
                    pytest.fail(f"jupyter lab did not answer within {START_TIMEOUT_S} s:\n{lab.log_tail()}")
                time.sleep(0.25)
        yield lab
    finally:
        with contextlib.suppress(Exception):  # kernels a browser opened: shut down explicitly, not left orphaned
            for k in lab.get("/api/kernels"):
                lab.get(f"/api/kernels/{k['id']}", method="DELETE")
        _stop(proc)


@pytest.fixture(scope="module")
def book_lab(tmp_path_factory):
    """JupyterLab started as the README says: ``.venv/bin/jupyter lab notebooks/``."""
    if importlib.util.find_spec("jupyterlab") is None:
        pytest.skip("jupyterlab is not installed")
    with jupyter_lab(REPO / "notebooks", tmp_path_factory.mktemp("lab")) as lab:
        yield lab


@needs_lab
def test_settings_api_reports_jupytext_notebook_as_default_viewer_for_python(book_lab):
    reply = book_lab.get("/lab/api/settings/@jupyterlab/docmanager-extension:plugin")
    viewers = reply["schema"]["properties"]["defaultViewers"]["default"]
    assert viewers == {"python": FACTORY}, (
        f"defaultViewers {viewers!r}: is jupyterlab/hfrl.json installed in "
        f"{sys.prefix}/share/jupyter/lab/settings/overrides.d/ (make setup)?")
    assert reply["settings"] == {}, "the user's own settings would hide the defaults; they must not be read here"


@needs_lab
def test_the_contents_api_serves_the_book_as_notebooks(book_lab):
    # jupytext's contents manager is what lets the notebook viewer read a .py file at all.
    listing = book_lab.get("/api/contents/")
    kinds = {item["name"]: item["type"] for item in listing["content"]}
    assert kinds, "the notebooks folder is empty"
    assert set(kinds.values()) == {"notebook"}, kinds


@needs_lab
def test_jupytext_lab_extension_still_registers_the_factory_the_setting_names():
    # A renamed factory would make the setting silently fall back to the text editor.
    from jupyter_core.paths import jupyter_path

    sources = [p for d in jupyter_path("labextensions")
               for p in glob.glob(os.path.join(d, "jupyterlab-jupytext", "static", "*.js"))]
    assert sources, "jupytext's lab extension is not installed"
    assert any(f'"{FACTORY}"' in Path(p).read_text(errors="replace") for p in sources)


def test_package_modules_opened_as_notebooks_are_saved_back_unchanged():
    # The setting is per file type, so a JupyterLab started at the repo root opens hfrl/*.py as notebooks too
    # (and autosaves them). jupytext keeps a script without a header header-less; check every module survives.
    jupytext = pytest.importorskip("jupytext")
    modules = [p for p in REPO.rglob("*.py")
               if not p.relative_to(REPO).parts[0].startswith((".", "notebooks", "build"))]
    assert len(modules) > 20, modules
    changed = [str(p.relative_to(REPO)) for p in modules
               if jupytext.writes(jupytext.reads(text := p.read_text(), fmt="py"), fmt="py") != text]
    assert not changed, f"a read/write round trip through jupytext changes {changed}"


# --- a real browser, driven over the Chrome DevTools protocol (websocket-client comes with jupyter_server) ---


def _chromium() -> str | None:
    return next(filter(None, map(shutil.which, CHROMIUMS)), None)


class DevTools:
    """The smallest Chrome DevTools protocol client: one page, request/response by id."""

    def __init__(self, ws):
        self.ws, self.next_id = ws, 0

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")


@contextlib.contextmanager
def headless_page(binary: str, tmp: Path):
    """A headless Chromium with one blank page; always stopped on exit."""
    import websocket  # a dependency of jupyter_server, so present wherever jupyter lab is

    profile = tmp / "chromium-profile"
    cmd = [binary, "--headless=new", "--disable-gpu", "--no-first-run", "--no-default-browser-check",
           "--disable-extensions", "--remote-debugging-port=0", f"--user-data-dir={profile}", "about:blank"]
    if os.geteuid() == 0:
        cmd.insert(1, "--no-sandbox")  # Chromium refuses to run as root with its sandbox
    with open(tmp / "chromium.log", "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    ws = None
    try:
        port_file, deadline = profile / "DevToolsActivePort", time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().strip()):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"{binary} did not start:\n{(tmp / 'chromium.log').read_text(errors='replace')[-3000:]}")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        # no Origin header: Chromium refuses DevTools connections from origins it was not told to allow
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=30, suppress_origin=True)
        yield DevTools(ws)
    finally:
        if ws is not None:
            ws.close()
        _stop(proc, grace_s=10)


# What the main area shows: a notebook panel (with its cells and text) or a text editor.
_PROBE = """(() => {
  const nb = document.querySelector('.jp-MainAreaWidget.jp-NotebookPanel');
  return {notebook: !!nb, editor: !!document.querySelector('.jp-MainAreaWidget .jp-FileEditor'),
          cells: nb ? nb.querySelectorAll('.jp-Cell').length : 0, text: nb ? nb.innerText.slice(0, 2000) : ''};
})()"""


@needs_lab
@pytest.mark.skipif(_chromium() is None, reason=f"no headless browser installed ({', '.join(CHROMIUMS)})")
def test_a_browser_opening_the_notebook_url_gets_a_notebook_panel(book_lab, tmp_path):
    # /lab/tree/<path> opens the file with its default viewer, as a double click in the file browser does.
    with headless_page(_chromium(), tmp_path) as page:
        page.call("Page.navigate", url=f"{book_lab.url}/lab/tree/{NOTEBOOK}?token={book_lab.token}")
        deadline, seen = time.monotonic() + BROWSER_TIMEOUT_S, None
        while time.monotonic() < deadline:
            seen = page.evaluate(_PROBE)
            if seen and (seen["editor"] or (seen["cells"] and NOTEBOOK_TITLE in seen["text"])):
                break
            time.sleep(0.5)
    assert seen and not seen["editor"], f"{NOTEBOOK} opened in the text editor: {seen}"
    # A windowed notebook keeps only the cells in view in the page, so one cell is all that may be there.
    assert seen["notebook"] and seen["cells"] >= 1, f"no notebook panel within {BROWSER_TIMEOUT_S} s: {seen}"
    assert NOTEBOOK_TITLE in seen["text"]
