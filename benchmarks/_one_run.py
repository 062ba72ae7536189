"""Time one recorded compiled run and a batch of the paper's loop, for bench_loop --against.

Run by ``bench_loop.py`` in a fresh process, once with this tree's ``smartbeam_cli`` and
once with an older commit's on ``PYTHONPATH``: it uses only what every version since the
batch engine has (``simulate_one(case, seed)``, ``simulate_batch([case], seeds)``), and
prints one JSON line: the package it imported, the best seconds of one recorded run,
the batch's sample-steps per second and the recorded run's sums of y^2 and u^2.
Touches nothing on disk.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

import smartbeam_cli
from smartbeam_cli.batch import simulate_batch, simulate_one
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario


def best(fn, repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls, s."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    scenario, runs = sys.argv[1], int(sys.argv[2])
    c = case(build(load_scenario(scenario)))
    N = len(c.disturbance)
    r = simulate_one(c, 1)  # compile or load
    seeds = list(range(runs))
    simulate_batch([c], seeds[:2])
    one = best(lambda: simulate_one(c, 1), 400)
    batch = best(lambda: simulate_batch([c], seeds), 2)
    # What the run computed, to compare trees: its output's and control's sums of squares.
    metrics = [float(np.sum(r.y ** 2)), float(np.sum(r.u ** 2))]
    print(json.dumps({"package": smartbeam_cli.__file__, "one_run_s": one,
                      "batch_steps_per_s": runs * N / batch, "metrics": metrics}))


if __name__ == "__main__":
    main()
