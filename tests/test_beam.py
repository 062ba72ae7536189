"""The finite-element smart beam (smartbeam_cli.beam) against closed forms.

References: the cantilever's characteristic equation cos(bL) cosh(bL) = -1 (its roots
solved here by scipy), Euler-Bernoulli statics (tip load, uniform moment), the composite
section by the transformed-section method, and the full finite-element model's own
frequency response (no modal truncation) for the reduced model.
"""

import numpy as np
import pytest
from scipy.optimize import brentq

from smartbeam_cli.beam import Beam, Patch, assemble, bonded, modal_model
from smartbeam_cli.errors import DesignError

BARE = Beam()  # the paper's Table 1 aluminium beam
EI = BARE.youngs_modulus * BARE.width * BARE.thickness**3 / 12
RHO_A = BARE.density * BARE.width * BARE.thickness


def cantilever_roots(count):
    """The first roots b_n L of cos x cosh x + 1 = 0 (1.87510, 4.69409, 7.85476, ...)."""
    f = lambda x: np.cos(x) * np.cosh(x) + 1  # noqa: E731
    return np.array([brentq(f, (n + 0.5) * np.pi - 1.5, (n + 0.5) * np.pi + 1.5)
                     for n in range(count)])


def test_roots_are_the_textbook_ones():
    np.testing.assert_allclose(cantilever_roots(3), [1.87510, 4.69409, 7.85476], atol=1e-5)


def test_bare_beam_frequencies_match_the_analytic_cantilever_at_the_default_mesh():
    analytic = cantilever_roots(3) ** 2 / (2 * np.pi * BARE.length**2) * np.sqrt(EI / RHO_A)
    got = assemble(BARE, ()).frequencies_hz(3)
    np.testing.assert_allclose(got, analytic, rtol=1e-3)  # the 0.1 %
    assert abs(got[0] - 4.0907) < 1e-3  # 1.8751^2 / (2 pi 0.45^2) sqrt(EI / rho A)


def test_frequencies_converge_with_the_mesh_at_the_hermite_rate():
    analytic = cantilever_roots(3) ** 2 / (2 * np.pi * BARE.length**2) * np.sqrt(EI / RHO_A)
    errors = [abs(assemble(BARE, (), e).frequencies_hz(3)[2] / analytic[2] - 1)
              for e in (4, 8, 16)]
    # Cubic Hermite elements: the frequency error falls as h^4 (16x per halving).
    assert errors[0] / errors[1] > 10 and errors[1] / errors[2] > 10
    assert errors[2] < 1e-4


def test_static_tip_deflection_under_a_tip_load():
    fe = assemble(BARE, (), 7)
    load = np.zeros(fe.K.shape[0])
    load[-2] = 0.1  # N, on the tip's deflection
    w = fe.static(load)
    assert w[-2] == pytest.approx(0.1 * BARE.length**3 / (3 * EI), rel=1e-10)
    assert w[-1] == pytest.approx(0.1 * BARE.length**2 / (2 * EI), rel=1e-10)  # tip slope


def transformed_section(beam, patches):
    """Neutral axis and E I of the beam with patches, by the transformed-section method:
    each patch as aluminium ``E_p / E_b`` times as wide."""
    areas, centres, own = [beam.width * beam.thickness], [0.0], [beam.thickness**2 / 12]
    for p in patches:
        n = p.youngs_modulus / beam.youngs_modulus
        areas.append(n * p.width * p.thickness)
        side = 1 if p.side == "top" else -1
        centres.append(side * (beam.thickness + p.thickness) / 2)
        own.append(p.thickness**2 / 12)
    areas, centres, own = map(np.array, (areas, centres, own))
    z_n = areas @ centres / areas.sum()
    return z_n, beam.youngs_modulus * np.sum(areas * (own + (centres - z_n) ** 2))


