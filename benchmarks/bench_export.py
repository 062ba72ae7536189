"""Benchmark the exported C controller: ns per sb_step, and against the sample period.

    python benchmarks/bench_export.py     # prints the table, writes its section of last_run.md

For the paper's HOSM + DSMC loop and the LQG (Kalman filter + LQR) of the same beam, in
double and single precision: the code of ``smartbeam export`` compiled with the tests' flags
at -O2 by the system compiler, best of 7 passes of 20,000 steps
(:func:`smartbeam_cli.export.time_per_step`), measured side by side in one run. Beside it,
the compiled engine's time per sample of a whole recorded run (plant, sensors and all) in
this process, as a scale.
"""

from __future__ import annotations

import platform
import time

import numpy as np
from _last_run import write_section  # benchmarks/, first on sys.path when run

from smartbeam_cli import export
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario

HEADING = "## Exported C controller (bench_export.py)"
LOOPS = {"HOSM + DSMC (the paper's)": [],
         "LQG (Kalman + LQR)": ["observer={kind: kalman}", "controller={kind: lqr, r: 1e-3}"]}


def main() -> None:
    rows = []
    for label, overrides in LOOPS.items():
        c = case(build(load_scenario("scenarios/paper/hosm_fused.yaml", overrides)))
        simulate_one(c, 1)  # compile / load the engine's loop
        t0 = time.perf_counter()
        for seed in range(20):
            simulate_one(c, seed)
        engine_ns = (time.perf_counter() - t0) / 20 / len(c.disturbance) * 1e9
        for precision in ("double", "single"):
            ns = export.time_per_step(export.c_code(c.loop, c.x_hat0, precision))
            rows.append((label, precision, ns, ns * 1e-9 / c.loop.plant.tau, ns / engine_ns))
    lines = [HEADING, "",
             f"{platform.processor() or platform.machine()}, {export.compile_command()}", "",
             "| loop | precision | ns per sb_step | of the 10 ms period | of an engine "
             "sample |", "|---|---|---:|---:|---:|"]
    lines += [f"| {a} | {b} | {c:.0f} | {d:.1e} | {e:.2f} |" for a, b, c, d, e in rows]
    section = "\n".join(lines) + "\n"
    print(section)
    write_section(HEADING, section)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
