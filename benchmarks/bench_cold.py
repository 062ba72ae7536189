"""Benchmark first use: a fresh install's first sweep and first small reproduce, then warm.

    python benchmarks/bench_cold.py                 # the table; its section of last_run.md
    python benchmarks/bench_cold.py --before DIR    # also an older tree (a git worktree),
                                                    # the two interleaved, cold - warm ratio

Each command runs in a fresh process twice in a row: first with empty numba and
smartbeam caches (NUMBA_CACHE_DIR and SMARTBEAM_CACHE_DIR pointing at new folders: what a
fresh install meets), then again with the caches the first run filled. Wall-clock
seconds on this machine; the difference is the first use's cost (compiling the loops).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _last_run import write_section  # benchmarks/, first on sys.path when run

ROOT = Path(__file__).resolve().parents[1]
HEADING = "## First use"
COMMANDS = {
    "sweep, 3 points x 10 seeds": ["sweep", "scenarios/fused_hosm.yaml", "--grid",
                                   "observer.lam=10,14,20", "--seeds", "10"],
    "reproduce, small (20 seeds, 2 noise and amplitude seeds, 4 hardware)": [
        "reproduce", "--seeds", "20", "--noise-seeds", "2", "--amplitude-seeds", "2",
        "--hardware-seeds", "4", "--no-figures"],
}


def timed(args: list[str], env: dict, out: Path, root: Path) -> float:
    code = "from smartbeam_cli._entry import main; import sys; sys.argv[0] = 'smartbeam'; main()"
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *args, "--out", str(out)], cwd=root, env=env,
                   check=True, capture_output=True)
    return time.perf_counter() - t


def cold_and_warm(args: list[str], root: Path) -> tuple[float, float]:
    """Seconds of the command with empty caches, then again with the caches it filled."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": f"{tmp}/numba",
               "SMARTBEAM_CACHE_DIR": f"{tmp}/smartbeam", "PYTHONPATH": str(root)}
        return timed(args, env, Path(tmp) / "a", root), timed(args, env, Path(tmp) / "b", root)


def _commit(tree: Path) -> str:
    """The short commit of ``tree`` (a git worktree), or its folder's name."""
    done = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True)
    return done.stdout.strip() or tree.name


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--before", type=Path, help="folder holding an older smartbeam_cli")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds (--before)")
    opts = parser.parse_args()
    rows = []
    for name, args in COMMANDS.items():
        if opts.before is None:
            rows.append((name, *cold_and_warm(args, ROOT)))
            continue
        now, then = [], []
        for _ in range(opts.rounds):  # interleaved: a slow phase of the machine hits both
            then.append(cold_and_warm(args, opts.before.resolve()))
            now.append(cold_and_warm(args, ROOT))
        rows.append((name, *min(now, key=lambda cw: cw[0] - cw[1]),
                     min(c - w for c, w in then)))
    lines = [HEADING, "",
             "Fresh process each; cold: empty numba and smartbeam caches (a fresh install), "
             "warm: the same command again (benchmarks/bench_cold.py"
             + (f" --before, against {_commit(opts.before)}, {opts.rounds} interleaved "
                "rounds, the best of each" if opts.before else "") + ").", ""]
    if opts.before is None:
        lines += ["| command | cold s | warm s | cold - warm s |", "|---|---:|---:|---:|"]
        lines += [f"| {n} | {c:.1f} | {w:.1f} | {c - w:.1f} |" for n, c, w in rows]
    else:
        lines += ["| command | cold s | warm s | cold - warm s | before: cold - warm s | "
                  "this / before |", "|---|---:|---:|---:|---:|---:|"]
        lines += [f"| {n} | {c:.1f} | {w:.1f} | {c - w:.1f} | {b:.1f} | {(c - w) / b:.2f} |"
                  for n, c, w, b in rows]
    section = "\n".join(lines) + "\n"
    print(section)
    write_section(HEADING, section)


if __name__ == "__main__":
    main()
