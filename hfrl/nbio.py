"""Notebook I/O: a papermill reader for jupytext text notebooks (tooling).

The notebooks in ``notebooks/`` are jupytext percent-format ``.py`` files (the source of truth; no
``.ipynb`` is committed). papermill needs them as real notebooks:

**papermill** (``papermill notebooks/01_ks_solver.py runs/01_ks_solver.ipynb -p name value``).
   papermill only reads nbformat JSON, but it lets packages plug in I/O handlers through the
   ``papermill.io`` entry-point group. :class:`JupytextHandler` converts *local* ``.py`` / ``.md`` files
   with jupytext and hands everything else — ``.ipynb`` reads, every write, ``listdir``, ``pretty_path``,
   ``s3://``/``gs://``/``http(s)://``/``-`` paths — to the handler papermill itself would have chosen had
   this one not been registered.

   *How paths are caught.* ``PapermillIO.get_handler`` returns the first registered handler whose scheme
   is a prefix of the path and otherwise falls back to the *last* handler registered under the scheme
   ``"local"`` (papermill's own ``LocalHandler``, registered first). An entry-point name cannot be empty,
   so no scheme matches every path; instead ``pyproject.toml`` registers one entry point, ``local``, whose
   object is the attribute ``hfrl.nbio:papermill_local_handler``. papermill loads it with ``getattr``; this
   module's :func:`__getattr__` answers by calling :func:`claim_local_paths`, which appends
   ``("local", JupytextHandler)`` to papermill's handler list, so that papermill's fallback — every path
   no remote scheme claims, relative or absolute — is this handler. papermill then registers the same
   class under ``"local"`` at the front of its list (paths starting with ``local``). The claim happens
   whenever papermill loads its entry points, whether or not this module was imported before. Remote
   schemes are still matched first, and papermill's ``LocalHandler`` stays in the list as the handler
   that local non-text paths are delegated to.

   *Parameters.* jupytext keeps the ``tags=["parameters"]`` cell metadata of percent notebooks, so
   papermill injects its ``injected-parameters`` cell right after it. A Python text notebook without a
   kernelspec header gets the ``python3`` kernelspec so papermill needs no ``-k``.

The CI smoke tests convert and run them too, with :mod:`hfrl.experiments.notebook_smoke`.
"""

from __future__ import annotations

import os
import warnings

import jupytext
import nbformat

__all__ = [
    "TEXT_NOTEBOOK_EXTENSIONS",
    "JupytextHandler",
    "claim_local_paths",
    "read_text_notebook",
    "text_to_notebook",
]

#: File endings read as jupytext text notebooks (percent/light ``.py``, jupytext/MyST ``.md``).
TEXT_NOTEBOOK_EXTENSIONS = (".py", ".md")

_PYTHON_KERNELSPEC = {"display_name": "Python 3", "language": "python", "name": "python3"}

# papermill warns that "notebooks/x.py" "does not end in one of ['.ipynb', '.json']" before it picks a
# handler. For text notebooks that is exactly the case this module handles, so silence only that message.
warnings.filterwarnings(
    "ignore",
    message=r"The specified file \(.*\.(py|md)\) does not end in one of",
    category=UserWarning,
)


def _text_extension(path) -> str | None:
    """The jupytext extension of ``path`` (``".py"``/``".md"``) or None if it is not a text notebook."""
    if not isinstance(path, (str, os.PathLike)):
        return None
    ext = os.path.splitext(os.fspath(path).split("?")[0])[1].lower()
    return ext if ext in TEXT_NOTEBOOK_EXTENSIONS else None