def test_an_actuator_over_the_whole_beam_bends_it_at_the_closed_form_curvature():
    act = Patch("control", "control", 0.0, "top", length=BARE.length)
    sense = Patch("s", "sensor", 0.0, "bottom", length=BARE.length, thickness=0.0002,
                  youngs_modulus=60e9)  # unlike the actuator: the section is asymmetric
    fe = assemble(BARE, (act, sense), 10)
    z_n, ei = transformed_section(BARE, (act, sense))
    assert z_n > 0  # the thicker, stiffer top layer lifts the neutral axis
    z_a = (BARE.thickness + act.thickness) / 2 - z_n
    moment = -act.youngs_modulus * act.d31 * act.width * z_a  # N m per volt
    kappa = moment / ei
    w = fe.static(fe.forces["control"])  # 1 V
    assert kappa > 0  # d31 < 0: the top layer shortens, the beam bends upwards
    assert w[-2] == pytest.approx(kappa * BARE.length**2 / 2, rel=1e-9)
    assert w[-1] == pytest.approx(kappa * BARE.length, rel=1e-9)
    # The sensor's open-circuit voltage under that uniform curvature:
    # V = -g31 E_s t_s (z_s - z_n) kappa.
    z_s = -(BARE.thickness + sense.thickness) / 2 - z_n
    expected = -sense.g31 * sense.youngs_modulus * sense.thickness * z_s * kappa
    assert fe.outputs["s"] @ w == pytest.approx(expected, rel=1e-9)


def test_the_reduced_model_with_every_mode_is_the_full_model():
    fe = assemble(elements=6)
    modes = fe.K.shape[0]
    modal = modal_model(fe, modes, damping=[0.01])
    hz = np.array([3.0, 20.0, 47.0])
    full = fe.frf(hz, "disturbance", "sensor_I", [0.01])
    s = 2j * np.pi * hz
    reduced = [modal.rows["sensor_I"] @ np.linalg.solve(x * np.eye(2 * modes) - modal.A,
                                                         modal.E[:, 0]) for x in s]
    np.testing.assert_allclose(reduced, full, rtol=1e-8)


def _reduced_frf(modal, hz, key, sensor):
    col = getattr(modal, key)[:, 0]
    eye = np.eye(len(col))
    return np.array([modal.rows[sensor] @ np.linalg.solve(2j * np.pi * f * eye - modal.A, col)
                     for f in hz])


def truncation_errors():
    """The largest difference between the truncated (2 and 20 modes) and the full
    model's FRF up to 1.5 x the second mode, relative to the full one's peak, for each
    actuator and sensor: ``{modes: [errors]}``."""
    fe = assemble()
    hz = np.linspace(1.0, 37.0, 40)
    err = {2: [], 20: []}
    for actuator, key in (("control", "B"), ("disturbance", "E")):
        for sensor in ("sensor_I", "sensor_II"):
            full = fe.frf(hz, actuator, sensor, None)
            for r in err:
                err[r].append(np.max(np.abs(_reduced_frf(modal_model(fe, r), hz, key, sensor)
                                            - full)) / np.max(np.abs(full)))
    return err


def test_the_truncated_model_converges_to_the_full_one_below_its_last_mode():
    # A patch's moment pair bends the beam only under the patch when static, so the
    # higher modes' static residual is a few percent of the peak response (the
    # modal model has no feedthrough; docs/paper-notes.md quotes the measured range).
    err = truncation_errors()
    for e2, e20 in zip(err[2], err[20], strict=True):
        assert e20 < 0.04 and e20 < e2 < 0.2


def test_modal_state_space_has_the_modal_eigenvalues():
    fe = assemble()
    modal = modal_model(fe, 3, damping=[0.02, 0.01])
    w = 2 * np.pi * modal.frequencies_hz
    zeta = np.array([0.02, 0.01, 0.01])  # the last ratio repeated
    expected = np.concatenate([-zeta * w + 1j * w * np.sqrt(1 - zeta**2),
                               -zeta * w - 1j * w * np.sqrt(1 - zeta**2)])
    got = np.linalg.eigvals(modal.A)
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=1e-10)


