"""Benchmark start-up: a whole ``smartbeam run`` and ``--help`` against ``import numpy``.

    python benchmarks/bench_startup.py               # 10 rounds; its section of last_run.md
    python benchmarks/bench_startup.py --before DIR  # also time the package found in DIR
                                                     # (a git worktree of an older commit)

Every command is a fresh process, started in turn, round after round, so that a slow phase
of the machine hits every command alike; the figures are medians and minima over the
rounds, and the ratios are taken within one run. Byte-code caching is on (as on a user's
machine) whatever ``PYTHONDONTWRITEBYTECODE`` says, and one warm-up round writes the
``.pyc`` files and smartbeam's scipy cache before anything is timed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _last_run import write_section  # benchmarks/, first on sys.path when run

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "fused_hosm.yaml"
HEADING = "## Start-up"


def _commands(out: Path, before: Path | None) -> list[tuple[str, list[str], dict]]:
    py = sys.executable
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(ROOT)
    rows = [
        ("`python -c \"import numpy\"`", [py, "-c", "import numpy"], env),
        # What any run must import: numpy, YAML, Typer with its pydantic-based coercion, Rich.
        ("the libraries' floor: `import numpy, yaml, typer.main, typer._adapters, rich.table`",
         [py, "-c", "import numpy, yaml, typer.main, typer._adapters, rich.table"], env),
        # ... and pydantic, which validates every scenario (its import, not our models).
        ("the floor with pydantic: the same and `import pydantic; pydantic.BaseModel`",
         [py, "-c", "import numpy, yaml, typer.main, typer._adapters, rich.table, pydantic; "
                    "pydantic.BaseModel"], env),
        ("`smartbeam --help`", [py, "-m", "smartbeam_cli", "--help"], env),
        # Everything a run does but the simulating: its start-up.
        (f"`smartbeam run {SCENARIO.relative_to(ROOT)}` of one sample (`--set "
         "excitation=...0.01 s`)",
         [py, "-m", "smartbeam_cli", "run", str(SCENARIO), "--out", str(out / "one"), "--set",
          "excitation=[{kind: sine, frequency: 5.5, amplitude: 0.4, duration: 0.01}]"], env),
        (f"`smartbeam run {SCENARIO.relative_to(ROOT)}`",
         [py, "-m", "smartbeam_cli", "run", str(SCENARIO), "--out", str(out / "now")], env),
    ]
    if before is not None:
        old = {**env, "PYTHONPATH": str(before)}
        rows.append((f"the same run, package from {before.name}",
                     [py, "-m", "smartbeam_cli", "run", str(SCENARIO), "--out",
                      str(out / "before")], old))
    return rows


def _editable() -> bool:
    """Whether this interpreter's site-packages hold an editable install's finder."""
    import site

    return any(any(Path(d).glob("__editable__*smartbeam*")) for d in site.getsitepackages())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--before", type=Path, help="folder holding an older smartbeam_cli")
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="smartbeam-startup-"))
    commands = _commands(out, args.before)
    times: dict[str, list[float]] = {label: [] for label, _, _ in commands}
    for round_ in range(args.rounds + 1):
        for label, cmd, env in commands:
            start = time.perf_counter()
            # From a neutral folder: `python -m` puts the working folder first on sys.path.
            subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=out)
            if round_:  # round 0 warms the byte-code and scipy caches
                times[label].append(time.perf_counter() - start)
    base = statistics.median(times[commands[0][0]])
    lines = [HEADING, "",
             f"Process start to exit, {args.rounds} rounds, each command in turn "
             f"(benchmarks/bench_startup.py; interpreter {sys.executable}, whose "
             f"environment {'has' if _editable() else 'has no'} editable install of "
             "smartbeam: its finder costs ~20 ms of every start).", "",
             "| command | median s | min s | median - import numpy, s |",
             "|---|---:|---:|---:|"]
    for label, values in times.items():
        med = statistics.median(values)
        lines.append(f"| {label} | {med:.3f} | {min(values):.3f} | {med - base:+.3f} |")
    med = {label: statistics.median(v) for label, v in times.items()}
    labels = [label for label, _, _ in commands]
    floor, one, full = med[labels[2]], med[labels[4]], med[labels[5]]
    lines += ["", f"Start-up of a run beyond the libraries' floor with pydantic: "
              f"{one - floor:+.3f} s (the one-sample run); its 1000 samples' simulation in "
              f"the plain loop: {full - one:.3f} s (the whole run minus the one-sample run)."]
    section = "\n".join(lines) + "\n"
    print(section)
    write_section(HEADING, section)


if __name__ == "__main__":
    main()
