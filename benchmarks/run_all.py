"""Run every benchmark one after another (each in its own process), on a quiet machine.

    python benchmarks/run_all.py            # all, default settings (what the README's figures used)
    python benchmarks/run_all.py raster ssao

Each writes ``benchmarks/results/<name>.json``; the README's tables are read off those files.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES = {
    "raster": ["--repeats", "5"],
    "ssao": ["--repeats", "7"],
    "reference": ["--repeats", "3"],
    "shading": ["--repeats", "5"],
    "bridge": ["--repeats", "5"],
    "fit": [],
}


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; expected some of {list(BENCHES)}", file=sys.stderr)
        return 2
    failed = []
    for n in names:
        t0 = time.perf_counter()
        print(f"== bench_{n}.py {' '.join(BENCHES[n])}", flush=True)
        rc = subprocess.call([sys.executable, str(HERE / f"bench_{n}.py"), *BENCHES[n]], cwd=HERE.parent)
        print(f"== bench_{n}.py: exit {rc} after {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(n)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