def test_the_papers_disturbance_patch_overhangs_the_free_end():
    dist = [p for p in assemble().patches if p.role == "disturbance"][0]
    assert bonded(BARE, dist) == pytest.approx(0.075)  # 0.45 - 0.375, not 0.0765


@pytest.mark.parametrize("patches, key, reason", [
    ((Patch("a", "control", 0.5),), "plant.patches.0.position", "must lie on the beam"),
    ((Patch("a", "control", 0.1), Patch("b", "sensor", 0.15)), "plant.patches.1.position",
     "overlaps patch 'a' on the top side"),
    ((Patch("a", "control", 0.1), Patch("a", "sensor", 0.2)), "plant.patches.1.name",
     "two patches are named 'a'"),
    ((Patch("a", "control", 0.1, thickness=0.0),), "plant.patches.0.thickness", "positive"),
])
def test_bad_patches_are_refused_naming_the_key(patches, key, reason):
    with pytest.raises(DesignError) as err:
        assemble(BARE, patches)
    assert err.value.key == key and reason in err.value.reason


def test_a_loop_needs_one_control_and_one_disturbance_actuator():
    fe = assemble(BARE, (Patch("s", "sensor", 0.1, "bottom"),))
    with pytest.raises(DesignError, match="exactly one patch with role control"):
        modal_model(fe, 2)


def test_patch_edges_a_sliver_apart_are_merged_not_meshed():
    def first_two(gap):
        ps = (Patch("sensor_I", "sensor", 0.01, "bottom"),
              Patch("sensor_II", "sensor", 0.0865 + gap, "bottom"),
              Patch("control", "control", 0.01), Patch("disturbance", "disturbance", 0.375))
        return assemble(patches=ps).frequencies_hz(2)

    touching = first_two(0.0)
    # 10 um, 1 um and 0.1 um apart: before merging, a sliver element moved f1 by 14-100 %.
    for gap in (1e-5, 1e-6, 1e-7):
        np.testing.assert_allclose(first_two(gap), touching, rtol=1e-3)


def test_a_patch_the_mesh_cannot_resolve_and_one_wider_than_the_beam_are_refused():
    with pytest.raises(DesignError, match="covers no element") as err:
        assemble(BARE, (Patch("s", "sensor", 0.2, "bottom", length=1e-5),))
    assert err.value.key == "plant.patches.0.length"
    with pytest.raises(DesignError, match="wider than the beam") as err:
        assemble(BARE, (Patch("s", "sensor", 0.2, "bottom", width=0.02),))
    assert err.value.key == "plant.patches.0.width"
    with pytest.raises(DesignError, match="must lie in 1..500"):
        assemble(BARE, (), 501)


def test_an_overhang_is_a_rigid_tip_extension_and_senses_on_its_whole_capacitance():
    # A 50 mm sensor from 0.44 m: 10 mm bonded, 40 mm beyond the 0.45 m tip.
    over = Patch("s", "sensor", 0.44, "bottom", length=0.05)
    fe = assemble(BARE, (over,), 45)
    load = np.zeros(fe.K.shape[0])
    load[-2] = 1.0  # 1 N at the tip: the bonded part's curvature is that of the tip region
    w = fe.static(load)
    z_n, _ = transformed_section(BARE, (over,))
    z_s = -(BARE.thickness + over.thickness) / 2 - z_n
    # kappa = w'' = M / EI with M(x) = (L - x) N: its mean over the bonded 10 mm is the
    # slope change over it divided by 10 mm; the voltage divides the charge by 50 mm.
    theta = np.concatenate(([0.0], w[1::2]))
    i = int(np.argmin(np.abs(fe.nodes - 0.44)))
    charge_term = -over.g31 * over.youngs_modulus * over.thickness * z_s * (theta[-1] - theta[i])
    assert fe.outputs["s"] @ w == pytest.approx(charge_term / 0.05, rel=1e-9)
    # The overhang's mass m at the tip, its first and second moments about the tip.
    m = over.density * over.width * over.thickness * 0.04
    bare = assemble(BARE, (Patch("s", "sensor", 0.44, "bottom", length=0.01),), 45)
    np.testing.assert_allclose(fe.M[-2:, -2:] - bare.M[-2:, -2:],
                               m * np.array([[1, 0.02], [0.02, 0.04**2 / 3]]), rtol=1e-12)


