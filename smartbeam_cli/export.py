"""The designed controller as code for a real-time target (C99), and that code back in the loop.

:func:`c_code` writes the loop's digital part (:mod:`smartbeam_cli.digital`: gating,
fusion, observer, control law, limits) as a self-contained C99 header and source, with
the scenario's designed numbers as constants, no dynamic memory, no global state and only
``<math.h>``. Each block writes its own C form beside its plain and compiled steps
(``c_*`` of :mod:`smartbeam_cli.fusion`, :mod:`smartbeam_cli.observers.linear`,
:mod:`smartbeam_cli.observers.super_twisting`, :mod:`smartbeam_cli.controllers.base`,
:mod:`smartbeam_cli.actuator`); this module only composes them, in the compiled loop's
order of operations (:mod:`smartbeam_cli._kernel`), so that the C step computes the
engines' numbers.

:func:`build` compiles the code with the system C compiler into a shared library and
:class:`CompiledController` runs it through ctypes with the interface of
:class:`~smartbeam_cli.digital.DigitalController`: ``engine.simulate(...,
controller=compiled(...))`` is the software-in-the-loop simulation.

This module may import numpy, ctypes, subprocess and the block modules; it writes only
into directories it is given or creates.
"""

from __future__ import annotations

import ctypes
import math
import os
import shlex
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from smartbeam_cli import _c
from smartbeam_cli.controllers.base import STEP_FEEDBACK, STEP_OPEN, c_control
from smartbeam_cli.errors import DesignError, SmartbeamError
from smartbeam_cli.fusion import c_fusion
from smartbeam_cli.observers import linear as _linear
from smartbeam_cli.observers import super_twisting as _st
from smartbeam_cli.observers.base import STEP_SUPER_TWISTING

if TYPE_CHECKING:
    from smartbeam_cli.engine import Loop

HEADER, SOURCE = "smartbeam_controller.h", "smartbeam_controller.c"
#: The flags the tests compile with: the code must build without a warning under them.
#: No contraction into fused multiply-adds: with it the step's numbers would depend on the
#: target (the engines do not fuse either).
CFLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror", "-pedantic",
          "-fPIC")
PRECISIONS = tuple(_c.TYPES)


class CompilerError(SmartbeamError):
    """No C compiler, or the exported code did not compile (the compiler's first line)."""


@dataclass(frozen=True)
class CExport:
    """The exported C code of one loop.

    Attributes
    ----------
    header, source : str
        ``smartbeam_controller.h`` and ``smartbeam_controller.c``.
    precision : {"double", "single"}
    info : dict
        Blocks, sizes, constants, approximate flops and stack bytes per step (for
        ``export.json``).
    measured_feedforward : bool
        ``sb_step`` takes the measured disturbance as a third argument.
    n_sensors, n_states : int
        Readings in, estimated states out.
    gated : bool
        The state records which readings passed the gating test.
    """

    header: str
    source: str
    precision: str
    info: dict = field(default_factory=dict)
    measured_feedforward: bool = False
    n_sensors: int = 0
    n_states: int = 0
    gated: bool = False

    def write(self, directory: Path) -> list[Path]:
        """Write the header and source into ``directory`` (which must exist)."""
        paths = [Path(directory) / HEADER, Path(directory) / SOURCE]
        paths[0].write_text(self.header)
        paths[1].write_text(self.source)
        return paths


def _masked(loop: Loop) -> bool:
    """A reading may be missing (a fault) or left out (gating) in this scenario."""
    return any(loop.sensors.faults) or loop.gating is not None


def _blocks(loop: Loop) -> dict:
    """The blocks the code contains, as the scenario names them."""
    obs, ctrl, act = loop.observer, loop.controller, loop.actuation
    return {"fusion": type(loop.observer_input).__name__,
            "gating": loop.gating is not None,
            "observer": type(obs).__name__, "observer_form": obs.form,
            "controller": ctrl.kind, "feedforward": ctrl.feedforward,
            "u_max": act.u_max if math.isfinite(act.u_max) else None,
            "slew_rate": act.slew_rate if math.isfinite(act.slew_rate) else None,
            "delay": act.delay, "missing_readings": _masked(loop)}


