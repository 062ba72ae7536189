"""The compiled batch engine against the plain reference loop (engine.simulate)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from smartbeam_cli import batch
from smartbeam_cli.batch import METRICS, simulate_batch, simulate_one
from smartbeam_cli.engine import simulate
from smartbeam_cli.errors import SimulationError
from smartbeam_cli.experiment import build, case
from smartbeam_cli.metrics import compute_metrics
from smartbeam_cli.scenario import load_scenario

from .conftest import SCENARIOS

SCENARIO = "scenarios/paper/hosm_fused.yaml"
SIGNALS = ("x", "x_hat", "y", "y_hat", "y_meas", "z", "u", "s", "d_hat", "innovation")


def case_for(*overrides):
    return case(build(load_scenario(SCENARIO, list(overrides))))


def reference(case, seed):
    return simulate(case.loop, case.disturbance, np.random.default_rng(seed), case.x0,
                    case.x_hat0, case.state_bound, case.segments)


def assert_signals_agree(ref, fast, rtol=1e-9):
    for name in SIGNALS:
        a, b = getattr(ref, name), getattr(fast, name)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        if np.all(np.isnan(a)):
            continue
        scale = max(np.nanmax(np.abs(a)), 1e-300)
        assert np.nanmax(np.abs(a - b)) <= rtol * scale, name


def assert_metrics_agree(expected: dict, got: dict, rtol=1e-9):
    assert set(got) == set(expected) and set(METRICS) <= set(expected)
    for name in expected:
        e, g = expected[name], got[name]
        if np.isnan(e):
            assert np.isnan(g), name
        else:
            assert g == pytest.approx(e, rel=rtol, abs=1e-300), name


# Variants of every registered kind: each variant is a branch of its compiled step
# (form, measurement, disturbance model, feed-forward). A kind registered without
# variants fails test_every_registered_kind_has_variants, so a new kind is covered
# the moment it is registered. Each observer variant runs with one controller and
# each controller variant with one observer (plus the input and feed-forward pairs
# that need each other), so that the cases grow as the sum, not the product, of the
# variants.
OBSERVER_VARIANTS = {
    "hosm": {"hosm": ["observer.kind=hosm"],
             "hosm_rho": ["observer.kind=hosm", "observer.rho=0.3"]},
    "luenberger": {"luenberger": ["observer={kind: luenberger, poles: [0.3, 0.8, -0.3, -0.8]}"]},
    "kalman": {
        "kalman": ["observer={kind: kalman}"],
        "kalman_prediction": ["observer={kind: kalman, form: prediction, state_variance: 1e-6}"],
        "kalman_vector": ["observer={kind: kalman, measurement: vector}"],
        "kalman_walk": ["observer={kind: kalman, disturbance: random_walk, "
                        "disturbance_variance: 1e-4}"],
        "kalman_sine_vector_prediction": [
            "observer={kind: kalman, disturbance: sinusoid, frequency: 30.4, form: prediction, "
            "disturbance_variance: 1e-6, measurement: vector}"],
    },
}
CONTROLLER_VARIANTS = {
    "none": {"open": ["controller={kind: none}"]},
    "dsmc": {"ff_none": ["controller.feedforward=none"],
             "ff_measured": ["controller.feedforward=measured"],
             "ff_estimated": ["controller.feedforward=estimated"]},
    "lqr": {"lqr": ["controller={kind: lqr, r: 1e-3}"],
            "lqr_measured": ["controller={kind: lqr, q_state: 1e-3, r: 1e-3, "
                             "feedforward: measured}"],
            "lqr_estimated": ["controller={kind: lqr, r: 1e-3, feedforward: estimated}"]},
    "state_feedback": {"gain": ["controller={kind: state_feedback, gain: [0.5, 0.1, 0.0, 0.2]}"]},
}
INPUTS = {"fused": ["fusion.enabled=true"],
          "single": ["fusion={enabled: false, sensor: sensor_II}"]}
OBSERVER_SETS = {v: o for kind in OBSERVER_VARIANTS.values() for v, o in kind.items()}
CONTROLLER_SETS = {v: c for kind in CONTROLLER_VARIANTS.values() for v, c in kind.items()}
ESTIMATING = ("hosm", "hosm_rho", "kalman_walk", "kalman_sine_vector_prediction")


def _combos():
    combos = [(o, "fused", "ff_none") for o in OBSERVER_SETS]
    combos += [("hosm", "fused", c) for c in CONTROLLER_SETS if c != "ff_none"]
    combos += [(o, "single", c) for o in ("hosm", "luenberger", "kalman")
               for c in ("ff_none", "open")]
    combos += [(o, "fused", c) for o in ESTIMATING[2:] for c in ("ff_estimated",
                                                                  "lqr_estimated")]
    return combos


COMBOS = _combos()

# The hardware blocks (actuation, converter, each fault kind, gating), each with the paper's
# HOSM + DSMC and with a Kalman filter. A quantised HOSM + DSMC loop is chaotic (the
# reference loop alone, its fusion weights changed by 1e-15, ends percent apart:
# docs/what-is-simulated.md), so the converter runs with the LQR, where reference and
# compiled agree to 1e-15.
FAULTS = {
    "bias": "{kind: bias, start: 3, duration: 7, value: 0.05}",
    "drift": "{kind: drift, start: 1, duration: 2, rate: 0.01}",
    "stuck": "{kind: stuck, start: 2, duration: 1}",
    "dropout": "{kind: dropout, start: 4, duration: 2}",
    "noise_burst": "{kind: noise_burst, start: 6, duration: 1, factor: 50}",
}
HARDWARE = {
    "limits": ["controller.limits={u_max: 0.5, slew_rate: 50}"],
    "delay": ["loop.delay=1"],  # 2 samples destabilise HOSM + DSMC (x reaches 1e41)
    "limits_delay": ["controller.limits={u_max: 1.0}", "loop.delay=1"],
    "adc": ["sensors.0.adc={bits: 12, range: 1}", "sensors.1.adc={bits: 10, range: 0.02}",
            "controller={kind: lqr, r: 1e-3}"],
    **{f"fault_{k}": [f"sensors.0.faults=[{v}]"] for k, v in FAULTS.items()},
    "all_dropped": ["sensors.0.faults=[{kind: dropout, start: 4, duration: 2}]",
                    "sensors.1.faults=[{kind: dropout, start: 5, duration: 2}]"],
    "gating": ["sensors.0.faults=[{kind: bias, start: 3, duration: 7, value: 0.05}]",
               "fusion.gating={threshold: 25}"],
}
HARDWARE_OBSERVERS = {"hosm": [], "kalman_vector_walk": [
    "observer={kind: kalman, measurement: vector, disturbance: random_walk, "
    "disturbance_variance: 1e-4}"]}


def test_every_fault_kind_has_a_variant():
    from smartbeam_cli.faults import KINDS

    assert set(FAULTS) == set(KINDS)


@pytest.mark.parametrize("obs", HARDWARE_OBSERVERS)
@pytest.mark.parametrize("hw", HARDWARE)
def test_compiled_loop_matches_reference_with_hardware(hw, obs):
    case = case_for(*HARDWARE_OBSERVERS[obs], *HARDWARE[hw])
    ref = reference(case, seed=7)
    fast = simulate_one(case, seed=7)
    assert_signals_agree(ref, fast)
    np.testing.assert_allclose(fast.u_command, ref.u_command, rtol=0,
                               atol=1e-9 * np.max(np.abs(ref.u_command)))
    expected = compute_metrics(ref)
    assert_metrics_agree(expected, compute_metrics(fast))
    assert_metrics_agree(expected, simulate_batch([case], [7]).as_dicts()[0])


def test_every_registered_kind_has_variants():
    from smartbeam_cli.controllers import CONTROLLERS
    from smartbeam_cli.observers import OBSERVERS

    assert set(OBSERVER_VARIANTS) == set(OBSERVERS)
    assert set(CONTROLLER_VARIANTS) == set(CONTROLLERS)
    for variants in (OBSERVER_SETS, CONTROLLER_SETS):
        assert all(any(v == c[k] for c in COMBOS for k in range(3)) for v in variants)


@pytest.mark.parametrize(("obs", "inp", "ctrl"), COMBOS)
def test_compiled_loop_matches_reference_on_every_block(obs, inp, ctrl):
    case = case_for(*OBSERVER_SETS[obs], *INPUTS[inp], *CONTROLLER_SETS[ctrl])
    ref = reference(case, seed=7)
    fast = simulate_one(case, seed=7)
    assert_signals_agree(ref, fast)
    expected = compute_metrics(ref)
    assert_metrics_agree(expected, compute_metrics(fast))
    assert_metrics_agree(expected, simulate_batch([case], [7]).as_dicts()[0])


def _unrolled_and_looped(case, seed=7):
    """One recorded run and a 70-run batch of ``case`` through each of the two loops."""
    from smartbeam_cli import _kernel as K

    out = []
    for unrolled in (True, False):
        kernel = K.kernel(*batch._shape(case)[:2], *batch._shape(case)[3:], unrolled=unrolled)
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(batch, "kernel_for", lambda *a, k=kernel: k)
            out.append((simulate_one(case, seed), simulate_batch([case], range(70)).metrics))
    return out


def _assert_bit_identical(case):
    (one_u, many_u), (one_l, many_l) = _unrolled_and_looped(case)
    for name in SIGNALS:
        np.testing.assert_array_equal(getattr(one_u, name), getattr(one_l, name), err_msg=name)
    np.testing.assert_array_equal(many_u, many_l)


def test_the_unrolled_loop_gives_the_looped_loops_numbers_bit_for_bit():
    """kernel_for chooses between the two by the work and the cache, so they must agree
    bit for bit: the paper's loop, with a 12-bit converter (a quantiser would amplify any
    last-bit difference) and gating. Every other shape: the extended suite."""
    _assert_bit_identical(case_for(*HARDWARE["adc"]))
    _assert_bit_identical(case_for(*HARDWARE["gating"]))


@pytest.mark.extended
@pytest.mark.parametrize(("obs", "inp", "ctrl"), COMBOS)
def test_the_unrolled_loop_is_bit_identical_on_every_block(obs, inp, ctrl):
    _assert_bit_identical(case_for(*OBSERVER_SETS[obs], *INPUTS[inp], *CONTROLLER_SETS[ctrl]))


@pytest.mark.extended
@pytest.mark.parametrize("obs", HARDWARE_OBSERVERS)
@pytest.mark.parametrize("hw", HARDWARE)
def test_the_unrolled_loop_is_bit_identical_with_hardware(hw, obs):
    _assert_bit_identical(case_for(*HARDWARE_OBSERVERS[obs], *HARDWARE[hw]))


def test_kernel_for_chooses_the_loop_that_waits_least(tmp_path, monkeypatch):
    from smartbeam_cli import _kernel as K
    from smartbeam_cli import cache

    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(tmp_path))
    shape = (4, 2, 6, 2)  # a vector Kalman filter with a disturbance model
    looped, unrolled = K.kernel(*shape, unrolled=False), K.kernel(*shape)
    assert looped is not unrolled
    # Nothing compiled: the unrolled loop, the quicker to compile; remembered.
    assert batch.kernel_for(*shape, 1) is unrolled
    assert cache.marked("kernel", batch._kernel_key(shape))
    # The looped loop is compiled once a beam of 12 states ran: a small run of a new shape
    # takes it; a large one, or a shape whose unrolled loop is compiled, the unrolled.
    assert batch.kernel_for(12, 2, 12, 1, 1) is K.kernel(12, 2, 12, 1)
    assert cache.marked("kernel", batch._kernel_key(None))
    assert batch.kernel_for(4, 2, 4, 2, batch.UNROLL_WORK - 1) is K.kernel(4, 2, 4, 2,
                                                                            unrolled=False)
    assert not cache.marked("kernel", batch._kernel_key((4, 2, 4, 2)))
    assert batch.kernel_for(*shape, 1) is unrolled
    assert batch.kernel_for(4, 2, 4, 2, batch.UNROLL_WORK) is K.kernel(4, 2, 4, 2)
    assert batch.kernel_for(4, 2, 4, 2, 1) is K.kernel(4, 2, 4, 2)
    # Another _kernel.py (numba's cache of it is then stale) forgets what was compiled.
    src = os.stat(K.__file__)
    real = batch._kernel_key
    assert real(shape)["source"] == [src.st_mtime_ns, src.st_size]
    monkeypatch.setattr(batch, "_kernel_key", lambda *a: {**real(*a), "source": [0, 0]})
    assert not cache.marked("kernel", batch._kernel_key(shape))
    monkeypatch.setattr(batch, "_kernel_key", real)
    # With the cache off nothing is remembered: the unrolled loop.
    monkeypatch.setenv("SMARTBEAM_NO_CACHE", "1")
    assert batch.kernel_for(4, 2, 8, 1, 1) is K.kernel(4, 2, 8, 1)


def test_noise_free_hosm_matches_reference_to_machine_precision():
    # Without noise the HOSM estimate is exact to ~1e-15: a strict check of the ST branch.
    case = case_for("sensors.0.variance=1e-30", "sensors.1.variance=1e-30")
    ref, fast = reference(case, 0), simulate_one(case, 0)
    assert_signals_agree(ref, fast, rtol=1e-12)
    assert np.max(np.abs(fast.x_hat - fast.x)) < 1e-10


def test_batch_runs_equal_single_runs_whatever_the_batch():
    cases = [case_for(), case_for("observer={kind: luenberger, poles: [0.3, 0.8, -0.3, -0.8]}"),
             case_for("excitation.0.amplitude=0.2", "sensors.0.variance=0.001")]
    seeds = [5, 11, 5, 2**31 + 3, 11, 0]
    index = [0, 1, 2, 0, 0, 1]
    got = simulate_batch(cases, seeds, index).metrics
    for b, (seed, j) in enumerate(zip(seeds, index, strict=True)):
        alone = simulate_batch([cases[j]], [seed]).metrics[0]
        np.testing.assert_array_equal(got[b], alone)  # bit for bit, not only to 1e-12
    # Same loop, same seed: same numbers; same loop, other seed: other numbers.
    np.testing.assert_array_equal(got[0], simulate_batch([cases[0]], [5]).metrics[0])
    assert got[0, 0] != got[3, 0]


def test_blocks_and_chunks_do_not_change_the_numbers(monkeypatch):
    # 150 runs of two loops, interleaved: several lane blocks per loop, a partial
    # last block, and (with small chunks) several kernel calls, double-buffered where
    # numpy draws the noise; and the loop drawing its own noise, as large batches do.
    cases = [case_for(), case_for("fusion={enabled: false, sensor: sensor_I}")]
    seeds = list(range(150))
    index = [b % 2 for b in seeds]
    assert len(seeds) // 2 > batch.K.LANES  # each loop fills one block and part of another
    assert 150 * 1001 * 2 < batch.DRAW_IN_LOOP_FROM  # numpy draws this batch's noise
    whole = simulate_batch(cases, seeds, index).metrics
    monkeypatch.setattr(batch, "CHUNK", 40)
    np.testing.assert_array_equal(simulate_batch(cases, seeds, index, jobs=2).metrics, whole)
    monkeypatch.setattr(batch, "DRAW_IN_LOOP_FROM", 0)  # the loop draws it
    assert batch._noise.tables() is not None
    np.testing.assert_array_equal(simulate_batch(cases, seeds, index, jobs=2).metrics, whole)
    monkeypatch.setattr(batch, "CHUNK", 1024)
    np.testing.assert_array_equal(simulate_batch(cases, seeds, index).metrics, whole)
    for b in (0, 77, 149):
        np.testing.assert_array_equal(whole[b], simulate_batch([cases[index[b]]], [b]).metrics[0])


def test_failed_run_is_reported_and_others_are_unaffected():
    good = case_for()
    bad = case_for("plant.state_bound=0.01")
    with pytest.raises(SimulationError) as ref_error:
        reference(bad, 3)
    result = simulate_batch([good, bad], [3, 3, 4], [0, 1, 0])
    assert result.failed_sample[0] == -1 and result.messages[0] is None
    assert result.messages[1] == ref_error.value.reason
    assert np.all(np.isnan(result.metrics[1]))
    np.testing.assert_array_equal(result.metrics[0], simulate_batch([good], [3]).metrics[0])
    with pytest.raises(SimulationError, match=r"sample \d+ \(t = .* s\): .* exceeds the bound"):
        simulate_one(bad, 3)


def test_loops_of_different_shape_run_in_one_batch_as_alone():
    # Different lengths and observer shapes (a vector filter, a disturbance model) each
    # run through their own compiled loop; the merged batch keeps the caller's order.
    cases = [case_for(), case_for("excitation.0.duration=1.0"),
             case_for("observer={kind: kalman, measurement: vector}"),
             case_for("observer={kind: kalman, disturbance: random_walk, "
                      "disturbance_variance: 1e-4}")]
    index = [3, 0, 2, 1, 0]
    seeds = [5, 6, 7, 8, 9]
    mixed = simulate_batch(cases, seeds, index)
    for b, (j, seed) in enumerate(zip(index, seeds, strict=True)):
        alone = simulate_batch([cases[j]], [seed])
        row = [mixed.names.index(name) for name in alone.names]
        np.testing.assert_array_equal(mixed.metrics[b, row], alone.metrics[0])


def test_run_command_engines_agree(tmp_path):
    import json

    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    docs = {}
    for engine in ("compiled", "reference"):
        out = tmp_path / engine
        r = CliRunner().invoke(app, ["run", SCENARIO, "--out", str(out), "--engine", engine])
        assert r.exit_code == 0, r.output
        docs[engine] = json.loads((out / "hosm_fused" / "metrics.json").read_text())["metrics"]
    assert_metrics_agree(docs["reference"], docs["compiled"])
    r = CliRunner().invoke(app, ["run", SCENARIO, "--out", str(tmp_path), "--engine", "fast"])
    assert r.exit_code == 2 and "'fast' is not one of 'auto', 'compiled', 'reference'" in r.output


def test_product_pairs_every_case_with_every_seed():
    from smartbeam_cli.batch import simulate_product

    cases = [case_for(), case_for("observer.lam=10")]
    got = simulate_product(cases, [3, 8]).metrics
    for j in range(2):
        for r, seed in enumerate([3, 8]):
            np.testing.assert_array_equal(got[2 * j + r],
                                          simulate_batch([cases[j]], [seed]).metrics[0])


def test_compiled_loop_is_loaded_from_numbas_cache_in_a_new_process():
    # A loop compiled in one process is reused by the next (a kernel that numba cannot
    # cache compiles again at every start: 15-18 s before the first batch). prepare()
    # loads it, and the batch after it neither compiles nor loads it again.
    script = (
        "from smartbeam_cli import _kernel\n"
        "from smartbeam_cli.batch import prepare, simulate_batch\n"
        "from smartbeam_cli.experiment import build, case\n"
        "from smartbeam_cli.scenario import load_scenario\n"
        f"c = case(build(load_scenario({str(SCENARIOS / 'fused_hosm.yaml')!r})))\n"
        "def stats():\n"
        "    s = _kernel.run_lanes.stats\n"
        "    print(sum(s.cache_misses.values()), sum(s.cache_hits.values()))\n"
        "prepare(c)\n"
        "stats()\n"
        "simulate_batch([c], list(range(70)))\n"
        "stats()\n")
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           check=True) for _ in range(2)]
    after_prepare, after_batch = runs[1].stdout.split("\n")[:2]
    assert after_prepare.split() == ["0", "1"], runs[1].stdout
    assert after_batch.split() == ["0", "1"], runs[1].stdout


ROOT = Path(__file__).resolve().parents[1]
_LOCKED = """
import sys, time
from pathlib import Path
from smartbeam_cli._kernel import _held
log = Path(sys.argv[2])
with _held(sys.argv[1]):
    with log.open("a") as fh:
        fh.write(sys.argv[3] + " in\\n")
    time.sleep(float(sys.argv[4]))
    with log.open("a") as fh:
        fh.write(sys.argv[3] + " out\\n")