def test_mode_shapes_are_signed_by_a_positive_tip_deflection():
    fe = assemble(elements=20)
    _, every = fe.modes()
    assert np.all(every[-2] > 0)  # the tip's deflection (the last free node's first DOF)
    assert np.any(every[-2] < 1) and np.any(every[-3] < 0)  # what another sign rule would miss
    w, phi = fe.modes(8)
    np.testing.assert_allclose(phi.T @ fe.M @ phi, np.eye(8), atol=1e-9)  # mass-normalised
    np.testing.assert_allclose(phi.T @ fe.K @ phi, np.diag(w**2), rtol=1e-9, atol=1e-9 * w[-1] ** 2)


def test_modal_multipliers_scale_what_they_name():
    fe = assemble(elements=20)
    base = modal_model(fe, 3, damping=[0.01, 0.02, 0.03])
    f = np.array([0.9, 1.1, 1.05])
    z = np.array([2.0, 0.5, 1.5])
    a, s = np.array([0.8, 1.2, 1.0]), np.array([1.3, 0.7, 0.9])
    scaled = modal_model(fe, 3, damping=[0.01, 0.02, 0.03], scale={
        "frequency": f, "damping": z, "actuator_gain": {"control": a},
        "sensor_gain": {"sensor_II": s}})
    np.testing.assert_allclose(scaled.frequencies_hz, base.frequencies_hz * f, rtol=1e-12)
    np.testing.assert_allclose(scaled.damping, [0.02, 0.01, 0.045], rtol=1e-12)
    np.testing.assert_allclose(scaled.actuator_gains["control"],
                               base.actuator_gains["control"] * a, rtol=1e-12)
    np.testing.assert_allclose(scaled.actuator_gains["disturbance"],
                               base.actuator_gains["disturbance"], rtol=1e-12)
    np.testing.assert_allclose(scaled.sensor_gains["sensor_II"],
                               base.sensor_gains["sensor_II"] * s, rtol=1e-12)
    np.testing.assert_allclose(scaled.sensor_gains["sensor_I"], base.sensor_gains["sensor_I"],
                               rtol=1e-12)
    # The state space built from them: x = [q1, dq1, q2, dq2, ...].
    w = 2 * np.pi * scaled.frequencies_hz
    for i in range(3):
        assert scaled.A[2 * i, 2 * i + 1] == 1.0
        assert scaled.A[2 * i + 1, 2 * i] == pytest.approx(-w[i] ** 2, rel=1e-12)
        assert scaled.A[2 * i + 1, 2 * i + 1] == pytest.approx(
            -2 * scaled.damping[i] * w[i], rel=1e-12)
        assert scaled.B[2 * i + 1, 0] == scaled.actuator_gains["control"][i]
        assert scaled.E[2 * i + 1, 0] == scaled.actuator_gains["disturbance"][i]
        assert scaled.rows["sensor_II"][2 * i] == scaled.sensor_gains["sensor_II"][i]
        assert scaled.rows["sensor_II"][2 * i + 1] == 0.0
    assert np.count_nonzero(scaled.B) == 3 and np.count_nonzero(scaled.A) == 9


def test_damping_ratios_repeat_the_last_and_are_floats():
    from smartbeam_cli.beam import damping_ratios

    got = damping_ratios([0, 1], 4)
    assert got.dtype == float and got.tolist() == [0.0, 1.0, 1.0, 1.0]
    assert damping_ratios(None, 3).tolist() == [0.0204, 0.0020, 0.0020]
    with pytest.raises(DesignError) as err:
        damping_ratios([], 2)
    assert err.value.key == "plant.damping"