def c_code(loop: Loop, x_hat0: np.ndarray, precision: str = "double",
           scenario: str = "") -> CExport:
    """The loop's digital part as C99 (module docstring).

    Parameters
    ----------
    loop : Loop
        The designed loop.
    x_hat0 : ndarray (n_model,)
        The initial estimate ``sb_init`` sets.
    precision : {"double", "single"}
        ``double`` or ``float`` throughout.
    scenario : str
        Named in the header's comment.

    Raises
    ------
    DesignError
        For a block kind that has no C form (naming its key).
    """
    if precision not in PRECISIONS:
        raise DesignError(f"precision must be one of {PRECISIONS}", key="precision")
    try:
        pack = loop.observer.packing()
    except NotImplementedError as exc:
        raise DesignError(f"{type(loop.observer).__name__} has no C form", key="observer.kind"
                          ) from exc
    try:
        ctrl_pack = loop.controller.packing(loop.model.n)
    except NotImplementedError as exc:
        raise DesignError(f"{type(loop.controller).__name__} has no C form",
                          key="controller.kind") from exc
    real = _c.TYPES[precision]
    masked = _masked(loop)
    m, n = len(loop.sensors), loop.model.n
    obs = _linear.c_steps(pack, masked, precision)
    nw, nv = obs["nw"], obs["nv"]
    twist = pack["step"] == STEP_SUPER_TWISTING
    has_dh = bool(pack["has_estimate"])
    ff = loop.controller.feedforward
    measured = ff == "measured" and ctrl_pack["step"] == STEP_FEEDBACK
    act, gate = loop.actuation, loop.gating
    fusion_consts, fusion_code = c_fusion(loop.observer_input.weights, masked, precision)
    ctrl_consts, ctrl_code = c_control(ctrl_pack, ff, n, precision)
    zero = _c.literal(0.0, precision)
    vector = bool(pack["vector"])

    consts = ["/* The observer input's output row (the innovation recorded). */",
              _c.array("SB_OBS_ROW", _padded(loop.observer_input.row, nw), precision),
              _c.array("SB_X_HAT0", _padded(x_hat0, nw), precision),
              fusion_consts, obs["consts"], ctrl_consts]
    gate_code = ""
    if gate is not None:
        g_consts, gate_code = gate.c_test(np.asarray(loop.model_rows), precision)
        consts.append(g_consts)
    st_code = ""
    if twist:
        tau, lam, W, rho, CE = (float(v) for v in pack["st"])
        st_code = _st.c_step(tau, lam, W, rho, precision)

    # The state: what persists between samples, then the last step's values for logging.
    fields = [f"    {real} w[SB_NW];        /* observer state: prediction of x(k) "
              "(and of a disturbance model's states) */"]
    if twist:
        fields.append(f"    {real} z_int;           /* super-twisting integral term */")
    if has_dh:
        fields.append(f"    {real} d_ff;            /* estimate of d(k) for the feed-forward */")
    fields.append(f"    {real} v_last;          /* last limited command, V */")
    if act.delay:
        fields += [f"    {real} queue[SB_DELAY]; /* the last SB_DELAY commands, V */",
                   "    int slot;"]
    fields += ["    int started;             /* 1 after the first step (d can be estimated) */",
               "    int fault;               /* 1 after a step whose command was not finite "
               "(it returned 0 V) */",
               "    /* The last step's values (for logging; sb_step does not read them): */",
               f"    {real} x_hat[SB_N_STATES]; /* estimate of x(k) used by the control law */",
               f"    {real} u_command;       /* control law's command before the limits, V */",
               f"    {real} s;               /* sliding variable c x_hat (NAN: none) */",
               f"    {real} y_meas;          /* fused or single measurement, V (NAN: none) */",
               f"    {real} innovation;      /* c x_hat_prior - y_meas, V */",
               f"    {real} d_hat;           /* estimate of d(k-1), V (NAN: none yet) */"]
    if gate is not None:
        fields.append("    int accepted[SB_N_SENSORS]; /* readings that passed the gating */")

    extra = f", {real} d_measured" if measured else ""
    signature = f"{real} sb_step(sb_state *s, const {real} z[SB_N_SENSORS]{extra})"
    blocks = _blocks(loop)
    header = _header(scenario, precision, m, n, nw, nv, act, loop.plant.tau, fields, signature,
                     blocks, measured, masked)

    if precision == "single":
        math_macros = ("#define SB_FABS fabsf\n#define SB_SQRT sqrtf\n#define SB_POW powf\n"
                       "#define SB_HUGE HUGE_VALF")
    else:
        math_macros = ("#define SB_FABS fabs\n#define SB_SQRT sqrt\n#define SB_POW pow\n"
                       "#define SB_HUGE HUGE_VAL")
    mu = "z[j]" if vector else "y"
    used = "use[j]" if vector else "has"
    locals_ = [f"{real} xh[SB_NW], wn[SB_NW], v[SB_NV], res[SB_NV];",
               f"{real} y, p, a, r, ux, cmd, ua;", "int i, j, q, has;"]
    if masked:
        locals_ += [f"{real} ws;", "int every;"]
    locals_.append("int use[SB_N_SENSORS];")
    if gate is not None:
        locals_.append(f"{real} nu;")
    if ctrl_pack["sliding"]:
        locals_.append(f"{real} sgn;")
    if twist and masked:
        locals_.append(f"{real} z_save;")
    body = ["    " + line for line in locals_]
    body.append(f"    for (j = 0; j < SB_NV; ++j) v[j] = {zero};")
    body.append(
        "    for (j = 0; j < SB_N_SENSORS; ++j) use[j] = " + ("!isnan(z[j]);" if masked
                                                           else "1;"))
    text = "\n".join(body) + "\n" + gate_code + fusion_code
    text += ("    /* The innovation before the correction. */\n"
             "    " + _c.dot("SB_OBS_ROW", "s->w", nw, "p") + "\n"
             "    s->y_meas = y;\n    s->innovation = p - y;\n")
    if twist:
        text += "    /* The HOSM's super-twisting injection on the output error. */\n"
        if masked:
            text += "    z_save = s->z_int;\n"
        text += "    sb_super_twisting(s->innovation, &s->z_int, &v[0]);\n"
        if masked:
            text += f"    if (!has) {{ s->z_int = z_save; v[0] = {zero}; }}\n"
        text += (f"    if (s->started) s->d_hat = {_c.literal(pack['st'][0], precision)} * s->z_int"
                 f" / {_c.literal(pack['st'][4], precision)};\n"
                 f"    s->d_ff = s->started ? s->d_hat : {zero};\n")
    text += obs["innovation"].replace("used(j)", used).replace("mu(j)", mu)
    text += obs["injection"] + obs["estimates"]
    text += obs["residual"].replace("used(j)", used).replace("mu(j)", mu)
    text += "    for (i = 0; i < SB_N_STATES; ++i) s->x_hat[i] = xh[i];\n"
    text += ctrl_code + act.c_limits(precision)
    if act.delay:
        text += ("    /* The plant receives the command of SB_DELAY samples ago now. */\n"
                 "    ua = s->queue[s->slot];\n    s->queue[s->slot] = cmd;\n"
                 "    s->slot = (s->slot + 1) % SB_DELAY;\n")
    else:
        text += "    ua = cmd;\n"
    text += obs["prediction"] + "    s->started = 1;\n"
    # Never a NaN or an infinity to the amplifier: the simulation stops such a run (the
    # controller block fails); the deployed code holds 0 V and raises its flag.
    text += f"    if (!(SB_FABS(cmd) <= SB_HUGE)) {{ s->fault = 1; return {zero}; }}\n"
    text += "    return cmd;\n"
    init = ["    int i;", "    for (i = 0; i < SB_NW; ++i) s->w[i] = SB_X_HAT0[i];",
            f"    for (i = 0; i < SB_N_STATES; ++i) s->x_hat[i] = {zero};"]
    if twist:
        init.append(f"    s->z_int = {zero};")
    if has_dh:
        init.append(f"    s->d_ff = {zero};")
    init += [f"    s->v_last = {zero};", "    s->started = 0;", "    s->fault = 0;",
             f"    s->u_command = {zero};", "    s->s = NAN;", "    s->y_meas = NAN;",
             "    s->innovation = NAN;", "    s->d_hat = NAN;"]
    if act.delay:
        init += [f"    for (i = 0; i < SB_DELAY; ++i) s->queue[i] = {zero};", "    s->slot = 0;"]
    if gate is not None:
        init.append("    for (i = 0; i < SB_N_SENSORS; ++i) s->accepted[i] = 1;")
    source = (f"/* smartbeam_controller.c: generated by smartbeam export from "
              f"{scenario or 'a loop'}; see smartbeam_controller.h. */\n"
              f'#include "{HEADER}"\n#include <math.h>\n\n{_c.MINMAX}\n{math_macros}\n\n'
              + "\n".join(c for c in consts if c) + "\n\n" + st_code
              + "\nvoid sb_init(sb_state *s)\n{\n" + "\n".join(init) + "\n}\n\n"
              + signature + "\n{\n" + _quiet(text) + "}\n")
    size = 8 if precision == "double" else 4
    info = {"blocks": blocks, "precision": precision, "sensors": m, "states": n,
            "observer_states": nw, "measurement_channels": nv,
            "constants": int(sum(np.size(a) for a in _constants(loop, pack, ctrl_pack))),
            "flops_per_step": _flops(m, n, nw, nv, gate is not None, twist, pack["st"][3]),
            "stack_bytes": size * (2 * nw + 2 * nv + 12) + 4 * (m + 5)}
    return CExport(header, source, precision, info, measured, m, n, gate is not None)


