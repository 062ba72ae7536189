"""The engine: one plain loop over preallocated arrays, composing the blocks."""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from smartbeam_cli.actuator import Actuation
from smartbeam_cli.baseline import (
    DIVERGED,
    divergence_bound,
    open_loop_output,
    open_loop_stable,
)
from smartbeam_cli.controllers.base import Controller
from smartbeam_cli.digital import DigitalController
from smartbeam_cli.errors import SimulationError
from smartbeam_cli.faults import fault_table
from smartbeam_cli.fusion import Gating, MinimumVarianceFusion, ObserverInput
from smartbeam_cli.observers.base import Observer
from smartbeam_cli.plant import DiscretePlant
from smartbeam_cli.sensors import SensorArray

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True)
class Loop:
    """The blocks of one closed (or open) loop, ready to simulate.

    Attributes
    ----------
    plant : DiscretePlant
        The simulated plant (also the observer's and controller's model unless
        ``design`` is given).
    sensors : SensorArray
        The sensors read each sample (their rows in the plant's coordinates).
    observer_input : ObserverInput
        Fusion of all sensors, or one selected sensor (rows in the design model's
        coordinates).
    observer : Observer
        State observer.
    controller : Controller
        Controller (``OpenLoop`` for none).
    """

    plant: DiscretePlant
    sensors: SensorArray
    observer_input: ObserverInput
    observer: Observer
    controller: Controller
    #: Delay and limits between the controller and the plant (default: none).
    actuation: Actuation | None = None
    #: Fault-tolerant fusion's test (default: every reading is used).
    gating: Gating | None = None
    #: The model the observer and controller were designed on, when it is not the plant
    #: (``design_model:``); x_hat lives in its coordinates.
    design: DiscretePlant | None = None
    #: The sensors' rows in the design model's coordinates (with ``design``).
    design_rows: np.ndarray | None = None

    def __post_init__(self):
        if self.actuation is None:
            object.__setattr__(self, "actuation", Actuation(self.plant.tau))
        if (self.design is None) != (self.design_rows is None):
            raise ValueError("give design and design_rows together")

    @property
    def model(self) -> DiscretePlant:
        """The observer's and controller's model: ``design``, or the plant itself."""
        return self.plant if self.design is None else self.design

    @property
    def model_rows(self) -> np.ndarray:
        """The sensors' rows as the observer sees them, (m, n_model)."""
        return self.sensors.rows if self.design_rows is None else self.design_rows


@dataclass(frozen=True)
class LoopCase:
    """One loop to simulate, with its disturbance, initial conditions and state bound.

    What both engines take: :func:`simulate` (this module) and
    :mod:`smartbeam_cli.batch`.
    """

    loop: Loop
    disturbance: np.ndarray
    x0: np.ndarray
    x_hat0: np.ndarray
    #: Largest allowed ``|x_i|`` and ``|x_hat_i|``; None: the bound beyond which the
    #: run has diverged (:func:`smartbeam_cli.baseline.divergence_bound`, see ``bound``).
    state_bound: float | None = None
    #: Exclusive end sample of each excitation segment (default: one segment, all N).
    segment_ends: tuple[int, ...] = ()
    #: A test signal added to the applied control input, V (N,); the reference loop only.
    control_drive: np.ndarray | None = None

    @functools.cached_property
    def bound(self) -> float:
        """``state_bound``, or where it is None :func:`~smartbeam_cli.baseline.divergence_bound`."""
        return divergence_bound(self) if self.state_bound is None else float(self.state_bound)

    @property
    def segments(self) -> tuple[int, ...]:
        """Exclusive end sample of each excitation segment; the last is N."""
        return tuple(self.segment_ends) or (len(self.disturbance),)

    @property
    def open_loop(self) -> bool:
        """The loop has no controller (u = 0): each run is its own open-loop baseline."""
        return self.loop.controller.kind == "none"


