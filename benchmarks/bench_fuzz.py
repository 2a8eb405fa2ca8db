"""Fuzz the validate path: N random tasks and overrides; every one must succeed or fail in one DmpcError line.

    python benchmarks/bench_fuzz.py --cases 5000

Prints one table row: cases, ok, one-line errors, unexpected exceptions (the run stops at the first,
with its traceback), wall time and ms per case. CI runs 500 of the same cases (tests/test_fuzz.py).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fuzz_validate import run  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        counts = run(args.cases, Path(tmp), args.seed)
    dt = time.perf_counter() - t0
    n = sum(counts.values())
    print("| cases | ok | one-line errors | unexpected exceptions | s | ms / case |")
    print("|---|---|---|---|---|---|")
    print(f"| {n} | {counts['ok']} | {counts['error']} | 0 | {dt:.0f} | {1e3 * dt / max(n, 1):.0f} |")


if __name__ == "__main__":
    main()