"""


def test_the_compile_lock_lets_one_process_in_at_a_time(tmp_path):
    """Two processes on one lock file: the second enters only after the first left (the
    lock each loop's first call holds while it compiles, or loads, run_lanes)."""
    import time

    lock, log = tmp_path / "k.lock", tmp_path / "log"
    first = subprocess.Popen([sys.executable, "-c", _LOCKED, lock, log, "A", "1.0"],
                             cwd=ROOT)
    while not log.exists():
        time.sleep(0.01)
    second = subprocess.Popen([sys.executable, "-c", _LOCKED, lock, log, "B", "0"], cwd=ROOT)
    assert first.wait(60) == 0 and second.wait(60) == 0
    assert log.read_text().split("\n")[:4] == ["A in", "A out", "B in", "B out"]


_FIRST_USE = """
import sys
from smartbeam_cli import _kernel as K
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario
sys.stdin.read()  # both processes start the loop together
simulate_one(case(build(load_scenario(sys.argv[1]))), 1)
print(sum(K.run_lanes.stats.cache_misses.values()), sum(K.run_lanes.stats.cache_hits.values()))
"""


@pytest.mark.extended
def test_two_processes_on_a_fresh_cache_compile_the_loop_once(tmp_path):
    """A fresh numba cache, two processes wanting the same loop at once: one compiles it
    (a cache miss), the other waits for the lock and loads it (a hit)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
           "SMARTBEAM_CACHE_DIR": str(tmp_path / "smartbeam"), "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-c", _FIRST_USE,
                               str(ROOT / "scenarios" / "fused_hosm.yaml")], cwd=ROOT, env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    for p in procs:
        p.stdin.close()
    outs = []
    for p in procs:
        with p.stdout:
            outs.append(p.stdout.read())
    assert all(p.wait(600) == 0 for p in procs)
    assert sorted(tuple(map(int, o.split())) for o in outs) == [(0, 1), (1, 0)]


@pytest.mark.parametrize(("obs", "inp", "ctrl"), COMBOS)
def test_every_block_packs_to_the_one_argument_layout_the_loop_is_compiled_for(obs, inp,
                                                                               ctrl):
    """C-ordered arrays whatever the block built: numba compiles run_lanes once per
    argument layout, and a Fortran-ordered gain (a transpose) cost a second compile."""
    packed = batch._Packed([case_for(*OBSERVER_SETS[obs], *INPUTS[inp],
                                     *CONTROLLER_SETS[ctrl])])
    for name, value in zip(batch.K.LOOP_ARGS, packed.loop_args(), strict=True):
        assert value.flags.c_contiguous, name


@pytest.mark.parametrize("ends", [(500, 999), (500, 500, 1000), (0, 1000), (600, 400, 1000)])
def test_segment_ends_that_do_not_cover_the_samples_are_refused(ends):
    """The excitation segments must end at N, each after the one before, the first
    after sample 0 (here N = 1000): anything else is refused before the loop runs."""
    import dataclasses

    from smartbeam_cli.errors import DesignError

    c = case(build(load_scenario(SCENARIOS / "paper" / "hosm_fused.yaml")))
    assert len(c.disturbance) == 1000
    simulate_batch([dataclasses.replace(c, segment_ends=(400, 1000))], [1])  # covers them
    with pytest.raises(DesignError, match="do not cover the 1000 samples"):
        simulate_batch([dataclasses.replace(c, segment_ends=ends)], [1])
