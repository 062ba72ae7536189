"""Every class of bad input and the exact message it gets; generates docs/bad-input.md.

Each case is run through the CLI. The test checks what every error must have (exit 2,
one line, the file, the key, no traceback, nothing written) and that docs/bad-input.md
shows exactly these messages. After changing a message, regenerate the page with
``SMARTBEAM_REGENERATE_DOCS=1 python -m pytest tests/test_error_catalogue.py``.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli.cli import app

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "bad-input.md"
BASE = yaml.safe_load((ROOT / "scenarios" / "fused_hosm.yaml").read_text())


def edited(edit):
    def make(tmp):
        raw = yaml.safe_load(yaml.safe_dump(BASE))
        edit(raw)
        (tmp / "case.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return make


def text(content: bytes | str):
    def make(tmp):
        data = content.encode() if isinstance(content, str) else content
        (tmp / "case.yaml").write_bytes(data)
    return make


def base(tmp):
    edited(lambda r: None)(tmp)


def out_is_a_file(tmp):
    base(tmp)
    (tmp / "out").write_text("not a folder")


def text_base(change):
    def make(tmp):
        (tmp / "case.yaml").write_text(change((ROOT / "scenarios" / "fused_hosm.yaml")
                                              .read_text()))
    return make


def fifo(tmp):
    os.mkfifo(tmp / "case.yaml")


def dev_zero(tmp):
    (tmp / "case.yaml").symlink_to("/dev/zero")


def markup_path(tmp):
    raw = yaml.safe_load(yaml.safe_dump(BASE))
    raw["observer"]["lamda"] = 3
    (tmp / "y[red].yaml").write_text(yaml.safe_dump(raw))


def provenance(change):
    def make(tmp):
        base(tmp)
        CliRunner().invoke(app, ["run", "case.yaml", "--out", "first"])
        doc = json.loads((tmp / "first" / "fused_hosm" / "metrics.json").read_text())
        change(doc["provenance"])
        (tmp / "metrics.json").write_text(json.dumps(doc))
        import shutil

        shutil.rmtree(tmp / "first")
    return make


def provenance_text(change):
    def make(tmp):
        provenance(lambda p: None)(tmp)
        (tmp / "metrics.json").write_text(change((tmp / "metrics.json").read_text()))
    return make


def fifo_drive(tmp):
    os.mkfifo(tmp / "drive.csv")
    edited(seg_file("drive.csv"))(tmp)


def metrics_json(tmp):
    (tmp / "metrics.json").write_text('{"metrics": {}}')


def sub(key, i, field, value):
    def edit(raw):
        raw[key][i][field] = value
    return edit


def seg(i, **spec):
    def edit(raw):
        raw["excitation"][i] = spec
    return edit


def seg_file(path, column="v", duration=None):
    spec = {"kind": "file", "path": path, "column": column, "time_column": "t"}
    if duration is not None:
        spec["duration"] = duration
    return seg(1, **spec)


def with_csv(content, edit):
    def make(tmp):
        (tmp / "drive.csv").write_text(content)
        edited(edit)(tmp)
    return make


def set_(path, value):
    def edit(raw):
        node = raw
        parts = path.split(".")
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        node[parts[-1]] = value
    return edit


# (class of bad input, what the user did, setup, command) ; errors exit 2, warnings 0.
CASES = [
    ("missing file", "`run nope.yaml`", None, ["run", "nope.yaml"]),
    ("not UTF-8", "a Latin-1 byte in the file", text(b"name: caf\xe9\n"),
     ["validate", "case.yaml"]),
    ("malformed YAML", "an unclosed bracket", text("name: x\nsensors: [\n"),
     ["validate", "case.yaml"]),
    ("not a mapping", "the file is a list", text("- 1\n- 2\n"), ["validate", "case.yaml"]),
    ("unknown key", "`lamda:` for `lam:`", edited(lambda r: r["observer"].update(lamda=3)),
     ["validate", "case.yaml"]),
    ("missing key", "no `tau:`", edited(lambda r: r["plant"].pop("tau")),
     ["validate", "case.yaml"]),
    ("wrong type", "`W: four`", edited(set_("observer.W", "four")), ["validate", "case.yaml"]),
    ("several errors", "both of the above", edited(lambda r: (r["observer"].update(W="four"),
                                                            r["observer"].update(lamda=3))),
     ["validate", "case.yaml"]),
    ("impossible value", "a negative variance", edited(sub("sensors", 0, "variance", -1)),
     ["validate", "case.yaml"]),
    ("non-finite number", "`A22s: .nan`", edited(set_("observer.A22s", float("nan"))),
     ["validate", "case.yaml"]),
    ("unknown choice", "`kind: particle`", edited(set_("observer.kind", "particle")),
     ["validate", "case.yaml"]),
    ("inconsistent shape", "three poles for four states",
     edited(lambda r: r.update(observer={"kind": "luenberger", "poles": [0.1, 0.2, 0.3]})),
     ["validate", "case.yaml"]),
    ("unknown sensor", "`fusion.sensor` names no sensor",
     edited(lambda r: r.update(fusion={"enabled": False, "sensor": "sensor_III"})),
     ["validate", "case.yaml"]),
    ("above Nyquist", "a 60 Hz sine at tau = 0.01 s", edited(sub("excitation", 1, "frequency", 60)),
     ["validate", "case.yaml"]),
    ("segment too short", "a 1 ms segment at tau = 10 ms",
     edited(sub("excitation", 0, "duration", 0.001)), ["validate", "case.yaml"]),
    ("unstable design", "q_tau = 1.5 (Eq. 15 needs 1 - q_tau > 0)",
     edited(set_("controller.q_tau", 1.5)), ["validate", "case.yaml"]),
    ("unstable closed loop", "a switching vector that destabilises Phi + Gamma F",
     edited(set_("controller.c", [0.0, 0.0, 0.0, 1.0])), ["validate", "case.yaml"]),
    ("observer parameter out of range", "A22s outside the unit circle",
     edited(set_("observer.A22s", 1.5)), ["validate", "case.yaml"]),
    ("Kalman model without its noise", "`disturbance: random_walk` without "
     "`disturbance_variance`", edited(lambda r: r.update(
         observer={"kind": "kalman", "disturbance": "random_walk"})),
     ["validate", "case.yaml"]),
    ("Kalman model above Nyquist", "a 60 Hz sinusoid model at tau = 0.01 s",
     edited(lambda r: r.update(observer={"kind": "kalman", "disturbance": "sinusoid",
                                         "frequency": 60, "disturbance_variance": 1e-6})),
     ["validate", "case.yaml"]),
    ("Kalman Q not symmetric", "a non-symmetric `Q`",
     edited(lambda r: r.update(observer={"kind": "kalman", "Q": [[1, 2, 0, 0], [0, 1, 0, 0],
                                                                 [0, 0, 1, 0], [0, 0, 0, 1]]})),
     ["validate", "case.yaml"]),
    ("vector measurement of one sensor", "`measurement: vector` with fusion off",
     edited(lambda r: r.update(observer={"kind": "kalman", "measurement": "vector"},
                               fusion={"enabled": False, "sensor": "sensor_I"})),
     ["validate", "case.yaml"]),
    ("no disturbance estimate", "`feedforward: estimated` with a Kalman filter without a "
     "disturbance model", edited(lambda r: (r.update(observer={"kind": "kalman"}),
                                            r["controller"].update(feedforward="estimated"))),
     ["validate", "case.yaml"]),
    ("LQR without weights", "`q_output: 0, q_state: 0`",
     edited(lambda r: r.update(controller={"kind": "lqr", "q_output": 0, "q_state": 0,
                                           "r": 1})),
     ["validate", "case.yaml"]),
    ("LQR without r", "no `r:`", edited(lambda r: r.update(controller={"kind": "lqr"})),
     ["validate", "case.yaml"]),
    ("unstable state feedback", "a gain that destabilises Phi - Gamma K",
     edited(lambda r: r.update(controller={"kind": "state_feedback", "gain": [0, 0, 0, -50]})),
     ["validate", "case.yaml"]),
    ("unknown fault", "`kind: glitch` in a sensor's faults",
     edited(lambda r: r["sensors"][0].update(faults=[{"kind": "glitch", "start": 1,
                                                      "duration": 1}])),
     ["validate", "case.yaml"]),
    ("fault without its value", "a `bias` fault without `value`",
     edited(lambda r: r["sensors"][0].update(faults=[{"kind": "bias", "start": 1,
                                                      "duration": 1}])),
     ["validate", "case.yaml"]),
    ("ADC of 0 bits", "`adc: {bits: 0, range: 1}`",
     edited(lambda r: r["sensors"][0].update(adc={"bits": 0, "range": 1})),
     ["validate", "case.yaml"]),
    ("negative delay", "`loop.delay: -1`", edited(lambda r: r.update(loop={"delay": -1})),
     ["validate", "case.yaml"]),
    ("fractional delay", "`loop.delay: 1.5`", edited(lambda r: r.update(loop={"delay": 1.5})),
     ["validate", "case.yaml"]),
    ("zero saturation", "`controller.limits: {u_max: 0}`",
     edited(set_("controller.limits", {"u_max": 0})), ["validate", "case.yaml"]),
    ("gating threshold", "`fusion.gating: {threshold: -1}`",
     edited(set_("fusion.gating", {"threshold": -1})), ["validate", "case.yaml"]),
    ("bad --set", "no `=`", base, ["validate", "case.yaml", "--set", "observer.lam"]),
    ("--set unknown key", "`--set observer.lamda=3`", base,
     ["validate", "case.yaml", "--set", "observer.lamda=3"]),
    ("--set wrong type", "`--set observer.lam=abc`", base,
     ["validate", "case.yaml", "--set", "observer.lam=abc"]),
    ("diverging run", "a state bound the run exceeds", base,
     ["run", "case.yaml", "--out", "out", "--set", "plant.state_bound=1e-3"]),
    ("not a metrics file", "`run --from` a JSON without provenance", metrics_json,
     ["run", "--from", "metrics.json", "--out", "out"]),
    ("bad --grid", "`--grid observer.lam=1:2`", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=1:2", "--out", "out"]),
    ("bad grid point", "a grid value the schema refuses", base,
     ["sweep", "case.yaml", "--grid", "sensors.0.variance=1e-4,-1", "--out", "out"]),
    ("output path is a file", "`--out` names an existing file", out_is_a_file,
     ["run", "case.yaml", "--out", "out"]),
    ("sweep output is a file", "`--out` names an existing file", out_is_a_file,
     ["sweep", "case.yaml", "--grid", "observer.lam=10,14", "--out", "out"]),
    ("drive file missing", "`kind: file` naming no file", edited(seg_file("nope.csv")),
     ["validate", "case.yaml"]),
    ("drive file column missing", "`column: force` not in the CSV",
     with_csv("t,v\n0,0\n1,1\n", seg_file("drive.csv", column="force")),
     ["validate", "case.yaml"]),
    ("drive file time not increasing", "a time that goes back (CSV line 4)",
     with_csv("t,v\n0,0\n0.5,1\n0.4,2\n9,0\n", seg_file("drive.csv")),
     ["validate", "case.yaml"]),
    ("drive file NaN", "a NaN on CSV line 3", with_csv("t,v\n0,0\n0.5,nan\n9,0\n",
                                                      seg_file("drive.csv")),
     ["validate", "case.yaml"]),
    ("drive file too short", "a 1 s file for a 5 s segment",
     with_csv("t,v\n0,0\n1,1\n", seg_file("drive.csv", duration=5.0)),
     ["validate", "case.yaml"]),
    ("chirp above Nyquist", "`f1: 60` at tau = 0.01 s",
     edited(seg(1, kind="chirp", f0=1, f1=60, amplitude=0.4, duration=5.0)),
     ["validate", "case.yaml"]),
    ("logarithmic chirp from 0 Hz", "`method: logarithmic, f0: 0`",
     edited(seg(1, kind="chirp", f0=0, f1=20, amplitude=0.4, duration=5.0,
                method="logarithmic")), ["validate", "case.yaml"]),
    ("random band above Nyquist", "`band: [1, 80]` at tau = 0.01 s",
     edited(seg(1, kind="random", rms=0.1, band=[1, 80], duration=5.0)),
     ["validate", "case.yaml"]),
    ("random band reversed", "`band: [20, 10]`",
     edited(seg(1, kind="random", rms=0.1, band=[20, 10], duration=5.0)),
     ["validate", "case.yaml"]),
    # Hostile input (issue 12): files, numbers, options, text, state on disk.
    ("duplicate key", "`seed:` given twice", text_base(lambda t: t + "\nseed: 5\n"),
     ["validate", "case.yaml"]),
    ("control byte", "a NUL byte inside the name", text_base(
        lambda t: t.replace("name: fused_hosm", "name: fused\x00hosm")),
     ["validate", "case.yaml"]),
    ("deep nesting", "a description nested 5000 levels deep", text_base(
        lambda t: t + "\ndescription: " + "[" * 5000 + "]" * 5000 + "\n"),
     ["validate", "case.yaml"]),
    ("alias bomb", "YAML aliases expanding to 10^7 values", text(
        "a: &a [x,x,x,x,x,x,x,x,x,x]\n" + "".join(
            f"{k}: &{k} [" + ",".join([f"*{p}"] * 10) + "]\n"
            for p, k in zip("abcdef", "bcdefg", strict=True))), ["validate", "case.yaml"]),
    ("file too large", "a 2 MiB scenario file", text_base(lambda t: t + "#" + "x" * 2**21),
     ["validate", "case.yaml"]),
    ("not a regular file", "`case.yaml` is a FIFO", fifo, ["validate", "case.yaml"]),
    ("a device", "`case.yaml` links to /dev/zero", dev_zero, ["validate", "case.yaml"]),
    ("binary value", "`description: !!binary ...`", text_base(
        lambda t: t.replace("description: ", "description: !!binary aGVsbG8= #")),
     ["validate", "case.yaml"]),
    ("boolean as number", "`--set plant.tau=true`", base,
     ["validate", "case.yaml", "--set", "plant.tau=true"]),
    ("number out of range", "`--set observer.lam=1e308`", base,
     ["validate", "case.yaml", "--set", "observer.lam=1e308"]),
    ("sampling interval out of range", "`--set plant.tau=1e300`", base,
     ["validate", "case.yaml", "--set", "plant.tau=1e300"]),
    ("huge duration", "`--set excitation.0.duration=1e11`", base,
     ["validate", "case.yaml", "--set", "excitation.0.duration=1e11"]),
    ("ragged matrix", "a 2 x 2 `plant.A` with a short row",
     edited(lambda r: r["plant"].update(A=[[1.0, 2.0], [3.0]], B=[1.0, 0.0], E=[0.0, 1.0],
                                         C=[1.0, 0.0])), ["validate", "case.yaml"]),
    ("unobservable model", "a 17-state diagonal `plant.A` seen through one state",
     edited(lambda r: r["plant"].update(A=(-5 * np.eye(17)).tolist(), B=[1.0] * 17,
                                         E=[0.5] * 17, C=[1.0] + [0.0] * 16)),
     ["validate", "case.yaml"]),
    ("model too large for the compiled engine", "a 41-state `plant.A`, `canonical: false`",
     edited(lambda r: r["plant"].update(A=(-5 * np.eye(41)).tolist(), B=[1.0] * 41,
                                         E=[0.5] * 41, C=[1.0] * 41, canonical=False)),
     ["validate", "case.yaml"]),
    ("fusing sensors at different places", "`--set plant.model=beam` (the paper's sensors "
     "at 10 and 105 mm)", base, ["validate", "case.yaml", "--set", "plant.model=beam"]),
    ("patch off the beam", "a control patch at 0.6 m on the 0.45 m beam", base,
     ["validate", "case.yaml", "--set", "plant.model=beam", "--set", "fusion.enabled=false",
      "--set", "fusion.sensor=sensor_I", "--set",
      "plant.patches=[{name: c, role: control, position: 0.6}]"]),
    ("sensor without a patch", "a sensor named `sensor_X` on a beam plant", base,
     ["validate", "case.yaml", "--set", "plant.model=beam", "--set", "fusion.enabled=false",
      "--set", "fusion.sensor=sensor_I", "--set", "sensors.1.name=sensor_X"]),
    ("design model at another rate", "`--set design_model.tau=0.02`", base,
     ["validate", "case.yaml", "--set", "design_model.tau=0.02"]),
    ("unsafe name", "`--set name=..` (would replace the results folder itself)", base,
     ["run", "case.yaml", "--out", "out", "--set", "name=.."]),
    ("overlong name", "a 101-character name", base,
     ["run", "case.yaml", "--out", "out", "--set", "name=" + "n" * 101]),
    ("negative seed", "`--seed -1`", base, ["run", "case.yaml", "--out", "out", "--seed", "-1"]),
    ("seed not an integer", "`seed: 1.7` in a metrics.json's provenance", provenance(
        lambda p: p.update(seed=1.7)), ["run", "--from", "metrics.json", "--out", "out"]),
    ("edited provenance", "the recorded scenario changed after the run", provenance(
        lambda p: p["scenario"]["observer"].update(lam=99.0)),
     ["run", "--from", "metrics.json", "--out", "out"]),
    ("edited seed in a provenance", "`seed` changed from 1 to 7 in metrics.json",
     provenance(lambda p: p.update(seed=7)), ["run", "--from", "metrics.json", "--out", "out"]),
    ("key given twice in a provenance", "`\"seed\"` twice in metrics.json", provenance_text(
        lambda t: t.replace('"seed": 1,', '"seed": 1, "seed": 2,', 1)),
     ["run", "--from", "metrics.json", "--out", "out"]),
    ("drive file is a FIFO", "`kind: file` naming a FIFO", fifo_drive, ["validate", "case.yaml"]),
    ("grid axis is a table column", "`--grid seed=1,2`", base,
     ["sweep", "case.yaml", "--grid", "seed=1,2", "--out", "out"]),
    ("count out of range", "`--seeds 0`", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=10,14", "--seeds", "0", "--out", "out"]),
    ("missing option", "`sweep` without `--grid`", base, ["sweep", "case.yaml", "--out", "out"]),
    ("grid axis without values", "`--grid observer.lam=,`", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=,", "--out", "out"]),
    ("grid too large", "`--grid observer.lam=1:2:10000000`", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=1:2:10000000", "--out", "out"]),
    ("unreachable scheduler", "`--scheduler tcp://127.0.0.1:1` (5 s timeout)", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=10,14", "--scheduler", "tcp://127.0.0.1:1",
      "--out", "out"]),
    ("Rich markup in a path", "a bad key in `y[red].yaml`", markup_path,
     ["validate", "y[red].yaml"]),
    ("user's folder as --out", "`reproduce --out .` in a folder of one's own", base,
     ["reproduce", "--out", ".", "--seeds", "2", "--noise-seeds", "2", "--no-figures"]),
    # Issue 24: cases that gave a traceback, a wrong message or a silent wrong result.
    ("provenance without its run_sha256", "`run_sha256` deleted from metrics.json",
     provenance(lambda p: p.pop("run_sha256")), ["run", "--from", "metrics.json", "--out", "out"]),
    ("drive files of the wrong type in a provenance", "`drive_files: \"x\"` in metrics.json",
     provenance(lambda p: p.update(drive_files="x")),
     ["run", "--from", "metrics.json", "--out", "out"]),
    ("YAML set", "`x0: !!set {1, 2}`", text_base(lambda t: t.replace(
        "plant:\n", "plant:\n  x0: !!set {1, 2}\n", 1)), ["validate", "case.yaml"]),
    ("list as a key", "`? [1, 2]` in the file", text_base(lambda t: t + "\n? [1, 2]\n: 3\n"),
     ["validate", "case.yaml"]),
    ("Unicode digit as a --set index", "`--set sensors.٣.variance=1`", base,
     ["run", "case.yaml", "--out", "out", "--set", "sensors.٣.variance=1"]),
    ("Unicode digit as a --grid count", "`--grid observer.lam=1:2:³`", base,
     ["sweep", "case.yaml", "--grid", "observer.lam=1:2:³", "--out", "out"]),
    ("index into a defaulted list", "`--set plant.damping.1=0.1` (the file gives no damping)",
     base, ["run", "case.yaml", "--out", "out", "--set", "plant.damping.1=0.1"]),
    ("Kalman Q of the wrong shape", "a 4 x 3 `Q`",
     edited(lambda r: r.update(observer={"kind": "kalman", "Q": [[1, 0, 0], [0, 1, 0],
                                                                 [0, 0, 1], [0, 0, 0]]})),
     ["validate", "case.yaml"]),
    ("drive file spanning 1e308 s", "a time column from 0 to 1e308 s",
     with_csv("t,v\n0,0\n1e308,1\n", lambda r: r.update(excitation=[
         {"kind": "file", "path": "drive.csv", "column": "v", "time_column": "t"}])),
     ["validate", "case.yaml"]),
    ("tune: range upside down", "`--param observer.lam=40:5`", base,
     ["tune", "case.yaml", "--param", "observer.lam=40:5", "--objective", "output_ise",
      "--out", "out"]),
    ("tune: malformed constraint", "`--constraint 'max_abs_control <= 5'`", base,
     ["tune", "case.yaml", "--param", "observer.lam=5:40", "--objective", "output_ise",
      "--constraint", "max_abs_control <= 5", "--out", "out"]),
    ("tune: unknown metric", "`--objective no_such_metric`", base,
     ["tune", "case.yaml", "--param", "observer.lam=5:40", "--objective", "no_such_metric",
      "--seeds", "2", "--out", "out"]),
    ("warning: Eq. 11 not met", "excitation amplitude 2 V (Eq. 11 is sufficient only)",
     edited(sub("excitation", 1, "amplitude", 2.0)), ["validate", "case.yaml"]),
    ("warning: near Nyquist", "a 45 Hz, 0.1 V sine at tau = 0.01 s",
     edited(lambda r: r["excitation"][1].update(frequency=45, amplitude=0.1)),
     ["validate", "case.yaml"]),
    ("warning: rounded duration", "5.005 s at tau = 0.01 s",
     edited(sub("excitation", 0, "duration", 5.005)), ["validate", "case.yaml"]),
    ("warning: chirp near Nyquist", "a chirp up to 45 Hz at tau = 0.01 s",
     edited(seg(1, kind="chirp", f0=1, f1=45, amplitude=0.05, duration=5.0)),
     ["validate", "case.yaml"]),
    ("warning: drive file aliases", "a 1 kHz CSV of a 90 Hz sine at tau = 0.01 s",
     with_csv("t,v\n" + "".join(f"{k / 1000},{np.sin(2 * np.pi * 90 * k / 1000):.6f}\n"
                                 for k in range(2000)), seg_file("drive.csv")),
     ["validate", "case.yaml"]),
    ("warning: random band near Nyquist", "`band: [1, 45]` at tau = 0.01 s",
     edited(seg(1, kind="random", rms=0.02, band=[1, 45], duration=5.0)),
     ["validate", "case.yaml"]),
]


def run_case(tmp_path, monkeypatch, setup, command):
    monkeypatch.chdir(tmp_path)
    if setup:
        setup(tmp_path)
    before = {p.name for p in tmp_path.iterdir()}
    result = CliRunner().invoke(app, command, env={"COLUMNS": "300"})
    return result, before


@pytest.mark.parametrize(("cls", "what", "setup", "command"), CASES, ids=[c[0] for c in CASES])
def test_each_bad_input_gets_one_clear_line(tmp_path, monkeypatch, cls, what, setup, command):
    result, before = run_case(tmp_path, monkeypatch, setup, command)
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith(("error:", "warning:"))]
    assert result.exception is None or isinstance(result.exception, SystemExit), cls
    assert "Traceback" not in result.output
    if cls.startswith("warning"):
        assert result.exit_code == 0 and lines and lines[0].startswith("warning:")
    else:
        # A run that fails (the input was fine) exits 1; bad input exits 2.
        assert result.exit_code == (1 if cls == "diverging run" else 2), result.output
        assert len(lines) == 1 and lines[0].startswith("error:")
        assert any(name in lines[0] for name in ("case.yaml", "nope.yaml", "metrics.json",
                                                 "--set", "--grid", "--seed", "--scheduler",
                                                 "y[red].yaml", "out", "."))
        assert {p.name for p in tmp_path.iterdir()} == before  # nothing written
        if (tmp_path / "out").is_file():
            assert (tmp_path / "out").read_text() == "not a folder"
    if not os.environ.get("SMARTBEAM_REGENERATE_DOCS"):
        assert row(cls, what, command, result) in DOC.read_text().splitlines(), (
            "docs/bad-input.md shows another message: regenerate with "
            "SMARTBEAM_REGENERATE_DOCS=1")


def row(cls: str, what: str, command: list[str], result) -> str:
    """The case's row of docs/bad-input.md: its class, example, exit code and message."""
    line = next(ln for ln in result.stderr.splitlines()
                if ln.startswith(("error:", "warning:")))
    return f"{_prefix(cls, what, command)}{result.exit_code} | `{line.replace('|', '&#124;')}` |"


