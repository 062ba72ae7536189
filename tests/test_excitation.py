"""Excitation kinds: their samples against independent measures, and runs that use them."""

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli.batch import simulate_batch, simulate_one
from smartbeam_cli.cli import app
from smartbeam_cli.engine import simulate
from smartbeam_cli.excitation import Chirp, FileSignal, RandomNoise, Schedule, Segment
from smartbeam_cli.experiment import build, case
from smartbeam_cli.metrics import compute_metrics
from smartbeam_cli.scenario import load_scenario, scenario_from_dict
from tests.conftest import SCENARIOS

TAU = 0.01
BASE = yaml.safe_load((SCENARIOS / "fused_hosm.yaml").read_text())


def zero_crossings(t, x):
    """Times where x changes sign, by linear interpolation between samples."""
    i = np.flatnonzero(np.signbit(x[:-1]) != np.signbit(x[1:]))
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_instantaneous_frequency_from_its_zero_crossings(method):
    seg = Chirp(duration=20.0, f0=1.0, f1=20.0, amplitude=0.3, method=method)
    tau = 1e-4  # fine sampling: crossings located to ~1e-9 s
    d = seg.signal(tau)
    t = np.arange(len(d)) * tau
    assert d[0] == pytest.approx(0.0, abs=1e-12)  # starts as a sine
    assert np.max(np.abs(d)) == pytest.approx(0.3, rel=1e-6)
    zc = zero_crossings(t, d)
    mid, half_period = 0.5 * (zc[1:] + zc[:-1]), np.diff(zc)
    measured = 0.5 / half_period
    expected = (1.0 + 19.0 * mid / 20.0 if method == "linear"
                else 1.0 * 20.0 ** (mid / 20.0))
    np.testing.assert_allclose(measured, expected, rtol=2e-3)
    np.testing.assert_allclose(seg.instantaneous_frequency(mid), expected, rtol=1e-12)


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
@pytest.mark.parametrize(("f0", "f1"), [(20.0, 1.0), (1.0, 20.0)])
def test_a_chirps_rate_bound_holds_downward_as_upward(method, f0, f1):
    """The bound on |dd/dt| (Eq. 11's check) against the sampled signal's own slope: a
    downward chirp starts at its highest frequency, so the bound is 2 pi f0 A there."""
    seg = Chirp(duration=4.0, f0=f0, f1=f1, amplitude=0.3, method=method)
    tau = 1e-5  # the central difference's error is ~(2 pi f tau)^2 / 6 = 1e-5 relative
    d = seg.signal(tau)
    slope = np.abs(np.diff(d)) / tau
    bound = 2 * np.pi * max(f0, f1) * 0.3
    assert seg.rate_bound(tau) == pytest.approx(bound, rel=1e-12)
    assert np.max(slope) <= bound * (1 + 1e-9)
    # Reached where the frequency is highest (the start of a downward chirp, the end of an
    # upward one): within the frequency's change over the last period (2 % for the
    # logarithmic sweep's last 0.05 s).
    assert np.max(slope) == pytest.approx(bound, rel=2e-2)
    top = np.argmax(slope) * tau
    assert (top < 0.1) if f0 > f1 else (top > 3.9)
    # The scenario's check takes the same bound from the segment.
    sched = Schedule([seg])
    assert sched.rate_bound(tau) == pytest.approx(bound, rel=1e-12)


def test_random_segment_has_its_rms_and_no_power_outside_its_band():
    seg = RandomNoise(duration=20.0, rms=0.25, band=(4.0, 12.0), seed=7)
    d = seg.signal(TAU)
    assert len(d) == 2000
    assert np.sqrt(np.mean(d**2)) == pytest.approx(0.25, rel=1e-12)
    power = np.abs(np.fft.rfft(d)) ** 2
    f = np.fft.rfftfreq(len(d), TAU)
    inside = (f >= 4.0) & (f <= 12.0)
    assert power[~inside].sum() < 1e-24 * power.sum()
    # Spread over the band, not a line: every 2 Hz of it holds some of the power.
    for lo in (4, 6, 8, 10):
        assert power[(f >= lo) & (f < lo + 2)].sum() > 0.05 * power.sum()
    # Gaussian: the kurtosis of band-limited Gaussian noise is near 3.
    k = np.mean(d**4) / np.mean(d**2) ** 2
    assert 2.6 < k < 3.4
    np.testing.assert_array_equal(d, RandomNoise(20.0, 0.25, (4.0, 12.0), 7).signal(TAU))
    assert not np.array_equal(d, RandomNoise(20.0, 0.25, (4.0, 12.0), 8).signal(TAU))


