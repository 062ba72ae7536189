"""Benchmark the compiled engine against the model's size: the finite-element beam, n = 4-40.

    python benchmarks/bench_states.py     # prints the table, writes its section of last_run.md

The loop is scenarios/physical/spillover_design_6_modes.yaml (an LQG) with ``modes`` set to
n / 2 for both the plant and the design model (``canonical: false``: a 40-state canonical
form is numerically meaningless), so that the plant, the Kalman filter and the LQR all grow
with n. Each row: the first call in a fresh process with an empty numba cache (compiling
the loop, then one run), and a batch of runs in this process (sample-steps/s, and the cost
per sample-step relative to n = 4 of the same kernel). Up to WIDE_STATES states the kernel
unrolls its products (tuples); beyond, it loops (arrays): the n = 4 row is given for both.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _last_run import write_section  # benchmarks/, first on sys.path when run

from smartbeam_cli import _kernel as K
from smartbeam_cli.batch import simulate_batch
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "physical" / "spillover_design_6_modes.yaml"
HEADING = "## Model size"
RUNS = 512


def overrides(n: int) -> list[str]:
    return [f"plant.modes={n // 2}", f"design_model={{modes: {n // 2}, canonical: false}}"]


FIRST_CALL = """
import sys, time
t = time.perf_counter()
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario
from smartbeam_cli.batch import simulate_one
simulate_one(case(build(load_scenario(sys.argv[1], sys.argv[2:]))), 1)
print(time.perf_counter() - t)
"""


def first_call(n: int) -> float:
    """Seconds from a fresh process's start to its first compiled run, numba cache empty."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        out = subprocess.run([sys.executable, "-c", FIRST_CALL, str(SCENARIO), *overrides(n)],
                             check=True, capture_output=True, text=True, env=env)
    return float(out.stdout.strip().splitlines()[-1])


def rate(n: int) -> float:
    """Sample-steps per second of a batch of RUNS runs (best of 3, compiled beforehand)."""
    c = case(build(load_scenario(SCENARIO, overrides(n))))
    seeds = list(range(RUNS))
    simulate_batch([c], seeds[:8])  # compile or load
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        simulate_batch([c], seeds)
        best = min(best, time.perf_counter() - t)
    return RUNS * len(c.disturbance) / best


def main() -> None:
    rows = []
    wide_4 = None
    for n in (4, 12, 20, 40):
        rows.append((n, "unrolled" if n <= K.WIDE_STATES else "looped", first_call(n), rate(n)))
        if n == 4:  # the looped kernel on the same model, for the scaling
            K.kernel.cache_clear()
            saved, K.WIDE_STATES = K.WIDE_STATES, 0
            try:
                wide_4 = rate(4)
            finally:
                K.WIDE_STATES = saved
                K.kernel.cache_clear()
            rows.append((4, "looped", float("nan"), wide_4))
    lines = [HEADING, "",
             f"LQG on the finite-element beam, plant and design model of n states, "
             f"{RUNS} runs x 1000 samples (benchmarks/bench_states.py).", "",
             "| n | kernel | first call, cold cache (s) | sample-steps/s | cost per step / "
             "looped n = 4 | / n^2 |", "|---:|---|---:|---:|---:|---:|"]
    for n, kind, first, r in rows:
        rel = wide_4 / r
        first_text = "-" if np.isnan(first) else f"{first:.1f}"
        lines.append(f"| {n} | {kind} | {first_text} | {r:.3g} | {rel:.2f} | "
                     f"{rel / (n / 4) ** 2:.2f} |")
    section = "\n".join(lines) + "\n"
    print(section)
    write_section(HEADING, section)


if __name__ == "__main__":
    main()