def _quiet(text: str) -> str:
    """Mark the step's locals that this loop's shape does not use as used (-Wextra)."""
    names = ("p", "a", "r", "ux", "i", "j", "q", "has", "use", "v")
    uses = "".join(f"    (void){name};\n" for name in names)
    head, _, tail = text.partition("    for (j = 0; j < SB_NV; ++j) v[j]")
    return head + uses + "    for (j = 0; j < SB_NV; ++j) v[j]" + tail


def _padded(a, size: int) -> np.ndarray:
    out = np.zeros(size)
    a = np.asarray(a, dtype=float).ravel()
    out[:a.size] = a
    return out


def _constants(loop, pack, ctrl_pack) -> list:
    """Every designed number written into the code (for the report's count)."""
    out = [pack[k] for k in ("H", "Aw", "Bw", "G")] + [loop.observer_input.weights]
    if pack["step"] != 0:
        out.append(pack["M"])
    if ctrl_pack["step"] != STEP_OPEN:
        out += [ctrl_pack["F"], ctrl_pack["c"] if ctrl_pack["sliding"] else []]
    return out


def _flops(m, n, nw, nv, gated, twist, rho) -> int:
    """Floating-point operations of one step, counted from the code's loops (approximate)."""
    flops = 2 * m + 2 * nw  # fusion, innovation
    flops += 4 * m * n if gated else 0
    flops += (20 if rho == 0.5 else 20 + 200 * 4) if twist else 0
    flops += 2 * nw * nv * 3  # innovation or injection, residual, the prediction's G r
    flops += 4 * n + 6  # control law, limits
    flops += 2 * nw * nw + 2 * nw  # prediction
    return int(flops)