def test_file_segment_interpolates_linearly_onto_the_sample_grid(tmp_path):
    # Irregular times of a piecewise-linear drive: interpolation is exact.
    t = np.array([0.2, 0.23, 0.3, 0.5, 0.8, 1.3])
    v = np.array([0.0, 0.3, -0.1, 0.5, 0.5, -1.0])
    path = tmp_path / "drive.csv"
    path.write_text("time,volts\n" + "".join(f"{a},{b}\n" for a, b in zip(t, v, strict=True)))
    seg = FileSignal(path, "volts", "time")
    d = seg.signal(TAU)
    assert len(d) == 111  # 0.2 .. 1.3 s inclusive at 10 ms
    grid = 0.2 + np.arange(111) * TAU
    for k in (0, 3, 10, 30, 110):  # by hand: the segment around grid[k]
        j = np.searchsorted(t, grid[k], side="right") - 1
        j = min(j, len(t) - 2)
        want = v[j] + (v[j + 1] - v[j]) * (grid[k] - t[j]) / (t[j + 1] - t[j])
        assert d[k] == pytest.approx(want, abs=1e-12)
    assert len(FileSignal(path, "volts", "time", duration=0.5).signal(TAU)) == 50


def test_impulse_and_step_samples():
    d = Schedule([Segment("impulse", 0.0, 2.0), Segment("zero", 0.05),
                  Segment("step", 0.03, -1.5)]).signal(TAU)
    np.testing.assert_array_equal(d, [2.0, 0, 0, 0, 0, 0, -1.5, -1.5, -1.5])


def scenario_with(excitation, tmp_path=None, **top):
    raw = yaml.safe_load(yaml.safe_dump(BASE))
    raw["excitation"] = excitation
    raw.update(top)
    source = str(tmp_path / "case.yaml") if tmp_path else "<scenario>"
    if tmp_path:
        (tmp_path / "case.yaml").write_text(yaml.safe_dump(raw))
    return scenario_from_dict(raw, source=source)


NEW_KINDS = [
    [{"kind": "chirp", "f0": 2, "f1": 35, "amplitude": 0.3, "duration": 6.0}],
    [{"kind": "random", "rms": 0.2, "band": [3, 40], "duration": 5.0}],
    [{"kind": "impulse", "amplitude": 5.0}, {"kind": "zero", "duration": 4.0}],
    [{"kind": "step", "amplitude": 0.2, "duration": 3.0}],
]


@pytest.mark.parametrize("excitation", NEW_KINDS, ids=["chirp", "random", "impulse", "step"])
def test_new_kinds_run_alike_in_both_engines_and_in_batches(excitation):
    c = case(build(scenario_with(excitation)))
    ref = compute_metrics(simulate(c.loop, c.disturbance, np.random.default_rng(4), c.x0,
                                   c.x_hat0, c.state_bound, c.segments))
    one = compute_metrics(simulate_one(c, 4))
    batch = simulate_batch([c], [9, 4]).as_dicts()[1]
    for name, value in ref.items():
        assert one[name] == pytest.approx(value, rel=1e-9, nan_ok=True), name
        assert batch[name] == pytest.approx(value, rel=1e-9, nan_ok=True), name


def test_random_drive_follows_the_scenario_seed_not_the_noise_seed():
    spec = [{"kind": "random", "rms": 0.2, "band": [3, 40], "duration": 2.0}]
    a = build(scenario_with(spec)).disturbance
    np.testing.assert_array_equal(a, build(scenario_with(spec)).disturbance)
    assert not np.array_equal(a, build(scenario_with(spec, seed=2)).disturbance)
    explicit = build(scenario_with([{**spec[0], "seed": 11}])).disturbance
    np.testing.assert_array_equal(explicit, RandomNoise(2.0, 0.2, (3, 40), 11).signal(TAU))
    # Two random segments of one scenario are independent streams.
    two = build(scenario_with(spec * 2)).disturbance
    assert not np.array_equal(two[:200], two[200:])
    # The sensor noise of a run never sees the drive's stream: the drive is its own.
    c = case(build(scenario_with(spec)))
    r1, r2 = simulate_one(c, 1), simulate_one(c, 2)
    np.testing.assert_array_equal(r1.d, r2.d)


def test_file_paths_are_relative_to_the_scenario_file(tmp_path, monkeypatch):
    (tmp_path / "drive.csv").write_text("t,v\n0,0\n2,1\n")
    spec = [{"kind": "file", "path": "drive.csv", "column": "v", "time_column": "t"}]
    sc = scenario_with(spec, tmp_path)
    monkeypatch.chdir("/")
    e = build(load_scenario(tmp_path / "case.yaml"))
    assert len(e.disturbance) == 201 and e.disturbance[-1] == pytest.approx(1.0)
    assert sc.excitation[0].path == str(tmp_path / "drive.csv")


def test_run_with_a_chirp_from_the_cli(tmp_path):
    scenario_with([{"kind": "chirp", "f0": 1, "f1": 40, "amplitude": 0.2, "duration": 4.0,
                    "method": "logarithmic"}], tmp_path)
    res = CliRunner().invoke(app, ["run", str(tmp_path / "case.yaml"), "--out",
                                   str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "segment_0_attenuation_db" in res.stdout
