r"""A physical smart beam: Euler-Bernoulli finite elements of a cantilever with piezo patches.

What it is for: turning geometry and materials (the paper's Tables 1-2 and Section 2, or a
user's own beam) into the continuous model ``A, B, E`` and one output row per sensor patch,
the same interface as :class:`~smartbeam_cli.plant.ContinuousPlant`. It may touch numpy,
scipy.linalg and :mod:`.errors`; nothing of the loop.

Model
-----
- **Beam**: a cantilever clamped at ``x = 0``, two-node Hermite (cubic) elements with
  deflection ``w`` and slope ``w'`` at each node; consistent mass matrices. Nodes lie at
  every patch edge (edges closer than a tenth of an element merged), and between them at
  most ``length / elements`` apart (at most 500 elements).
- **Patched sections**: a patch (which may overhang the free end: :func:`bonded`) bonded
  on the ``top`` (``z > 0``) or ``bottom`` adds its layer to the elements it covers:
  mass per length ``sum rho_i b_i t_i`` and bending stiffness
  ``sum E_i (I_i + A_i (z_i - z_n)^2)`` about the section's shifted neutral axis
  ``z_n = sum E_i A_i z_i / sum E_i A_i`` (perfect bonding, plane sections).
- **Actuator** (induced strain): a voltage ``V`` across a patch of thickness ``t_p`` gives the
  free strain ``d31 V / t_p``; on each element it covers it acts as the pair of moments
  ``M = -E_p d31 b_p (z_p - z_n) V`` on the element's end slopes (``-M`` at its left node,
  ``+M`` at its right): the work of the induced stress on the curvature.
- **Sensor** (open-circuit charge on the patch capacitance): the charge
  ``e31 b_p \int eps dx`` with ``e31 = d31 E_p`` and the patch's mid-plane strain
  ``eps = -(z_p - z_n) w''``, on the capacitance ``eps33 b_p L_p / t_p`` with
  ``eps33 = d31 / g31``, gives ``V = -g31 E_p t_p (z_p - z_n) kappa``, ``kappa`` the average
  curvature under the patch. The sensor's own field does not stiffen the beam (no
  back-coupling), and ``eps33`` is the free permittivity the two constants imply.
- **Modal reduction**: ``K phi = w^2 M phi`` (:func:`scipy.linalg.eigh`), mass-normalised;
  the first ``modes`` modes with modal damping ``zeta_i`` give the state
  ``x = [q_1, dq_1/dt, q_2, dq_2/dt, ...]`` and ``dx/dt = A x + B u + E d``.

Units: SI throughout (m, Pa, kg/m^3, m/V, V m/N); inputs and outputs in V, states in
sqrt(kg) m and sqrt(kg) m/s (modal coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from smartbeam_cli.errors import DesignError

#: Roles a patch may have.
ROLES = ("control", "disturbance", "sensor")
#: The paper's model's modal damping ratios (its Eq. 1 model's two modes).
PAPER_DAMPING = (0.0204, 0.0020)
#: The paper's Table 1 frequencies, Hz (first and second mode).
PAPER_FREQUENCIES_HZ = (5.5, 30.4)


@dataclass(frozen=True)
class Beam:
    """The host beam (paper, Table 1: aluminium).

    Parameters
    ----------
    length, width, thickness : float
        m.
    youngs_modulus : float
        Pa.
    density : float
        kg/m^3.
    """

    length: float = 0.45
    width: float = 0.0135
    thickness: float = 0.001
    youngs_modulus: float = 71e9
    density: float = 2700.0


@dataclass(frozen=True)
class Patch:
    """One bonded piezo patch (paper, Table 2: PZT).

    Parameters
    ----------
    name : str
        A sensor patch's name is the name of the sensor it gives.
    role : {"control", "disturbance", "sensor"}
    position : float
        Near edge from the clamp, m.
    side : {"top", "bottom"}
    length, width, thickness : float
        m.
    youngs_modulus : float
        Pa.
    density : float
        kg/m^3.
    d31 : float
        Piezoelectric strain constant, m/V.
    g31 : float
        Piezoelectric stress constant, V m/N.
    """

    name: str
    role: str
    position: float
    side: str = "top"
    length: float = 0.0765
    width: float = 0.0135
    thickness: float = 0.0005
    youngs_modulus: float = 47.62e9
    density: float = 7500.0
    d31: float = -247e-12
    g31: float = -9e-3


def paper_patches() -> tuple[Patch, ...]:
    """The paper's four patches (Section 2).

    Sensors at 10 and 105 mm on the bottom, the control actuator at 10 mm and the
    disturbance actuator at 375 mm on the top.
    """
    return (Patch("sensor_I", "sensor", 0.010, "bottom"),
            Patch("sensor_II", "sensor", 0.105, "bottom"),
            Patch("control", "control", 0.010, "top"),
            Patch("disturbance", "disturbance", 0.375, "top"))


@dataclass(frozen=True)
class FEModel:
    """The assembled finite-element model of the clamped beam.

    Attributes
    ----------
    nodes : ndarray (e + 1,)
        Node positions, m (the clamp is node 0).
    K, M : ndarray (2e, 2e)
        Stiffness (N/m, N, N m) and mass matrices of the free degrees of freedom
        ``[w_1, w'_1, w_2, w'_2, ...]``.
    forces : dict of str -> ndarray (2e,)
        Each actuator patch's generalised force per volt.
    outputs : dict of str -> ndarray (2e,)
        Each sensor patch's voltage per unit of the degrees of freedom.
    patches : tuple of Patch
    beam : Beam
    """

    nodes: np.ndarray
    K: np.ndarray
    M: np.ndarray
    forces: dict
    outputs: dict
    patches: tuple
    beam: Beam
    _modes: dict = field(default_factory=dict, repr=False, compare=False)

    def modes(self, count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Natural angular frequencies (rad/s) and mass-normalised mode shapes (columns).

        Shapes are signed so that each mode's tip deflection is positive.
        """
        if "all" not in self._modes:
            from scipy.linalg import eigh

            w2, phi = eigh(self.K, self.M)
            tip = phi[-2]  # the last node's deflection
            phi = phi * np.where(tip < 0, -1.0, 1.0)
            self._modes["all"] = (np.sqrt(np.maximum(w2, 0.0)), phi)
        w, phi = self._modes["all"]
        return (w, phi) if count is None else (w[:count], phi[:, :count])

    def frequencies_hz(self, count: int) -> np.ndarray:
        """The first ``count`` natural frequencies, Hz."""
        return self.modes(count)[0] / (2 * np.pi)

    def static(self, load: np.ndarray) -> np.ndarray:
        """The static deflection ``K^-1 load`` (degrees of freedom)."""
        return np.linalg.solve(self.K, load)

    def damping_matrix(self, damping) -> np.ndarray:
        """The full model's damping matrix with modal damping ``zeta_i`` on every mode."""
        w, phi = self.modes()
        zeta = damping_ratios(damping, len(w))
        MP = self.M @ phi
        return MP @ np.diag(2 * zeta * w) @ MP.T

    def frf(self, frequencies_hz, actuator: str, sensor: str, damping) -> np.ndarray:
        """The full model's frequency response sensor/actuator, V/V (no modal truncation)."""
        C = self.damping_matrix(damping)
        f, c = self.forces[actuator], self.outputs[sensor]
        out = []
        for hz in np.atleast_1d(frequencies_hz):
            s = 2j * np.pi * hz
            out.append(c @ np.linalg.solve(self.K + s * C + s * s * self.M, f))
        return np.asarray(out)