def _ensure_kernelspec(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Give a Python notebook without kernelspec metadata the ``python3`` kernelspec (in place)."""
    language = nb.metadata.get("jupytext", {}).get("main_language", "python")
    if "kernelspec" not in nb.metadata and language == "python":
        nb.metadata["kernelspec"] = dict(_PYTHON_KERNELSPEC)
    return nb


def text_to_notebook(text: str, extension: str) -> nbformat.NotebookNode:
    """Parse the contents of a jupytext text notebook whose file ends in ``extension`` (``".py"``...)."""
    if extension.lower() not in TEXT_NOTEBOOK_EXTENSIONS:
        raise ValueError(f"extension must be one of {TEXT_NOTEBOOK_EXTENSIONS}, got {extension!r}")
    return _ensure_kernelspec(jupytext.reads(text, fmt=extension.lower()))


def read_text_notebook(path) -> nbformat.NotebookNode:
    """Read a jupytext text notebook file (``.py`` or ``.md``) with ``jupytext.read``."""
    if _text_extension(path) is None:
        raise ValueError(f"path must end in one of {TEXT_NOTEBOOK_EXTENSIONS}, got {os.fspath(path)!r}")
    return _ensure_kernelspec(jupytext.read(os.fspath(path)))


class JupytextHandler:
    """papermill I/O handler: local jupytext text notebooks are converted, everything else delegated.

    Registered as the class itself (stateless, classmethods only, like papermill's ``S3Handler``) and made
    papermill's fallback for local paths by :func:`claim_local_paths`.
    Delegation re-runs papermill's own handler choice (``PapermillIO.get_handler``) over the registered
    handlers with this one left out, so ``s3://...``, ``https://...``, ``-`` and ``.ipynb`` paths behave
    exactly as without hfrl installed. A path counts as local when papermill would give it to its
    ``"local"`` handler (no other scheme prefix matches); the raw text is read through that handler so
    its working-directory setting (``local_file_io_cwd``) is honoured.
    """

    @classmethod
    def _choose(cls, path):
        """(scheme, handler) papermill would pick for ``path`` if this handler were not registered."""
        # Imported here, not at the top: papermill.iorw imports this module while it loads its entry
        # points, half-initialised, so a top-level import would close an import circle.
        from papermill.exceptions import PapermillException
        from papermill.iorw import papermill_io

        local = None
        for scheme, handler in getattr(papermill_io, "_handlers", []):
            if handler is cls or isinstance(handler, cls):
                continue
            if scheme == "local":
                local = handler
            if isinstance(path, str) and path.startswith(scheme):
                return scheme, handler
        if local is None:
            raise PapermillException(f"Could not find a registered schema handler for: {path}")
        return "local", local

    @classmethod
    def _delegate(cls, path):
        return cls._choose(path)[1]

    @classmethod
    def read(cls, path):
        scheme, handler = cls._choose(path)
        extension = _text_extension(path)
        if scheme != "local" or extension is None:
            return handler.read(path)
        text = handler.read(path)
        if isinstance(text, (bytes, bytearray)):
            text = text.decode("utf-8")
        return nbformat.writes(text_to_notebook(text, extension))

    @classmethod
    def write(cls, buf, path):
        return cls._delegate(path).write(buf, path)

    @classmethod
    def listdir(cls, path):
        return cls._delegate(path).listdir(path)

    @classmethod
    def pretty_path(cls, path):
        return cls._delegate(path).pretty_path(path)

    @classmethod
    def cwd(cls, new_path):
        """Forward papermill's ``local_file_io_cwd`` to the real local handler (we may shadow "local")."""
        return cls._delegate("local").cwd(new_path)


def claim_local_paths(io=None) -> type[JupytextHandler]:
    """Make :class:`JupytextHandler` the handler papermill's ``io`` falls back to; return the class.

    ``io`` is a ``papermill.iorw.PapermillIO`` (default: papermill's global ``papermill_io``). Its lookup
    falls back to the last handler listed under ``"local"``, so the class is appended under that scheme,
    behind papermill's own ``LocalHandler`` (which stays, as the delegate for local non-text paths).
    Idempotent: nothing is appended when the fallback already is this handler.
    """
    if io is None:
        from papermill.iorw import papermill_io as io  # see JupytextHandler._choose: no top-level import

    handlers = io._handlers  # papermill offers only register(), which inserts at the front
    fallback = next((handler for scheme, handler in reversed(handlers) if scheme == "local"), None)
    if fallback is not JupytextHandler:
        handlers.append(("local", JupytextHandler))
    return JupytextHandler


def __getattr__(name: str):
    """PEP 562 hook for the ``papermill.io`` entry point ``local = "hfrl.nbio:papermill_local_handler"``.

    papermill loads an entry point with ``getattr`` on this module, so the attribute is computed at each
    load: it claims the local paths for :class:`JupytextHandler` (:func:`claim_local_paths`) and returns
    the class for papermill to register. A plain module attribute would do the claim only at the first
    import, which need not be papermill's.
    """
    if name == "papermill_local_handler":
        return claim_local_paths()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
