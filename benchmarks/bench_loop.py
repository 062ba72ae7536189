"""Benchmark the paper's closed loop in python-control, a plain loop and smartbeam's engine.

The loop is HOSM + fusion + DSMC; all three run side by side in one process.

    pip install -e . -r benchmarks/requirements.txt
    python benchmarks/bench_loop.py            # prints the table, writes benchmarks/last_run.md
    python benchmarks/bench_loop.py --against b90d7f9   # and this tree against that commit

All three are fed the same noise sequences and must agree on the metrics before
anything is timed. ``--against REV`` (default b90d7f9, the last commit before the
hardware blocks; ``none`` skips it) also times one recorded run and a 1e5-run batch
with REV's code against this tree's, alternating fresh processes
(benchmarks/_one_run.py); REV is extracted once with ``git archive`` into
``$TMPDIR/smartbeam-bench-REV``, where numba caches its compiled code.
Figures are wall-clock seconds on this machine; compare ratios within one run, not
across machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import control as ct
import numba
import numpy as np

from smartbeam_cli import _noise, batch
from smartbeam_cli.batch import _NO_RECORD, _NO_TABLES, LoopCase, simulate_batch, simulate_one
from smartbeam_cli.engine import simulate
from smartbeam_cli.experiment import build, case
from smartbeam_cli.metrics import compute_metrics
from smartbeam_cli.observers.super_twisting import implicit_super_twisting_step
from smartbeam_cli.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper" / "hosm_fused.yaml"
SEED = 1
CHECKED = ("observer_ise", "output_ise", "output_iae", "max_abs_output", "max_abs_control")


def best_of(fn, repeat):
    """Smallest wall time of ``repeat`` calls (s) and the last result."""
    best, result = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return best, result


def python_control_loop(c: LoopCase):
    """The same loop as NonlinearIOSystem blocks joined by ct.interconnect (discrete time)."""
    loop = c.loop
    p, obs, ctrl = loop.plant, loop.observer, loop.controller
    n, m, tau = p.n, len(loop.sensors), p.tau
    xs = [f"x{i}" for i in range(n)]
    xh = [f"xh{i}" for i in range(n)]
    noise_names = [f"n{i}" for i in range(m)]
    rows, w = loop.sensors.rows, loop.observer_input.weights
    row = loop.observer_input.row

    plant = ct.nlsys(lambda t, x, u, _: p.Phi @ x + p.Gamma[:, 0] * u[0] + p.E_d[:, 0] * u[1],
                     lambda t, x, u, _: x, inputs=["u", "d"], outputs=xs, states=n, dt=tau,
                     name="plant")
    # Noise inputs are already scaled by each sensor's standard deviation.
    sensors = ct.nlsys(None, lambda t, x, u, _: np.array([w @ (rows @ u[:n] + u[n:])]),
                       inputs=xs + noise_names, outputs=["ym"], dt=tau, name="sensors")

    def corrected(x, ym):
        prior, z = x[:n], x[n]
        _, v, z_new = implicit_super_twisting_step(prior @ row - ym, z, tau, obs.lam, obs.W,
                                                   obs.rho)
        return prior + tau * float(v) * obs.Gn, float(z_new)

    def obs_update(t, x, u, _):
        x_hat, z_new = corrected(x, u[0])
        e_y = x_hat @ row - u[0]
        return np.concatenate([p.Phi @ x_hat + p.Gamma[:, 0] * u[1] - e_y * obs.Gl, [z_new]])

    observer = ct.nlsys(obs_update, lambda t, x, u, _: corrected(x, u[0])[0],
                        inputs=["ym", "u"], outputs=xh, states=n + 1, dt=tau, name="observer")
    controller = ct.nlsys(
        None, lambda t, x, u, _: np.array([u @ ctrl.F + ctrl.gamma * np.sign(u @ ctrl.c)]),
        inputs=xh, outputs=["u"], dt=tau, name="controller")
    closed = ct.interconnect([plant, sensors, observer, controller],
                             inplist=["d"] + noise_names, outlist=xs + xh + ["u"],
                             inputs=["d"] + noise_names, outputs=xs + xh + ["u"], dt=tau)

    N = len(c.disturbance)
    noise = np.random.default_rng(SEED).standard_normal((N + 1, m))[:N] * np.sqrt(
        loop.sensors.variances)
    T = np.arange(N) * tau
    U = np.vstack([c.disturbance, noise.T])

    def run():
        resp = ct.input_output_response(closed, T, U, X0=np.zeros(2 * n + 1))
        y = resp.outputs
        x, x_hat, u = y[:n].T, y[n:2 * n].T, y[2 * n]
        yy, yh = x @ p.C[0], x_hat @ p.C[0]
        return {"observer_ise": float(np.sum((yh - yy) ** 2)), "output_ise": float(np.sum(yy**2)),
                "output_iae": float(np.sum(np.abs(yy))), "max_abs_output": float(np.max(
                    np.abs(yy))), "max_abs_control": float(np.max(np.abs(u)))}
    return run


def flops_per_step(n: int, m: int) -> dict[str, int]:
    """Floating-point operations of one sample of HOSM + fusion + DSMC (kernel's run_lanes).

    A dot product of length n counts 2n; sqrt, division, abs, max count one each.
    """
    dot = 2 * n
    return {
        "measure and fuse (m sensors)": m * (dot + 4),
        "innovation": dot + 1,
        "implicit super-twisting step": 18,
        "correction x_hat = prior + tau v Gn": 2 * n,
        "dhat and its error": 5,
        "DSMC (c x_hat, F x_hat, switching)": 2 * dot + 2,
        "output error for Gl": dot + 1,
        "observer prediction and plant step": n * (2 * dot + 8),
        "metrics (y, yhat, sums, maxima, state error)": 2 * dot + 1 + 14 + 3 * n,
    }


def dgemm_flops() -> float:
    """The machine's practical floating-point rate: BLAS matrix product, all cores (flop/s)."""
    a = np.random.default_rng(0).standard_normal((2000, 2000))
    t, _ = best_of(lambda: a @ a, 3)
    return 2 * 2000**3 / t


#: The lines of _kernel.py that read the hardware features' flags (converters' limits
#: aside, measured free), and what the "features compiled out" copy has instead: the
#: paper's loop uses none of them, so its numbers are the same either way (checked).
_FEATURES_ON = ("        masked = faulty or gated  # a sample may lack a measurement\n"
                "        actuated = delay > 0 or du_max < np.inf or u_max < np.inf\n")
_FEATURES_OFF = "        faulty = gated = masked = actuated = False\n"


def _features_off_tree() -> Path | None:
    """A copy of this tree with the hardware features' branches compiled out.

    None if _kernel.py no longer has the lines this edits.
    """
    import shutil

    src = (ROOT / "smartbeam_cli" / "_kernel.py").read_text()
    if _FEATURES_ON not in src:
        return None
    tree = Path(tempfile.gettempdir()) / "smartbeam-bench-features-off"
    package = ROOT / "smartbeam_cli"
    want = {p.relative_to(package): p.read_bytes() for p in package.rglob("*.py")}
    want[Path("_kernel.py")] = src.replace(_FEATURES_ON, _FEATURES_OFF).encode()
    have = {p.relative_to(tree / "smartbeam_cli"): p.read_bytes()
            for p in (tree / "smartbeam_cli").rglob("*.py")}
    if have != want:  # else the copy, and numba's cache of it, stand
        # numba's cache checks _kernel.py's time stamp only, not the lane steps it
        # inlines from the block modules: any change is a fresh copy.
        shutil.rmtree(tree, ignore_errors=True)
        shutil.copytree(package, tree / "smartbeam_cli",
                        ignore=shutil.ignore_patterns("__pycache__"))
        (tree / "smartbeam_cli" / "_kernel.py").write_bytes(want[Path("_kernel.py")])
    return tree


def against(rev: str, rounds: int = 3, runs: int = 100_000) -> list[str]:
    """Markdown lines: one recorded run and a batch, REV's code against this tree's.

    Beside them, this tree with the hardware features' branches compiled out
    (:func:`_features_off_tree`): the difference to this tree is what those branches
    cost a loop that uses none of them; the rest of the difference to REV came with the
    generic observer step (an observer state of any size, its injection and residual
    feedback) that serves every registered observer kind in one compiled loop.
    """
    tree = Path(tempfile.gettempdir()) / f"smartbeam-bench-{rev}"
    if not (tree / "smartbeam_cli").is_dir():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    script = Path(__file__).parent / "_one_run.py"
    sides = {"old": tree, "off": _features_off_tree(), "new": ROOT}
    sides = {k: v for k, v in sides.items() if v is not None}
    best = {side: {} for side in sides}
    for _ in range(rounds):  # alternating, so that a slow spell of the machine hits all
        for side, path in sides.items():
            env = {**os.environ, "PYTHONPATH": str(path)}
            out = subprocess.run([sys.executable, str(script), str(SCENARIO), str(runs)],
                                 env=env, check=True, capture_output=True, text=True).stdout
            got = json.loads(out.splitlines()[-1])
            if not got["package"].startswith(str(path)):
                sys.exit(f"--against: the {side} run imported {got['package']}")
            b = best[side]
            if "metrics" in b and b["metrics"] != got.get("metrics"):
                sys.exit(f"--against: the {side} runs disagree")
            b["metrics"] = got.get("metrics")
            b["one"] = min(b.get("one", np.inf), got["one_run_s"])
            b["rate"] = max(b.get("rate", 0.0), got["batch_steps_per_s"])
    if "off" in best and best["off"]["metrics"] != best["new"]["metrics"]:
        sys.exit("--against: compiling the features out changed the paper's numbers")
    old, new = best["old"], best["new"]
    off = best.get("off")
    head = f"| | {rev} |" + (" features compiled out |" if off else "")
    rule = "|---|---:|" + ("---:|" if off else "")

    def row(label, key, fmt, scale=1.0):
        cells = [fmt.format(old[key] * scale)] + ([fmt.format(off[key] * scale)] if off else [])
        return (f"| {label} | " + " | ".join(cells) + f" | {fmt.format(new[key] * scale)} | "
                f"{new[key] / old[key]:.2f} |")

    return ["", f"This tree against {rev}, {rounds} alternating rounds of fresh processes "
            "(benchmarks/_one_run.py; best of each); \"features compiled out\" is this tree "
            "with the hardware features' branches (faults, gating, actuation limits) removed "
            "from the compiled loop, which the paper's loop does not use (same numbers):", "",
            head + f" this tree | this tree / {rev} |", rule + "---:|---:|",
            row("one compiled run, all signals recorded (ms)", "one", "{:.3f}", 1e3),
            row(f"batch of {runs:,} runs (sample-steps/s)", "rate", "{:.3g}")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", default="b90d7f9",
                        help="an older commit to time beside this tree ('none': skip)")
    opts = parser.parse_args()
    exp = build(load_scenario(SCENARIO))
    c = case(exp)
    N, n, m = len(c.disturbance), c.loop.plant.n, len(c.loop.sensors)

    # Agreement first: python-control, reference loop, compiled single run and batch.
    ref = compute_metrics(simulate(c.loop, c.disturbance, np.random.default_rng(SEED)))
    pc_run = python_control_loop(c)
    candidates = {
        "python-control": pc_run(),
        "compiled, one run": compute_metrics(simulate_one(c, SEED)),
        "compiled, batch": simulate_batch([c], [SEED, SEED + 1]).as_dicts()[0],
    }
    for name, got in candidates.items():
        for k in CHECKED:
            if not np.isclose(got[k], ref[k], rtol=1e-7):
                sys.exit(f"{name} disagrees with the reference loop on {k}: {got[k]} vs {ref[k]}")

    rows = []
    t_pc, _ = best_of(pc_run, 3)
    rows.append(("python-control interconnect + input_output_response", 1, t_pc))
    t_ref, _ = best_of(lambda: simulate(c.loop, c.disturbance, np.random.default_rng(SEED)), 5)
    rows.append(("plain per-step numpy loop (smartbeam reference)", 1, t_ref))
    t_one, _ = best_of(lambda: simulate_one(c, SEED), 50)
    rows.append(("smartbeam compiled, one run, all signals recorded", 1, t_one))
    if _noise.tables() is None:
        sys.exit("smartbeam_cli._noise cannot reproduce this numpy's normal stream")
    packed = batch._Packed([c])
    draws = (packed.N + 1) * packed.m  # noise draws per run
    for B in (100, 1000, 10_000, 100_000):
        seeds = list(range(B))
        t_b, _ = best_of(lambda seeds=seeds: simulate_batch([c], seeds), 3 if B < 10**5 else 2)
        where = "in the loop" if B * draws >= batch.DRAW_IN_LOOP_FROM else "by numpy"
        rows.append((f"smartbeam batch of {B:,} runs (noise drawn {where})", B, t_b))
    # The baselines' LQG (Kalman filter + LQR) and the paper's loop, alternating, same seeds.
    lqg = case(build(load_scenario(ROOT / "scenarios" / "baselines" / "lqg_fused.yaml")))
    seeds = list(range(10_000))
    simulate_batch([lqg], seeds[:2])  # compile or load its loop before timing
    t_hosm, t_lqg = np.inf, np.inf
    for _ in range(3):
        t_hosm = min(t_hosm, best_of(lambda: simulate_batch([c], seeds), 1)[0])
        t_lqg = min(t_lqg, best_of(lambda: simulate_batch([lqg], seeds), 1)[0])
    rows.append(("HOSM + DSMC batch of 10,000 runs, alternating with the next row", 10_000,
                 t_hosm))
    rows.append(("Kalman filter + LQR (LQG, scenarios/baselines) batch of 10,000 runs",
                 10_000, t_lqg))
    # The same batches with the noise drawn the other way (batch.DRAW_IN_LOOP_FROM chooses;
    # same numbers), alternating: where the threshold lies.
    threshold = batch.DRAW_IN_LOOP_FROM
    for B in (1000, 10_000):
        seeds = list(range(B))
        t = {}
        try:
            for _ in range(2):
                for where, start in (("in the loop", 0), ("by numpy in threads", 10**18)):
                    batch.DRAW_IN_LOOP_FROM = start
                    got = simulate_batch([c], seeds).metrics
                    if where == "in the loop":
                        in_loop = got
                    elif not np.array_equal(got, in_loop, equal_nan=True):
                        sys.exit("noise drawn in the loop and by numpy give different metrics")
                    t[where] = min(t.get(where, np.inf),
                                   best_of(lambda seeds=seeds: simulate_batch([c], seeds), 2)[0])
        finally:
            batch.DRAW_IN_LOOP_FROM = threshold
        for where, seconds in t.items():
            rows.append((f"smartbeam batch of {B:,} runs, noise drawn {where} (forced)", B,
                         seconds))

    # The compiled loop alone, on pre-drawn noise: what the kernel does per core.
    from smartbeam_cli import _kernel as K
    from smartbeam_cli.batch import _Packed

    packed = _Packed([c])
    B = 8192
    blocks = B // K.LANES
    noise = np.random.default_rng(0).standard_normal((blocks, K.LANES, N + 1, m))
    met, st = np.empty((B, len(K.METRICS))), np.empty((B, 3), dtype=np.int64)
    rej = np.zeros((B, m))
    seg = np.empty((B, packed.n_segments))
    args = (np.zeros(blocks, dtype=np.int64), np.arange(blocks) * K.LANES,
            np.full(blocks, K.LANES), *packed.loop_args(), noise,
            np.empty((blocks, _noise.STATE_ROWS, 0), dtype=np.uint64), *_NO_TABLES,
            met, seg, rej, st, *_NO_RECORD)
    run_blocks = packed.kernel(10**12).run_blocks  # the unrolled loop
    t_k, _ = best_of(lambda: run_blocks(*args), 3)
    rows.append((f"compiled loop only, {B:,} runs, noise drawn beforehand", B, t_k))
    # The noise alone, one thread: numpy's generator per run, and smartbeam's copy of it.
    from smartbeam_cli.batch import _draw, _generator_states

    buf = np.empty((B // K.LANES, K.LANES, N + 1, m))
    t_n, _ = best_of(lambda: _draw(range(B), N, m, buf), 2)
    rows.append((f"noise only, numpy default_rng(seed) per run, one thread, {B:,} runs", B, t_n))

    def compiled_noise():
        state = _generator_states(list(range(B)))
        for blk in range(blocks):
            lanes = slice(blk * K.LANES, (blk + 1) * K.LANES)
            # Contiguous states per block, as the engine packs them.
            _noise.fill_normal(np.ascontiguousarray(state[:, lanes]), *_noise.tables(),
                               buf[blk])

    compiled_noise()
    if not np.array_equal(buf[0, 1], np.random.default_rng(1).standard_normal((N + 1, m))):
        sys.exit("smartbeam_cli._noise's stream differs from numpy's")
    t_g, _ = best_of(compiled_noise, 2)
    rows.append((f"noise only, smartbeam's compiled copy, one thread, {B:,} runs", B, t_g))

    # Whole command, process start to exit (compiled code cached by the runs above).
    out = Path(tempfile.mkdtemp(prefix="smartbeam-bench-"))
    cmd = [sys.executable, "-m", "smartbeam_cli", "run", str(SCENARIO), "--out", str(out)]
    t_cmd, _ = best_of(lambda: subprocess.run(cmd, check=True, capture_output=True), 3)
    frf_scenario = ROOT / "scenarios" / "fused_hosm.yaml"
    frf_cmd = [sys.executable, "-m", "smartbeam_cli", "frf", str(frf_scenario), "--points",
               "200", "--out", str(out / "frf")]
    subprocess.run(frf_cmd, check=True, capture_output=True)  # compiles on a fresh install
    t_frf, _ = best_of(lambda: subprocess.run(frf_cmd, check=True, capture_output=True), 3)

    flops = flops_per_step(n, m)
    per_step = sum(flops.values())
    peak = dgemm_flops()
    lines = [
        f"Machine: {os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
        f"python-control {ct.__version__}; numba threads {numba.get_num_threads()}.",
        f"Loop: HOSM + fusion of {m} sensors + DSMC, n = {n}, N = {N} samples per run; "
        f"{per_step} flop per sample-step; BLAS dgemm here: {peak / 1e9:.1f} Gflop/s.",
        "",
        "| engine | runs | s per run | sample-steps/s | x python-control | % of dgemm flop/s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for label, runs, t in rows:
        rate = runs * N / t
        share = "-" if label.startswith("noise") else f"{100 * rate * per_step / peak:.2g}"
        lines.append(f"| {label} | {runs:,} | {t / runs:.3g} | {rate:.3g} | "
                     f"{t_pc / (t / runs):,.0f} | {share} |")
    lines += ["", f"`smartbeam run {SCENARIO.relative_to(ROOT)}`, process start to exit: "
              f"{t_cmd:.2f} s (best of 3).",
              f"`smartbeam frf {frf_scenario.relative_to(ROOT)} --points 200` (stepped sine, "
              f"open and closed loop, 2 x 200 runs + the resonance zoom), process start to exit: "
              f"{t_frf:.2f} s (best of 3), {t_frf / t_cmd:.1f}x the run above.",
              "", "Operations counted per sample-step:", ""]
    lines += [f"- {k}: {v}" for k, v in flops.items()]
    if opts.against != "none":
        lines += against(opts.against)
    text = "\n".join(lines) + "\n"
    print(text)
    last_run = Path(__file__).parent / "last_run.md"
    # Keep the start-up section that bench_startup.py writes.
    old = last_run.read_text() if last_run.exists() else ""
    startup = old[old.index("## Start-up"):] if "## Start-up" in old else ""
    last_run.write_text(text + ("\n" + startup if startup else ""))


if __name__ == "__main__":
    main()