def damping_ratios(damping, count: int) -> np.ndarray:
    """``count`` modal damping ratios: those given, then the last one repeated."""
    given = list(PAPER_DAMPING if damping is None else damping)
    if not given:
        raise DesignError("give at least one damping ratio", key="plant.damping")
    return np.array([given[min(i, len(given) - 1)] for i in range(count)], dtype=float)


def _layers(beam: Beam, patches) -> list[tuple[float, float, float, float, float]]:
    """``(E, rho, width, thickness, z_centre)`` of the beam and of ``patches``."""
    out = [(beam.youngs_modulus, beam.density, beam.width, beam.thickness, 0.0)]
    for p in patches:
        z = (beam.thickness + p.thickness) / 2
        out.append((p.youngs_modulus, p.density, p.width, p.thickness,
                    z if p.side == "top" else -z))
    return out


def section(beam: Beam, patches) -> tuple[float, float, float]:
    """Bending stiffness (N m^2), mass per length (kg/m) and neutral axis (m) of a section.

    The section is made of the beam and ``patches`` (all bonded over it).
    """
    layers = _layers(beam, patches)
    EA = sum(E * b * t for E, _, b, t, _ in layers)
    z_n = sum(E * b * t * z for E, _, b, t, z in layers) / EA
    EI = sum(E * (b * t**3 / 12 + b * t * (z - z_n) ** 2) for E, _, b, t, z in layers)
    mass = sum(rho * b * t for _, rho, b, t, _ in layers)
    return EI, mass, z_n


