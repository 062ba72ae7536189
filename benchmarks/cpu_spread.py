"""How far the small reproduction's numbers move when the CPU's code paths change.

Runs the change detector's small reproduction (tests/test_reproduce.py's SMALL) in a
fresh process under each emulated machine below, and prints, per file and column,
the largest relative difference from the native run and from the committed files of
tests/data/reproduce_small/, then how many mismatches the change detector
(smartbeam_cli.resultcheck) reports for each. docs/testing.md records what it printed.

    python benchmarks/cpu_spread.py [--only NAME ...] [--keep DIR]

An emulated machine is a set of environment variables that change which code a
library runs: numpy's CPU dispatch (NPY_DISABLE_CPU_FEATURES), OpenBLAS's kernels
(OPENBLAS_CORETYPE), numba's code generation (NUMBA_CPU_NAME; this compiles every
kernel again, minutes), glibc's libm variants (GLIBC_TUNABLES).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "data" / "reproduce_small"

#: name -> environment of an emulated machine (on top of this one's).
MACHINES = {
    "native": {},
    "numpy-x86-v2": {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"},
    "openblas-sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "openblas-prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "libm-no-fma": {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2_Usable,-FMA_Usable,-AVX2,-FMA"},
    "numba-generic": {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": "/tmp/smartbeam-nb-generic"},
    "all-old": {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
                "OPENBLAS_CORETYPE": "Prescott", "NUMBA_CPU_NAME": "generic",
                "NUMBA_CACHE_DIR": "/tmp/smartbeam-nb-generic",
                "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2_Usable,-FMA_Usable,-AVX2,-FMA"},
}


def write_small(out: Path, env: dict) -> None:
    """Write the small reproduction's detected files into ``out`` in a new process."""
    code = ("import sys; from pathlib import Path; from tests.test_reproduce import write_small; "
            "write_small(Path(sys.argv[1]))")
    subprocess.run([sys.executable, "-c", code, str(out)], cwd=ROOT, check=True,
                   env={**os.environ, "PYTHONPATH": str(ROOT), **env})


def spread(a_dir: Path, b_dir: Path) -> dict[tuple[str, str], float]:
    """(file, column) -> largest relative difference of the CSVs' numeric columns."""
    out = {}
    for f in sorted(b_dir.glob("*.csv")):
        a, b = pd.read_csv(a_dir / f.name), pd.read_csv(f)
        for col in b.columns:
            if not pd.api.types.is_numeric_dtype(b[col]) or pd.api.types.is_bool_dtype(b[col]):
                continue
            x, y = a[col].to_numpy(float), b[col].to_numpy(float)
            both = np.isfinite(x) & np.isfinite(y)
            scale = np.maximum(np.abs(y[both]), 1e-300)
            rel = np.abs(x[both] - y[both]) / scale
            nan_moved = bool(np.any(np.isfinite(x) != np.isfinite(y)))
            worst = float(rel.max()) if rel.size else 0.0
            out[(f.name, col)] = float("inf") if nan_moved else worst
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="machines to emulate")
    ap.add_argument("--keep", type=Path, default=None, help="keep each machine's files here")
    args = ap.parse_args()
    base = args.keep or Path(tempfile.mkdtemp())
    names = args.only or list(MACHINES)
    if "native" not in names:
        names = ["native", *names]
    for name in names:
        if not (base / name / "table3.csv").exists():
            write_small(base / name, MACHINES[name])
    print("| machine | file | largest relative difference from native | from committed |")
    print("|---|---|---:|---:|")
    for name in names:
        native = spread(base / name, base / "native")
        committed = spread(base / name, REFERENCE)
        for file in sorted({f for f, _ in committed}):
            worst_n = max(v for (f, _), v in native.items() if f == file)
            worst_c = max(v for (f, _), v in committed.items() if f == file)
            print(f"| {name} | {file} | {worst_n:.2g} | {worst_c:.2g} |")
    from smartbeam_cli.resultcheck import compare_folders

    print("\n| machine | tables compared | mismatches by the change detector's rules |")
    print("|---|---:|---:|")
    for name in names:
        compared, mismatches = compare_folders(base / name, REFERENCE)
        print(f"| {name} | {len(compared)} | {len(mismatches)} |")


if __name__ == "__main__":
    main()