@dataclass
class SimulationResult:
    """Named signals of one run, one row per sample ``k = 0..N-1``.

    Attributes
    ----------
    t : ndarray (N,)
        Time, s.
    d : ndarray (N,)
        Disturbance actuator drive, V.
    x, x_hat : ndarray (N, n)
        True state and the estimate used by the controller at sample k.
    y, y_hat : ndarray (N,)
        True controlled output ``C x`` and its estimate ``C x_hat``, V.
    y_meas : ndarray (N,)
        The observer's measurement (fused or single sensor), V.
    z : ndarray (N, m)
        Each sensor's measurement, V.
    u : ndarray (N,)
        Control input applied to the plant, V (after delay and limits).
    u_command : ndarray (N,)
        The controller's command of each sample, V.
    s : ndarray (N,)
        Sliding variable ``c^T x_hat`` (NaN in open loop).
    d_hat : ndarray (N,)
        The observer's estimate of ``d(k)`` (known at sample k+1; NaN if none).
    innovation : ndarray (N,)
        ``c x_hat_prior(k) - y_meas(k)``: prediction error before the sample's correction.
    y_open_loop : ndarray (N,)
        The open-loop baseline: the output of the same plant, disturbance and initial
        state with u = 0 (:mod:`smartbeam_cli.baseline`), V.
    segment_ends : tuple of int
        Exclusive end sample of each excitation segment.
    open_loop : bool
        The loop has no controller (the run is its own baseline).
    """

    t: np.ndarray
    d: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    y: np.ndarray
    y_hat: np.ndarray
    y_meas: np.ndarray
    z: np.ndarray
    u: np.ndarray
    s: np.ndarray
    d_hat: np.ndarray
    innovation: np.ndarray
    y_open_loop: np.ndarray
    u_command: np.ndarray | None = None
    #: Share of the samples at which the actuator was at a limit.
    saturation_fraction: float = 0.0
    #: Per sensor, the share of the samples at which gating left it out (None: no gating).
    rejected_fraction: np.ndarray | None = None
    #: A delay or a limit acts between the controller and the plant (``u_cmd`` is written).
    actuated: bool = False
    segment_ends: tuple[int, ...] = ()
    open_loop: bool = False
    #: The plant's open loop is stable (else there is no baseline to attenuate against).
    open_loop_stable: bool = True
    sensor_names: list[str] = field(default_factory=list)
    fused: bool = False
    #: The observer was designed on a model other than the plant: x_hat and x have
    #: different coordinates (no state error).
    separate_design: bool = False

    def columns(self) -> dict[str, np.ndarray]:
        """The columns of ``timeseries.csv``, in order: name -> one value per sample."""
        cols = {"t": self.t, "d": self.d, "y": self.y, "y_open_loop": self.y_open_loop,
                "u": self.u, "s": self.s, "yhat": self.y_hat, "dhat": self.d_hat,
                "y_meas": self.y_meas}
        if self.actuated:  # the command differs from the applied drive
            cols = {**{k: cols[k] for k in ("t", "d", "y", "y_open_loop", "u")},
                    "u_cmd": self.u_command, **cols}
        for i in range(self.x.shape[1]):
            cols[f"x{i + 1}"] = self.x[:, i]
        for i in range(self.x_hat.shape[1]):  # the design model's states
            cols[f"xhat{i + 1}"] = self.x_hat[:, i]
        for i, name in enumerate(self.sensor_names):
            cols[f"z_{name}"] = self.z[:, i]
        if self.fused:
            cols["z_fused"] = self.y_meas
        return cols

    def to_pandas(self) -> pd.DataFrame:
        """One row per sample with the columns of ``timeseries.csv`` (:meth:`columns`)."""
        import pandas as pd

        return pd.DataFrame(self.columns())