def _check(beam: Beam, patches) -> None:
    for name in ("length", "width", "thickness", "youngs_modulus", "density"):
        value = getattr(beam, name)
        if not (np.isfinite(value) and value > 0):
            raise DesignError(f"must be a positive number, got {value!r}",
                              key=f"plant.beam.{name}")
    names = [p.name for p in patches]
    for i, p in enumerate(patches):
        key = f"plant.patches.{i}"
        if p.name in names[:i]:
            raise DesignError(f"two patches are named {p.name!r}", key=f"{key}.name")
        if p.role not in ROLES:
            raise DesignError(f"role must be one of {ROLES}, got {p.role!r}", key=f"{key}.role")
        if p.side not in ("top", "bottom"):
            raise DesignError(f"side must be top or bottom, got {p.side!r}", key=f"{key}.side")
        for attr in ("length", "width", "thickness", "youngs_modulus", "density"):
            value = getattr(p, attr)
            if not (np.isfinite(value) and value > 0):
                raise DesignError(f"must be a positive number, got {value!r}",
                                  key=f"{key}.{attr}")
        if p.width > beam.width * (1 + 1e-12):
            raise DesignError(f"{p.width:g} m is wider than the beam ({beam.width:g} m)",
                              key=f"{key}.width")
        if not 0 <= p.position < beam.length:
            raise DesignError(f"must lie on the beam, 0 <= position < {beam.length:g} m, got "
                              f"{p.position:g}", key=f"{key}.position")
        for q in patches[:i]:
            tol = 1e-9 * beam.length  # patches that touch, up to rounding, do not overlap
            if q.side == p.side and p.position < q.position + q.length - tol \
                    and q.position < p.position + p.length - tol:
                raise DesignError(f"overlaps patch {q.name!r} on the {p.side} side",
                                  key=f"{key}.position")


def bonded(beam: Beam, patch: Patch) -> float:
    """The length of ``patch`` bonded on the beam, m: a patch may overhang the free end.

    The overhang neither bends nor is strained: it is a rigid extension of the tip (its
    mass and inertia are added there), and a sensor's charge comes from its bonded part
    only while its capacitance is the whole patch's. (The paper's disturbance patch,
    76.5 mm from 375 mm, overhangs its 450 mm beam by 1.5 mm.)
    """
    return min(patch.position + patch.length, beam.length) - patch.position


#: Patch edges closer than this share of the element length are merged (a sliver element
#: between them makes the eigenproblem ill-conditioned: 10 um between two edges moved the
#: first frequency by 14 %).
MERGE_FRACTION = 0.1
#: Most elements: beyond ~500 the stiffness matrix's conditioning costs accuracy (the
#: bare beam's first frequency: 2e-8 off at 60 elements, 2e-5 at 500, 2e-3 at 2000).
MAX_ELEMENTS = 500


