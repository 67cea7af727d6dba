"""Where numba caches the controller's compiled tick, and the decorator its modules share.

Imported first by every compiled module (`se3_compiled`, `gic_compiled`, `tick_compiled`): numba
reads its cache directory when a decorator runs, so this sets it before any of them does.
"""

from __future__ import annotations

import os
import tempfile

import numba


def cache_dir(package_dir: str, env=os.environ) -> str | None:
    """Where numba should cache the compiled law: None for its default (a __pycache__ beside this
    file), else a directory this user can write.

    numba itself falls back to a user-wide directory when the package is read-only (an installed
    wheel, another user's checkout), and raises at import when that is not writable either (a
    service user without a home). NUMBA_CACHE_DIR, when set, is left to numba."""
    if env.get("NUMBA_CACHE_DIR"):
        return None
    in_tree = os.path.join(package_dir, "__pycache__")
    if _writable(in_tree if os.path.isdir(in_tree) else package_dir):
        return None
    user = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    for path in (
        os.path.join(user, "compvla", "numba"),
        os.path.join(tempfile.gettempdir(), f"compvla-numba-{os.getuid()}"),
    ):
        try:
            os.makedirs(path, exist_ok=True)
        except OSError:
            continue
        if _writable(path):
            return path
    return None


def _writable(path: str) -> bool:
    try:
        with tempfile.TemporaryFile(dir=path):
            return True
    except OSError:
        return False


_dir = cache_dir(os.path.dirname(os.path.abspath(__file__)))
if _dir is not None:
    numba.config.CACHE_DIR = _dir  # read when the compiled modules' decorators set up their caches

# The GIL stays held (no nogil): released mid-tick it would pass to the thread that prepares
# chunks, and the loop would wait for it back (see `loop.ControlLoop.offer_chunk`).
OPTIONS = {"cache": True}
jit = numba.njit(**OPTIONS)


def entry(signature):
    """The decorator of an entry point called from Python: compiled (or loaded) at import."""
    return numba.njit(signature, **OPTIONS)