def _prefix(cls: str, what: str, command: list[str]) -> str:
    shown = " ".join(f"`{a}`" if " " in a else a for a in command)
    return f"| {cls} | {what}; `smartbeam {shown}` | "


TABLE_HEAD = ["| bad input | example | exit | message |", "|---|---|---:|---|"]
HEAD = (
    "# Bad input and what smartbeam says\n\n"
    "Generated by `tests/test_error_catalogue.py` from the messages the CLI really "
    "prints (the test fails when this page and the program disagree; regenerate with "
    "`SMARTBEAM_REGENERATE_DOCS=1 python -m pytest tests/test_error_catalogue.py`).\n\n"
    "Every error is one line on stderr naming the file (or `--set` / `--grid`), the key "
    "with its YAML line and column where it has one, and the reason (a file with "
    "several invalid keys: their count, then one line each); the exit code is "
    "2 (1 for a run that fails on good input) and nothing is written. Warnings "
    "(sufficient conditions, near-Nyquist sines, rounded durations) do not stop the "
    "run. Scenario files here are `case.yaml`, the shipped `scenarios/fused_hosm.yaml` "
    "with the one change shown.\n\n"
)


def catalogue(tmp_path_factory) -> str:
    rows = list(TABLE_HEAD)
    for cls, what, setup, command in CASES:
        tmp = tmp_path_factory.mktemp("case")
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            if setup:
                setup(tmp)
            result = CliRunner().invoke(app, command, env={"COLUMNS": "300"})
        finally:
            os.chdir(cwd)
        rows.append(row(cls, what, command, result))
    return HEAD + "\n".join(rows) + "\n"


def test_docs_table_matches_the_messages(tmp_path_factory):
    """The page is the generated head, then one row per case in CASES' order; each row's
    message is checked where its case runs (test_each_bad_input_gets_one_clear_line), so
    the cases are not run twice."""
    if os.environ.get("SMARTBEAM_REGENERATE_DOCS"):
        DOC.write_text(catalogue(tmp_path_factory))
    assert DOC.exists(), "run with SMARTBEAM_REGENERATE_DOCS=1 to create docs/bad-input.md"
    page = DOC.read_text()
    assert page.startswith(HEAD + "\n".join(TABLE_HEAD) + "\n"), (
        "docs/bad-input.md is stale: regenerate with SMARTBEAM_REGENERATE_DOCS=1")
    rows = page[len(HEAD):].splitlines()[len(TABLE_HEAD):]
    assert len(rows) == len(CASES), "docs/bad-input.md is stale: a case was added or removed"
    for shown, (cls, what, _, command) in zip(rows, CASES, strict=True):
        assert shown.startswith(_prefix(cls, what, command)), (
            f"docs/bad-input.md is stale at {shown[:60]!r}: regenerate with "
            "SMARTBEAM_REGENERATE_DOCS=1")