def _mesh(beam: Beam, patches, elements: int) -> np.ndarray:
    """The nodes: at the patch edges, and between them at most ``length / elements`` apart.

    Edges closer than MERGE_FRACTION of an element to the last one kept are merged.
    """
    h = beam.length / elements
    gap = MERGE_FRACTION * h
    edges = sorted({p.position for p in patches}
                   | {min(p.position + p.length, beam.length) for p in patches})
    kept = [0.0]
    for e in edges:
        if e - kept[-1] >= gap and beam.length - e >= gap:
            kept.append(e)
    kept.append(beam.length)
    nodes = [np.array(kept[:1])]
    for a, b in zip(kept[:-1], kept[1:], strict=True):
        k = max(1, int(np.ceil((b - a) / h - 1e-9)))
        nodes.append(np.linspace(a, b, k + 1)[1:])
    return np.concatenate(nodes)


def assemble(beam: Beam | None = None, patches=None, elements: int = 60) -> FEModel:
    """The finite-element model of ``beam`` with ``patches`` (defaults: the paper's).

    Parameters
    ----------
    beam : Beam, optional
    patches : sequence of Patch, optional
        ``()`` for a bare beam.
    elements : int
        Mesh density: nodes at most ``beam.length / elements`` apart (plus the patch
        edges), m.

    Raises
    ------
    DesignError
        A patch outside the beam, two patches overlapping on one side, a bad role.
    """
    beam = Beam() if beam is None else beam
    patches = paper_patches() if patches is None else tuple(patches)
    _check(beam, patches)
    if not 1 <= elements <= MAX_ELEMENTS:
        raise DesignError(f"must lie in 1..{MAX_ELEMENTS}, got {elements}",
                          key="plant.elements")
    nodes = _mesh(beam, patches, elements)
    n_dof = 2 * len(nodes)
    K, M = np.zeros((n_dof, n_dof)), np.zeros((n_dof, n_dof))
    forces = {p.name: np.zeros(n_dof) for p in patches if p.role != "sensor"}
    outputs = {p.name: np.zeros(n_dof) for p in patches if p.role == "sensor"}
    for e, (a, b) in enumerate(zip(nodes[:-1], nodes[1:], strict=True)):
        L, mid = b - a, (a + b) / 2
        covering = [p for p in patches if p.position < mid < p.position + p.length]
        EI, mass, z_n = section(beam, covering)
        k = EI / L**3 * np.array([[12, 6 * L, -12, 6 * L], [6 * L, 4 * L * L, -6 * L, 2 * L * L],
                                  [-12, -6 * L, 12, -6 * L], [6 * L, 2 * L * L, -6 * L, 4 * L * L]])
        m = mass * L / 420 * np.array([[156, 22 * L, 54, -13 * L],
                                       [22 * L, 4 * L * L, 13 * L, -3 * L * L],
                                       [54, 13 * L, 156, -22 * L],
                                       [-13 * L, -3 * L * L, -22 * L, 4 * L * L]])
        dof = slice(2 * e, 2 * e + 4)
        K[dof, dof] += k
        M[dof, dof] += m
        for p in covering:
            z = (beam.thickness + p.thickness) / 2 * (1 if p.side == "top" else -1) - z_n
            slopes = np.zeros(n_dof)
            slopes[2 * e + 1], slopes[2 * e + 3] = -1.0, 1.0  # theta_right - theta_left
            if p.role == "sensor":  # the charge of the bonded part on the whole electrode
                outputs[p.name] += (-p.g31 * p.youngs_modulus * p.thickness * z
                                    / p.length * slopes)
            else:
                forces[p.name] += -p.youngs_modulus * p.d31 * p.width * z * slopes
    mids = (nodes[:-1] + nodes[1:]) / 2
    for i, p in enumerate(patches):
        if not np.any((p.position < mids) & (mids < p.position + p.length)):
            raise DesignError(f"the patch covers no element: {bonded(beam, p):g} m bonded is "
                              f"shorter than the mesh resolves ({MERGE_FRACTION:g} x "
                              f"{beam.length / elements:g} m); raise plant.elements",
                              key=f"plant.patches.{i}.length")
        overhang = p.position + p.length - beam.length
        if overhang > 0:
            # The overhang is a rigid extension of the tip: its mass, the moment of its
            # mass about the tip and its moment of inertia, on the tip's w and w'.
            m = p.density * p.width * p.thickness * overhang
            tip = slice(n_dof - 2, n_dof)
            M[tip, tip] += m * np.array([[1.0, overhang / 2], [overhang / 2, overhang**2 / 3]])
    free = slice(2, n_dof)  # the clamp: w = w' = 0 at node 0
    return FEModel(nodes, K[free, free], M[free, free],
                   {k: v[free] for k, v in forces.items()},
                   {k: v[free] for k, v in outputs.items()}, patches, beam)