def _word(value) -> str:
    """A block's setting as the header's comment says it: yes, no, none, or the value."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    return "none" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def _header(scenario, precision, m, n, nw, nv, act, tau, fields, signature, blocks, measured,
            masked) -> str:
    real = _c.TYPES[precision]
    extra = ("\n *   d_measured: the disturbance drive d(k), V (feedforward: measured)."
             if measured else "")
    missing = (" A reading that is missing (a dropout) is NAN: the others' weights are"
               "\n * renormalised, and with none the observer predicts only." if masked else
               " Every reading must be present (this scenario has no\n * faults or gating; "
               "export one that has, to handle a missing reading).")
    delay = f"#define SB_DELAY {act.delay}          /* samples of computation delay */\n" \
        if act.delay else ""
    listed = ", ".join(f"{k} {_word(v)}" for k, v in blocks.items())
    return f"""/* smartbeam_controller.h: the digital part of a smartbeam loop, exported by
 * `smartbeam export` from {scenario or 'a loop'}.
 *
 * Blocks: {listed}
 *
 * Use (C99, no dynamic memory, no global state, only <math.h>):
 *
 *     #include "smartbeam_controller.h"
 *     sb_state s;
 *     sb_init(&s);                       // the state as the simulation starts
 *     every SB_TAU seconds:
 *         read z[0..SB_N_SENSORS-1]      // the sensors' readings, V, in the scenario's order
 *         u = sb_step(&s, z{", d" if measured else ""});           // the command, V
 *         write u to the amplifier
 *
 * sb_step takes the sample's readings as they reach the controller (after the
 * converters, as timeseries.csv's z_<sensor> columns) and returns the command after the
 * controller's limits.{missing}
 * The computation delay of the scenario ({act.delay} samples) is the hardware's: the code
 * does not wait, but its observer predicts with the command the plant receives now.{extra}
 * Compile: cc {" ".join(CFLAGS[:-1])} -c smartbeam_controller.c
 */
#ifndef SMARTBEAM_CONTROLLER_H
#define SMARTBEAM_CONTROLLER_H

#define SB_N_SENSORS {m}      /* readings per sample */
#define SB_N_STATES {n}       /* states of the estimate x_hat */
#define SB_NW {nw}             /* observer states */
#define SB_NV {nv}             /* observer measurement channels */
#define SB_TAU {_c.literal(tau)}      /* sample period, s */
{delay}
typedef {real} sb_real;

typedef struct {{
{chr(10).join(fields)}
}} sb_state;

/* The state as the simulation starts (the scenario's initial estimate). */
void sb_init(sb_state *s);

/* One sample: the readings in, the limited command out (V). */
{signature};

