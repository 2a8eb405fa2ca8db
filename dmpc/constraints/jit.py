"""Compiled CPU kernels (numba): the decorator the kernel modules use, and the lazy loader the solvers call.

A kernel module (:mod:`dmpc.constraints.chain_kernel`, :mod:`dmpc.constraints.polytope_kernel`)
is plain Python loops decorated with :func:`njit`; a solver asks :func:`kernel` for its function on
its first CPU call, so numba (~0.3 s to import) is loaded only by processes that project onto such
a set. Compiled code is cached under ``$NUMBA_CACHE_DIR`` (default ``$XDG_CACHE_HOME/dmpc/numba``,
i.e. ``~/.cache/dmpc/numba``), never beside the sources (where that folder cannot be written, kernels
are not cached, said once): a fresh process loads a kernel in milliseconds instead of compiling it
again (~1-3 s). Without numba (a broken install) :func:`kernel`
says so once and returns None, and the solvers run their torch programmes, as they do on other devices.
"""

from __future__ import annotations

import functools
import importlib
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def cache_dir() -> Path:
    """Where compiled kernels are cached: ``$NUMBA_CACHE_DIR``, else ``$XDG_CACHE_HOME/dmpc/numba``."""
    if env := os.environ.get("NUMBA_CACHE_DIR"):
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dmpc" / "numba"


@functools.cache
def cache_usable(path: Path) -> bool:
    """Whether compiled kernels can be cached under ``path`` (it can be made and written to); said once if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        return True
    except OSError as e:
        print(f"dmpc: cannot cache compiled projections in {path} ({e.strerror or e}); they compile in every "
              "process (set NUMBA_CACHE_DIR to a writable folder)", file=sys.stderr)
        return False


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit(cache=True, nogil=True, error_model="numpy")(fn)``: compiled on its first call, cached
    outside the package; a division by zero gives inf or NaN (as in torch) instead of raising.

    Where the cache folder cannot be written, the kernel is not cached at all (numba would otherwise fall
    back to a ``__pycache__`` beside the sources, which in an editable install is inside the checkout)."""
    path = cache_dir()
    os.environ.setdefault("NUMBA_CACHE_DIR", str(path))
    import numba

    numba.config.CACHE_DIR = str(path)  # also when numba was imported before us
    return numba.njit(cache=cache_usable(path), nogil=True, error_model="numpy")(fn)


@functools.cache
def kernel(module: str, name: str) -> Callable[..., Any] | None:
    """The compiled function ``name`` of kernel module ``module``, or None (said once) where numba is missing."""
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:  # numba is a dependency; a broken install still projects, on the torch path
        print(f"dmpc: compiled projections unavailable ({e}); using the torch programmes", file=sys.stderr)
        return None
