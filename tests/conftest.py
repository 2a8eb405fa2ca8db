"""Shared fixtures and helpers: the repo root, and `dmpc` run in-process.

The suite writes nothing into the checkout: no bytecode caches (here and in subprocesses), no
pytest cache (``-p no:cacheprovider`` in pyproject), every output under ``tmp_path``.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.dont_write_bytecode = True
os.environ["PYTHONDONTWRITEBYTECODE"] = "1"

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@dataclass
class CliResult:
    """What one in-process `dmpc` call printed and returned (the shape of subprocess.CompletedProcess)."""

    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, cwd: Path | None = None) -> CliResult:
    """Run `dmpc ARGS` in this process (no 6-10 s interpreter + torch start per call); cwd is restored."""
    from dmpc.cli import main

    out, err = io.StringIO(), io.StringIO()
    old = Path.cwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse errors
                code = int(exc.code) if isinstance(exc.code, int) else 2
    finally:
        os.chdir(old)
    return CliResult(code, out.getvalue(), err.getvalue())
