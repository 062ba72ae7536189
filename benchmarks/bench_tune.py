"""Benchmark ``tune``: trials per second and the share of the time that is Optuna's own.

    python benchmarks/bench_tune.py     # prints the table, writes its section of last_run.md

The paper's loop (scenarios/fused_hosm.yaml), two parameters (observer.lam, log scale, and
controller.q_tau), output ISE minimised over 16 realisations, TPE, 64 trials (and 256), asked
of Optuna in batches of 1, 8 and 32 candidates (one compiled batch each), in this process
and in 2 worker processes (--jobs 2: their start, ~2 s each, included), side by side after
a warm-up study (compiled loops loaded, the scipy cache filled). The validation of the
best on 64 fresh realisations is included. With workers, Optuna's share is the sum over
the processes of their time in Optuna over the wall time.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from _last_run import write_section  # benchmarks/, first on sys.path when run

from smartbeam_cli.tuning import plan_tune, run_study

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## tune"


def main() -> None:
    plan = plan_tune(ROOT / "scenarios" / "fused_hosm.yaml",
                     ["observer.lam=2:200:log", "controller.q_tau=0.005:0.05"],
                     ["output_ise:min"], n_seeds=16)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run_study(plan, f"sqlite:///{tmp}/warm.db", "warm", 8, batch=8)
        for batch, jobs, trials in ((1, 1, 64), (8, 1, 64), (32, 1, 64), (1, 2, 64), (8, 2, 64),
                                    (8, 1, 256), (8, 2, 256)):
            out = run_study(plan, f"sqlite:///{tmp}/b{batch}j{jobs}t{trials}.db", "b", trials,
                            batch=batch, jobs=jobs)
            rows.append((trials, batch, jobs, out.seconds, len(out.trials) / out.seconds,
                         out.optimiser_seconds / out.seconds,
                         out.best[0]["search"]["output_ise"]))
    lines = [HEADING, "",
             "TPE trials of the paper's loop, 2 parameters, 16 realisations each, plus the "
             "validation on 64 (benchmarks/bench_tune.py).", "",
             "| trials | candidates per batch | processes | seconds | trials/s | Optuna's share "
             "| best output ISE |", "|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {t} | {b} | {j} | {s:.2f} | {r:.1f} | {100 * f:.0f} % | {v:.4g} |"
              for t, b, j, s, r, f, v in rows]
    section = "\n".join(lines) + "\n"
    print(section)
    write_section(HEADING, section)


if __name__ == "__main__":
    main()