def test_the_coarsest_mesh_and_the_edges_it_keeps():
    one = assemble(BARE, (), 1)  # one element: 2 degrees of freedom
    assert one.K.shape == (2, 2) and len(one.nodes) == 2
    # Edges exactly a tenth of an element apart are kept; closer ones are merged.
    h = BARE.length / 10
    keep = (Patch("a", "sensor", 0.1, "bottom", length=0.1 * h),)
    assert np.any(np.isclose(assemble(BARE, keep, 10).nodes, 0.1 + 0.1 * h))
    near_tip = (Patch("a", "sensor", BARE.length - 1.5 * h, "bottom", length=1.45 * h),)
    nodes = assemble(BARE, near_tip, 10).nodes
    assert nodes[-1] == BARE.length and not np.any(np.isclose(nodes, BARE.length - 0.05 * h))
    with pytest.raises(DesignError) as err:
        modal_model(assemble(BARE, (), 3), 2)
    assert err.value.key == "plant.patches"


def test_assemble_uses_the_beam_and_mesh_it_is_given():
    short = Beam(length=0.3, thickness=0.002)
    fe = assemble(short, (), 7)
    assert fe.beam == short and fe.nodes[-1] == 0.3
    # f1 scales as t / L^2: 2 x (0.45 / 0.3)^2 = 4.5 x the Table 1 beam's.
    assert fe.frequencies_hz(1)[0] == pytest.approx(4.5 * 4.090746, rel=1e-4)
    assert len(assemble(BARE, ()).nodes) == 61  # the default: 60 elements
    assert np.max(np.diff(assemble(BARE, (), 13).nodes)) <= BARE.length / 13 * (1 + 1e-12)
    assert assemble().beam == Beam()
    assert len(assemble(BARE, (), 500).nodes) == 501
    with pytest.raises(DesignError) as err:
        assemble(BARE, (), 0)
    assert err.value.key == "plant.elements"


def test_the_defaults_are_the_papers_patches():
    from smartbeam_cli.scenario import PAPER_PATCHES

    got = {(p.name, p.role, p.position, p.side) for p in assemble().patches}
    assert got == {("sensor_I", "sensor", 0.010, "bottom"),
                   ("sensor_II", "sensor", 0.105, "bottom"), ("control", "control", 0.010, "top"),
                   ("disturbance", "disturbance", 0.375, "top")}
    assert got == {(p.name, p.role, p.position, p.side) for p in PAPER_PATCHES}


@pytest.mark.parametrize("beam, key", [(Beam(length=-0.45), "plant.beam.length"),
                                       (Beam(thickness=0.0), "plant.beam.thickness"),
                                       (Beam(density=float("nan")), "plant.beam.density")])
def test_a_bad_beam_is_refused_naming_its_key(beam, key):
    with pytest.raises(DesignError) as err:
        assemble(beam, ())
    assert err.value.key == key


def test_patch_boundaries():
    # Touching on one side is not overlapping; a patch at the very tip is off the beam.
    touching = (Patch("a", "sensor", 0.1, "bottom", length=0.05),
                Patch("b", "sensor", 0.15, "bottom", length=0.05))
    assert set(assemble(BARE, touching).outputs) == {"a", "b"}  # 0.1 + 0.05 > 0.15 in floats
    with pytest.raises(DesignError, match="overlaps patch 'a'"):
        assemble(BARE, (touching[0], Patch("b", "sensor", 0.1499, "bottom", length=0.05)))
    with pytest.raises(DesignError) as err:
        assemble(BARE, (Patch("a", "sensor", BARE.length, "bottom"),))
    assert err.value.key == "plant.patches.0.position"


def test_one_mode_and_the_input_columns():
    modal = modal_model(assemble(elements=20), 1)
    assert modal.A.shape == (2, 2) and modal.B.shape == (2, 1) and modal.E.shape == (2, 1)
    assert modal.rows["sensor_I"].shape == (2,)