@dataclass(frozen=True)
class ModalModel:
    """The reduced continuous model of a beam: the loop's plant interface.

    Attributes
    ----------
    A : ndarray (2r, 2r)
    B, E : ndarray (2r, 1)
        Control and disturbance actuators, per volt.
    rows : dict of str -> ndarray (2r,)
        Each sensor patch's output row, V.
    frequencies_hz, damping : ndarray (r,)
    actuator_gains, sensor_gains : dict of str -> ndarray (r,)
        ``phi_i^T f`` per actuator and ``c phi_i`` per sensor, mode by mode.
    """

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    rows: dict
    frequencies_hz: np.ndarray
    damping: np.ndarray
    actuator_gains: dict
    sensor_gains: dict


def modal_model(fe: FEModel, modes: int, damping=None, scale=None) -> ModalModel:
    """Reduce ``fe`` to its first ``modes`` modes with modal damping.

    ``scale`` (optional, for parametric uncertainty) holds multipliers applied in modal
    form: ``"frequency"`` and ``"damping"`` arrays of ``modes``, ``"actuator_gain"`` and
    ``"sensor_gain"`` dicts of patch name -> array of ``modes``.

    Raises
    ------
    DesignError
        No control or no disturbance actuator; more modes than degrees of freedom.
    """
    roles = {p.role: p.name for p in fe.patches}
    for role in ("control", "disturbance"):
        if sum(p.role == role for p in fe.patches) != 1:
            raise DesignError(f"a loop needs exactly one patch with role {role}, got "
                              f"{sum(p.role == role for p in fe.patches)}", key="plant.patches")
    if not 1 <= modes <= fe.K.shape[0]:
        raise DesignError(f"must lie in 1..{fe.K.shape[0]} (the mesh's degrees of freedom), "
                          f"got {modes}", key="plant.modes")
    w, phi = fe.modes(modes)
    zeta = damping_ratios(damping, modes)
    scale = scale or {}
    w = w * scale.get("frequency", 1.0)
    zeta = zeta * scale.get("damping", 1.0)
    gains = {name: phi.T @ f * scale.get("actuator_gain", {}).get(name, 1.0)
             for name, f in fe.forces.items()}
    sensed = {name: c @ phi * scale.get("sensor_gain", {}).get(name, 1.0)
              for name, c in fe.outputs.items()}
    n = 2 * modes
    A, B, E = np.zeros((n, n)), np.zeros((n, 1)), np.zeros((n, 1))
    rows = {name: np.zeros(n) for name in sensed}
    for i in range(modes):
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -w[i] ** 2
        A[2 * i + 1, 2 * i + 1] = -2 * zeta[i] * w[i]
        B[2 * i + 1, 0] = gains[roles["control"]][i]
        E[2 * i + 1, 0] = gains[roles["disturbance"]][i]
        for name in rows:
            rows[name][2 * i] = sensed[name][i]
    return ModalModel(A, B, E, rows, w / (2 * np.pi), zeta, gains, sensed)