def simulate(loop: Loop, disturbance: np.ndarray, rng: np.random.Generator,
             x0: np.ndarray | None = None, x_hat0: np.ndarray | None = None,
             state_bound: float | None = None,
             segment_ends: tuple[int, ...] = (), controller=None,
             control_drive: np.ndarray | None = None) -> SimulationResult:
    """Simulate ``len(disturbance)`` samples of the loop.

    Per sample ``k``: measure, fuse, correct the estimate (current-form
    observers), compute ``u(k)``, predict, and advance the plant with ``u(k)``
    and ``d(k)``. One more measurement and correction after the last sample
    gives the observer's estimate of the last ``d``.

    Parameters
    ----------
    loop : Loop
        The blocks.
    disturbance : ndarray (N,)
        ``d(k)``, V.
    rng : numpy.random.Generator
        Source of all measurement noise (drawn once, before the loop).
    x0, x_hat0 : ndarray (n,), optional
        Initial state and initial estimate (zeros by default).
    state_bound : float, optional
        Largest allowed ``|x_i|`` and ``|x_hat_i|``; beyond it (or on NaN/inf) the
        run stops. Default: the bound beyond which the run has diverged
        (:func:`smartbeam_cli.baseline.divergence_bound`), as for a :class:`LoopCase`.
    segment_ends : tuple of int, optional
        Exclusive end sample of each excitation segment (default: one segment).
    control_drive : ndarray (N,), optional
        A test signal added to the control input the plant receives, V (a signal
        generator summed into the amplifier's input, for identification records: the
        controller does not know it). ``u`` records the sum.
    controller : callable, optional
        Builds the loop's digital part from ``(loop, x_hat0)``: by default
        :class:`~smartbeam_cli.digital.DigitalController`; the exported C code's
        (:func:`smartbeam_cli.export.compiled`) has the same interface.

    Raises
    ------
    SimulationError
        Naming the sample, its time and the block whose output went wrong.

    Returns
    -------
    SimulationResult
    """
    plant, obs, ctrl = loop.plant, loop.observer, loop.controller
    n, N, m = plant.n, len(disturbance), len(loop.sensors)
    d = np.asarray(disturbance, dtype=float)
    if state_bound is None:
        state_bound = LoopCase(loop, d, np.zeros(n) if x0 is None else x0,
                               np.zeros(loop.model.n) if x_hat0 is None else x_hat0, None,
                               segment_ends).bound
    noise = loop.sensors.draw_noise(rng, N + 1)
    faults = fault_table(loop.sensors.faults, plant.tau, N + 1)
    x = np.zeros((N + 1, n))
    x[0] = 0.0 if x0 is None else x0
    x_hat = np.zeros((N, loop.model.n))
    z = np.zeros((N + 1, m))
    y_meas = np.zeros(N + 1)
    u, u_cmd, applied = np.zeros(N), np.zeros(N), np.zeros(N)
    s = np.full(N, np.nan)
    innovation = np.zeros(N)
    d_hat = np.full(N, np.nan)
    digital = (DigitalController if controller is None else controller)(
        loop, np.zeros(loop.model.n) if x_hat0 is None else x_hat0)
    gate, act = loop.gating, loop.actuation
    queue = deque([0.0] * act.delay)  # the computation delay: v(k - delay) .. v(k-1)
    held = np.zeros(m)  # each sensor's last reading, for a stuck fault
    rejected = np.zeros(m)

    def read(k):
        """Sample k's readings as they reach the controller (NaN where none exists)."""
        nonlocal held
        reading = loop.sensors.measure(x[k], noise[k], faults.noise_scale[k], faults.offset[k])
        reading = np.where(faults.stuck[k], held, reading)
        present = faults.present[k]
        held = np.where(present, reading, held)
        return np.where(present, reading, np.nan)

    for k in range(N):
        z[k] = read(k)
        v = digital.step(z[k], d[k])
        if gate is not None:
            rejected += faults.present[k] & ~digital.accepted
        x_hat[k], u_cmd[k], s[k] = digital.x_hat, digital.u_command, digital.s
        y_meas[k], innovation[k] = digital.y_meas, digital.innovation
        if k > 0:
            d_hat[k - 1] = digital.d_hat
        queue.append(v)
        applied[k] = queue.popleft()
        u[k] = applied[k] if control_drive is None else applied[k] + control_drive[k]
        x[k + 1] = plant.step(x[k], u[k], d[k])
        _check(k, plant.tau, state_bound, x_hat=x_hat[k], u=u_cmd[k], x=x[k + 1])

    if obs.has_disturbance_estimate:
        d_hat[N - 1] = digital.finish(read(N))
    # At a limit: the applied u(k) differs from the command of sample k - delay.
    at_limit = int(np.count_nonzero(applied != np.concatenate((np.zeros(act.delay),
                                                               u_cmd))[:N]))

    return SimulationResult(
        t=np.arange(N) * plant.tau, d=d, x=x[:N], x_hat=x_hat, y=x[:N] @ plant.C[0],
        y_hat=x_hat @ loop.model.C[0], y_meas=y_meas[:N], z=z[:N], u=u, s=s, d_hat=d_hat,
        innovation=innovation, u_command=u_cmd, saturation_fraction=at_limit / N if N else 0.0,
        actuated=act.limited or act.delay > 0,
        rejected_fraction=rejected / N if gate is not None and N else None,
        y_open_loop=open_loop_output(plant.Phi, plant.E_d, plant.C, d,
                                     np.zeros(n) if x0 is None else x0),
        segment_ends=tuple(segment_ends) or (N,), open_loop=ctrl.kind == "none",
        open_loop_stable=open_loop_stable(plant.Phi),
        sensor_names=list(loop.sensors.names),
        fused=isinstance(loop.observer_input, MinimumVarianceFusion),
        separate_design=loop.design is not None,
    )


_BLOCKS = {"x_hat": "observer (state estimate)", "u": "controller (control input)",
           "x": "plant (state)"}


def _check(k: int, tau: float, bound: float, x_hat, u, x) -> None:
    """Stop the run at the first non-finite or out-of-bound signal, naming its block."""
    # One cheap test per sample (NaN fails every comparison); the rare failure is
    # then located block by block, in loop order.
    worst = float(np.max(np.abs(np.concatenate((x_hat, x)))))
    if worst <= bound and math.isfinite(worst) and math.isfinite(u):
        return
    for name, value in (("x_hat", x_hat), ("u", u), ("x", x)):
        value = np.asarray(value)
        if not np.all(np.isfinite(value)):
            raise SimulationError(f"sample {k} (t = {k * tau:.6g} s): {_BLOCKS[name]} became "
                                  "non-finite")
        if name != "u" and np.max(np.abs(value)) > bound:
            raise SimulationError(f"sample {k} (t = {k * tau:.6g} s): {_BLOCKS[name]} exceeds "
                                  f"the bound {bound:g}: {DIVERGED}")