#endif
"""


def compiler() -> list[str]:
    """The C compiler command: ``$CC`` or ``cc`` (split as a shell would)."""
    cc = shlex.split(os.environ.get("CC", "") or "cc")
    if not cc or shutil.which(cc[0]) is None:
        name = cc[0] if cc else ""
        raise CompilerError(f"no C compiler: '{name}' is not an executable program on PATH "
                            "(install one, or set CC)", source=_cc_source())
    return cc


def _cc_source() -> str:
    return "CC" if os.environ.get("CC") else "cc"


def _compile(command: list[str], product: Path, what: str) -> None:
    """Run the compiler; CompilerError (its first error line) unless it made ``product``."""
    try:
        done = subprocess.run(command, capture_output=True, text=True, check=False,
                              timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise CompilerError(f"'{command[0]}' could not be run: {exc}",
                            source=_cc_source()) from None
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines()
        first = next((ln for ln in lines if "error" in ln), lines[0] if lines else "")
        raise CompilerError(f"{what} did not compile ('{command[0]}' exited with "
                            f"{done.returncode}){': ' + first if first else ''}",
                            source=_cc_source())
    if not product.is_file():
        raise CompilerError(f"'{command[0]}' exited with 0 but made no {product.name}: is "
                            "it a C compiler?", source=_cc_source())


_SIL = """#include "smartbeam_controller.h"
#include <stddef.h>
size_t sb_sil_size(void) { return sizeof(sb_state); }
void sb_sil_read(const sb_state *s, double *out)
{
    int i;
    for (i = 0; i < SB_N_STATES; ++i) out[i] = s->x_hat[i];
    out[SB_N_STATES] = s->u_command;
    out[SB_N_STATES + 1] = s->s;
    out[SB_N_STATES + 2] = s->y_meas;
    out[SB_N_STATES + 3] = s->innovation;
    out[SB_N_STATES + 4] = s->d_hat;
    out[SB_N_STATES + 5] = s->fault;
%s}
"""


def build(export: CExport, directory: Path) -> Path:
    """Compile ``export`` (and a read-out of its state) into a library in ``directory``.

    Raises
    ------
    CompilerError
        No compiler, or the code did not compile under :data:`CFLAGS`.
    """
    cc = compiler()
    directory = Path(directory)
    export.write(directory)
    accepted = ("    for (i = 0; i < SB_N_SENSORS; ++i) out[SB_N_STATES + 6 + i] = "
                "s->accepted[i];\n" if export.gated else "")
    (directory / "sb_sil.c").write_text(_SIL % accepted)
    library = directory / "libsmartbeam_controller.so"
    command = [*cc, *CFLAGS, "-shared", "-o", str(library), str(directory / SOURCE),
               str(directory / "sb_sil.c"), "-lm"]
    _compile(command, library, "the exported code")
    return library


def _load(library: Path) -> ctypes.CDLL:
    try:
        return ctypes.CDLL(str(library))
    except OSError as exc:
        raise CompilerError(f"the compiled library could not be loaded: {exc}",
                            source=_cc_source()) from None


class CompiledController:
    """The exported C step as the loop's digital part (the interface of DigitalController).

    Parameters
    ----------
    export : CExport
        The exported code (compiled here, into a temporary directory, unless
        ``library`` is given).
    library : Path, optional
        A library :func:`build` made of it.
    """

    def __init__(self, export: CExport, library: Path | None = None):
        self.export = export
        if library is None:
            # Built in a folder of its own, removed once loaded (the loaded library stays).
            with tempfile.TemporaryDirectory(prefix="smartbeam-c-") as folder:
                self._lib = _load(build(export, Path(folder)))
        else:
            self._lib = _load(Path(library))
        real = ctypes.c_double if export.precision == "double" else ctypes.c_float
        self._real = real
        self._lib.sb_sil_size.restype = ctypes.c_size_t
        self._buffer = ctypes.create_string_buffer(int(self._lib.sb_sil_size()))
        self._lib.sb_init.argtypes = [ctypes.c_void_p]
        self._lib.sb_init.restype = None
        args = [ctypes.c_void_p, ctypes.POINTER(real)] + ([real] if export.measured_feedforward
                                                          else [])
        self._lib.sb_step.argtypes = args
        self._lib.sb_step.restype = real
        self._lib.sb_sil_read.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
        self._z = (real * export.n_sensors)()
        self._out = (ctypes.c_double * (export.n_states + 6 + export.n_sensors))()
        self._lib.sb_init(self._buffer)
        self._read()

    def __call__(self, loop, x_hat0):
        """A fresh controller for a run (``engine.simulate``'s ``controller`` factory)."""
        self._lib.sb_init(self._buffer)
        self._read()
        return self

    def _read(self) -> None:
        out = np.frombuffer(self._out, dtype=np.float64)
        self._lib.sb_sil_read(self._buffer, self._out)
        n = self.export.n_states
        self.x_hat = out[:n].copy()
        self.u_command, self.s, self.y_meas, self.innovation, self.d_hat = (
            float(v) for v in out[n:n + 5])
        self.fault = bool(out[n + 5])
        self.accepted = out[n + 6:].astype(bool) if self.export.gated else np.ones(
            self.export.n_sensors, dtype=bool)

    def step(self, z: np.ndarray, d_measured: float = math.nan) -> float:
        """One sample of the compiled step (see DigitalController.step)."""
        self._z[:] = [float(v) for v in z]
        extra = (d_measured,) if self.export.measured_feedforward else ()
        v = float(self._lib.sb_step(self._buffer, self._z, *extra))
        self._read()
        return v

    def finish(self, z: np.ndarray) -> float:
        """Step once more and keep only the estimate of the last step's d."""
        self.step(z, 0.0)
        return self.d_hat


def compiled(loop: Loop, x_hat0: np.ndarray, precision: str = "double") -> CompiledController:
    """The loop's exported C step, compiled, as ``engine.simulate``'s ``controller``."""
    return CompiledController(c_code(loop, x_hat0, precision))


def numbers(loop: Loop, x_hat0: np.ndarray) -> dict:
    """Every matrix, gain and constant of the loop, by name (``--target json`` and ``mat``).

    The simulated plant (``plant_*``; the design model's, ``model_*``, where the observer
    was designed on another), the sensors, the fusion, the observer as its step of the
    compiled loop (``observer_*``: ``w_hat = w + M (mu - H w)``, ``w(k+1) = Aw w_hat + Bw u
    - G (H w_hat - mu)``; a HOSM's super-twisting gains), the control law (``u = F x_hat
    + gamma sgn(c x_hat) + d_gain d_ff``) and the limits. SI units: V, s.
    """
    p, obs, ctrl, act = loop.plant, loop.observer, loop.controller, loop.actuation
    pack, cpack = obs.packing(), ctrl.packing(loop.model.n)
    out = {"tau": p.tau, "plant_Phi": p.Phi, "plant_Gamma": p.Gamma[:, 0],
           "plant_E_d": p.E_d[:, 0], "plant_C": p.C[0], "sensor_rows": loop.sensors.rows,
           "sensor_variances": loop.sensors.variances,
           "sensor_names": list(loop.sensors.names),
           "fusion_weights": np.asarray(loop.observer_input.weights, dtype=float),
           "observer_kind": type(obs).__name__, "observer_form": obs.form,
           "observer_vector_measurement": bool(pack["vector"]),
           "observer_H": pack["H"], "observer_Aw": pack["Aw"], "observer_Bw": pack["Bw"],
           "observer_M": pack["M"], "observer_G": pack["G"], "x_hat0": np.asarray(x_hat0)}
    if loop.design is not None:
        m = loop.design
        out.update(model_Phi=m.Phi, model_Gamma=m.Gamma[:, 0], model_E_d=m.E_d[:, 0],
                   model_C=m.C[0], model_sensor_rows=np.asarray(loop.model_rows))
    if pack["step"] == STEP_SUPER_TWISTING:
        tau, lam, W, rho, CE = (float(v) for v in pack["st"])
        out.update(super_twisting_lambda=lam, super_twisting_W=W, super_twisting_rho=rho,
                   C_E_tau=CE)
    elif pack["has_estimate"]:
        out.update(observer_Dprev=pack["Dprev"], observer_Dff=pack["Dff"])
    out.update(controller_kind=ctrl.kind, controller_feedforward=ctrl.feedforward)
    if cpack["step"] != STEP_OPEN:
        out.update(controller_F=np.asarray(cpack["F"], float),
                   controller_gamma=float(cpack["gamma"]),
                   controller_d_gain=float(cpack["d_gain"]))
        if cpack["sliding"]:
            out["controller_c"] = np.asarray(cpack["c"], float)
    out.update(u_max=act.u_max, slew_rate=act.slew_rate, delay=act.delay)
    if loop.gating is not None:
        out.update(gating_threshold=loop.gating.threshold,
                   gating_variances=loop.gating.variances)
    return out


def controller_state_space(loop: Loop):
    r"""The observer and control law as one linear system from the readings to u, or None.

    For a linear observer and a linear control law (no switching term), without limits
    or missing readings: with :math:`\mu = W z` (the fused or single reading; ``W = I``
    for a vector measurement) and :math:`K_w` the control law on ``w`` (its estimated
    feed-forward included),

    .. math::

        A_K = (A_w - G H + B_w K_w)(I - M H), \quad B_K = [(A_w - G H + B_w K_w) M + G] W,
        \quad C_K = K_w (I - M H), \quad D_K = K_w M W,

    plus, for ``feedforward: measured``, the input ``d`` with gain ``d_gain`` (its column
    ``B_w d_gain`` of B_K). Returns ``(A, B, C, D, inputs)``.
    """
    from smartbeam_cli.controllers.base import OpenLoop
    from smartbeam_cli.observers.linear import LinearObserver

    obs, ctrl = loop.observer, loop.controller
    if isinstance(ctrl, OpenLoop) or not isinstance(obs, LinearObserver):
        return None
    cpack = ctrl.packing(loop.model.n)
    if cpack["sliding"] and cpack["gamma"] != 0:
        return None
    no = obs.n_state
    Kw = np.zeros(no)
    Kw[:loop.model.n] = cpack["F"]
    if ctrl.feedforward == "estimated":
        Kw = Kw + cpack["d_gain"] * obs.Dff
    source = loop.observer_input
    m = len(loop.sensors)
    W = np.eye(m) if source.vector else np.asarray(source.weights, float)[None, :]
    P = np.eye(no) - obs.M @ obs.H
    A_loop = obs.Aw - obs.G @ obs.H + np.outer(obs.Bw, Kw)
    A = A_loop @ P
    B = (A_loop @ obs.M + obs.G) @ W
    C = (Kw @ P)[None, :]
    D = (Kw @ obs.M @ W)[None, :]
    inputs = [f"z_{name}" for name in loop.sensors.names]
    if ctrl.feedforward == "measured":
        B = np.hstack([B, (obs.Bw * cpack["d_gain"])[:, None]])
        D = np.hstack([D, [[cpack["d_gain"]]]])
        inputs.append("d")
    return A, B, C, D, inputs


def to_control(loop: Loop) -> dict:
    """The loop as python-control systems (``dt = tau``): plant, controller, closed loop.

    ``plant`` has inputs ``u`` and ``d`` and outputs the sensors' readings ``z_<name>``
    and ``y``; ``controller`` (a linear loop only) maps the readings (and ``d`` for a
    measured feed-forward) to ``u``; ``closed_loop`` (the same) maps ``d`` to ``y``,
    connected by :func:`control.interconnect`. Limits and faults are not linear and are
    left out. Needs the ``control`` package.

    Raises
    ------
    SmartbeamError
        python-control is not installed.
    """
    try:
        import control
    except ImportError:
        raise SmartbeamError("needs python-control: pip install control",
                             source="python-control") from None
    p = loop.plant
    names = [f"z_{name}" for name in loop.sensors.names]
    plant = control.ss(p.Phi, np.hstack([p.Gamma, p.E_d]),
                       np.vstack([loop.sensors.rows, p.C]), np.zeros((len(names) + 1, 2)),
                       dt=p.tau, inputs=["u", "d"], outputs=[*names, "y"], name="plant")
    out = {"plant": plant}
    ss = controller_state_space(loop)
    if ss is not None:
        A, B, C, D, inputs = ss
        out["controller"] = control.ss(A, B, C, D, dt=p.tau, inputs=inputs, outputs=["u"],
                                       name="controller")
        out["closed_loop"] = control.interconnect([plant, out["controller"]], inplist=["d"],
                                                  outlist=["y"], inputs=["d"], outputs=["y"],
                                                  name="closed_loop")
    return out


_BENCH = """#define _POSIX_C_SOURCE 199309L
#include "smartbeam_controller.h"
#include <stdio.h>
#include <time.h>
/* Time per sb_step (ns): best of 7 passes of STEPS steps on a sine reading. */
#define STEPS 20000
int main(void)
{
    sb_state s;
    sb_real z[SB_N_SENSORS];
    struct timespec t0, t1;
    double best = 1e300, sink = 0, ns;
    int pass, k, j;
    for (pass = 0; pass < 7; ++pass) {
        sb_init(&s);
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (k = 0; k < STEPS; ++k) {
            for (j = 0; j < SB_N_SENSORS; ++j) z[j] = (sb_real)(1e-3 * ((k * 7 + j) %% 61 - 30));
            sink += sb_step(&s, z%s);
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        ns = ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec)) / STEPS;
        if (ns < best) best = ns;
    }
    printf("%%.6g %%.17g\\n", best, sink);
    return 0;
}
"""


def time_per_step(export: CExport) -> float:
    """Measured ns per ``sb_step`` of the code compiled at -O2 on this machine (best of 7).

    Includes writing the readings (a few ns); the readings are a synthetic saw-tooth, so
    the loop does what a real one does but its numbers mean nothing.
    """
    cc = compiler()
    with tempfile.TemporaryDirectory(prefix="smartbeam-c-") as folder:
        folder = Path(folder)
        export.write(folder)
        (folder / "bench.c").write_text(_BENCH % (", 0" if export.measured_feedforward else ""))
        binary = folder / "bench"
        command = [*cc, *[f for f in CFLAGS if f != "-fPIC"], "-o", str(binary),
                   str(folder / SOURCE), str(folder / "bench.c"), "-lm"]
        _compile(command, binary, "the timing harness")
        ran = subprocess.run([str(binary)], capture_output=True, text=True, check=True,
                             timeout=60)
        return float(ran.stdout.split()[0])


def compile_command() -> str:
    """The compiler command the tests and the software-in-the-loop runs use."""
    return " ".join([*compiler(), *CFLAGS, "-shared", "-o", "libsmartbeam_controller.so",
                     SOURCE, "-lm"])


def _relative_difference(a, b) -> float:
    """Largest |a - b| over the largest |a| (NaN where both are NaN: skipped)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.all(np.isnan(a)) and np.all(np.isnan(b)):
        return 0.0
    scale = max(float(np.nanmax(np.abs(a))), 1e-300)
    return float(np.nanmax(np.abs(a - b)) / scale)


#: The signals the software-in-the-loop check compares with the reference loop.
SIL_SIGNALS = ("x", "x_hat", "y", "z", "y_meas", "u", "u_command", "s", "d_hat", "innovation")


def report(case, seed: int, precision: str = "double", scenario: str = "",
           timing: bool = True) -> tuple[CExport, dict]:
    """Export ``case``'s controller and check it in the loop: the code and ``export.json``.

    The scenario is run with ``seed`` by the reference loop and by the same loop with the
    compiled C step (each signal's largest difference, relative to its size, is
    reported), in double precision and, for ``single``, in single as well (its
    attenuation and largest command difference from double).
    """
    from smartbeam_cli.engine import simulate
    from smartbeam_cli.errors import SimulationError
    from smartbeam_cli.metrics import compute_metrics

    code = c_code(case.loop, case.x_hat0, precision, scenario)

    def run(controller=None):
        return simulate(case.loop, case.disturbance, np.random.default_rng(seed), case.x0,
                        case.x_hat0, case.bound, case.segments, controller=controller)

    sil: dict = {"seed": int(seed), "samples": len(case.disturbance), "precision": "double"}
    double_code = code if precision == "double" else c_code(case.loop, case.x_hat0, "double",
                                                            scenario)
    try:
        ref = run()
    except SimulationError as exc:
        # The loop diverges: the compiled step must fail it alike (same sample, same block).
        sil["failed"] = exc.one_line()
        try:
            run(CompiledController(double_code))
        except SimulationError as in_loop:
            sil["failed_alike"] = in_loop.one_line() == exc.one_line()
        else:
            sil["failed_alike"] = False
        return code, _report_doc(case, scenario, precision, code, sil, timing)
    double = run(CompiledController(double_code))
    sil["max_relative_difference_from_reference"] = {
        name: _relative_difference(getattr(ref, name), getattr(double, name))
        for name in SIL_SIGNALS}
    sil["attenuation_db"] = compute_metrics(double)["attenuation_db"]
    sil["reference_attenuation_db"] = compute_metrics(ref)["attenuation_db"]
    if precision == "single":
        try:
            single = run(CompiledController(code))
        except SimulationError as exc:
            sil["single_precision"] = {"failed": exc.one_line()}
        else:
            a1 = compute_metrics(single)["attenuation_db"]
            sil["single_precision"] = {
                "attenuation_db": a1,
                "attenuation_difference_db": a1 - sil["attenuation_db"],
                "max_abs_u_difference_V": float(np.max(np.abs(single.u - double.u)))}
    return code, _report_doc(case, scenario, precision, code, sil, timing)


def _report_doc(case, scenario, precision, code, sil, timing) -> dict:
    """``export.json`` (see :func:`report`)."""
    tau = case.loop.plant.tau
    doc = {"scenario": scenario, "target": "c", "precision": precision,
           "files": [HEADER, SOURCE, "export.json"], **code.info,
           "compiler_command": compile_command(),
           "deploy_command": " ".join([*compiler(), *CFLAGS[:-1], "-c", SOURCE]),
           "software_in_the_loop": sil}
    if timing:
        ns = time_per_step(code)
        doc["time_per_step_ns"] = ns
        doc["fraction_of_sample_period"] = ns * 1e-9 / tau
    return doc


TARGETS = ("c", "python-control", "mat", "json")

_LOADER = '''"""The loop exported by smartbeam as python-control systems (dt = tau).

    import smartbeam_systems
    systems = smartbeam_systems.load()          # {"plant": ..., "controller": ..., ...}
    control.bode_plot(systems["closed_loop"])

The matrices are in smartbeam_systems.npz beside this file (no pickle).
"""
from pathlib import Path

import control
import numpy as np


def load(path=None):
    """The systems in the .npz (default: the one beside this file), by name."""
    data = np.load(Path(__file__).with_suffix(".npz") if path is None else path)
    tau = float(data["tau"])
    out = {}
    for name in [str(n) for n in data["systems"]]:
        inputs = [str(s) for s in data[name + "_inputs"]]
        outputs = [str(s) for s in data[name + "_outputs"]]
        out[name] = control.ss(data[name + "_A"], data[name + "_B"], data[name + "_C"],
                               data[name + "_D"], dt=tau, inputs=inputs, outputs=outputs,
                               name=name)
    return out
'''


def _plain(value):
    """A JSON/MAT-friendly form of one of :func:`numbers`' values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if math.isinf(value) else float(value)
    return value


def files(case, seed: int, target: str, precision: str = "double", scenario: str = "",
          timing: bool = True) -> tuple[dict[str, str | bytes], dict]:
    """The files of ``smartbeam export`` for ``target`` (name -> content), and its report.

    ``c``: the header, the source and ``export.json`` (:func:`report`); ``json``:
    ``controller.json`` (:func:`numbers`, an infinite limit as null); ``mat``:
    ``controller.mat`` (:func:`scipy.io.savemat`, the same names; an infinite limit as
    Inf); ``python-control``: ``smartbeam_systems.npz`` and its loader
    ``smartbeam_systems.py`` (:func:`to_control`'s systems).
    """
    import io
    import json

    if target not in TARGETS:
        raise DesignError(f"target must be one of {TARGETS}", key="--target")
    if precision != "double" and target != "c":
        raise DesignError(f"applies to --target c only (the {target} target holds the "
                          "designed numbers in double precision)", key="--precision")
    loop = case.loop
    if target == "c":
        code, doc = report(case, seed, precision, scenario, timing)
        return ({HEADER: code.header, SOURCE: code.source,
                 "export.json": json.dumps(doc, indent=2, allow_nan=False) + "\n"}, doc)
    values = {"scenario": scenario, **numbers(loop, case.x_hat0)}
    doc = {"scenario": scenario, "target": target}
    if target in ("json", "mat"):
        doc["names"] = sorted(values)
    if target == "json":
        text = json.dumps({k: _plain(v) for k, v in values.items()}, indent=2,
                          allow_nan=False)
        return {"controller.json": text + "\n"}, doc
    if target == "mat":
        import scipy.io

        buffer = io.BytesIO()
        # Names as a cell array (a char matrix would pad them with blanks), flags as 0/1.
        mat = {k: (np.array(v, dtype=object) if isinstance(v, list) else
                   int(v) if isinstance(v, bool) else
                   v if isinstance(v, str) else np.asarray(v, dtype=float))
               for k, v in values.items()}
        scipy.io.savemat(buffer, mat, do_compression=True, oned_as="row")
        return {"controller.mat": buffer.getvalue()}, doc
    systems = to_control(loop)
    arrays: dict = {"tau": np.float64(loop.plant.tau), "systems": np.array(list(systems))}
    for name, sys in systems.items():
        arrays.update({f"{name}_A": sys.A, f"{name}_B": sys.B, f"{name}_C": sys.C,
                       f"{name}_D": sys.D,
                       f"{name}_inputs": np.array(sys.input_labels),
                       f"{name}_outputs": np.array(sys.output_labels)})
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    doc["systems"] = list(systems)
    if "controller" not in systems:
        doc["note"] = ("the observer or the control law is not linear (a HOSM observer, a "
                       "switching term): only the plant is a linear system")
    return {"smartbeam_systems.npz": buffer.getvalue(), "smartbeam_systems.py": _LOADER}, doc
