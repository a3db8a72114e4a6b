"""First Lyapunov coefficients against analytic normal forms, the Guckenheimer–Holmes planar
formula, eigenvalue differences along the branch and the amplitude of the cycle integrated
in the averaged desync system."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.stats import special_ortho_group

from analysis.arclength import ContinuationProblem, ContinuationSettings, correct_start
from analysis.branches import PointKind
from analysis.continuation import Crystalbox
from analysis.engine import continue_law
from analysis.lyapunov import Criticality, first_lyapunov_coefficient, hopf_lyapunov
from analysis.parameters import continuation_parameter

from .conftest import law

OMEGA = 1.7


def normal_form(mu: float, omega: float, l: float, b: float):
    """ẋ = μx − ωy + (x²+y²)(l x − b y), ẏ = ωx + μy + (x²+y²)(l y + b x): ż = (μ+iω)z + (l+ib)|z|²z."""

    def field(v):
        x, y = v
        s = x * x + y * y
        return np.array([mu * x - omega * y + s * (l * x - b * y), omega * x + mu * y + s * (l * y + b * x)])

    def jacobian(v):
        x, y = v
        s = x * x + y * y
        return np.array([
            [mu + s * l + 2 * x * (l * x - b * y), -omega - s * b + 2 * y * (l * x - b * y)],
            [omega + s * b + 2 * x * (l * y + b * x), mu + s * l + 2 * y * (l * y + b * x)],
        ])

    return field, jacobian


@pytest.mark.parametrize("l", [-0.7, 0.4])
def test_the_planar_normal_form_has_l1_equal_to_2l_over_omega(l):
    # With |q| = 1, q = (1, −i)/√2 and (x, y) = 2 Re(w q) give z = x + iy = √2 w, so
    # ẇ = λw + 2(l + ib)|w|²w and l1 = Re c1 / ω = 2l/ω.
    field, jacobian = normal_form(0.0, OMEGA, l, 0.3)
    result = first_lyapunov_coefficient(field, jacobian, np.zeros(2))
    assert result.coefficient == pytest.approx(2 * l / OMEGA, rel=1e-7)
    assert result.frequency == pytest.approx(OMEGA, rel=1e-14)
    assert result.criticality is (Criticality.SUPER if l < 0 else Criticality.SUB)
    assert result.error < 1e-6
    assert np.linalg.norm(result.eigenvector) == pytest.approx(1.0)
    assert np.vdot(result.adjoint, result.eigenvector) == pytest.approx(1.0)
    payload = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert set(payload) == {"lyapunov", "criticality", "frequency", "error"}
    assert payload["criticality"] == ("super" if l < 0 else "sub")


def guckenheimer_holmes(omega: float, f2, g2, f3, g3) -> float:
    """Radial coefficient a of ṙ = a r³ (GH eq. 3.4.11) for ẋ = −ωy + f, ẏ = ωx + g.

    f2 = (f_xx, f_xy, f_yy), f3 = (f_xxx, f_xyy) and g3 = (g_xxy, g_yyy) at the origin.
    """
    fxx, fxy, fyy = f2
    gxx, gxy, gyy = g2
    return (f3[0] + f3[1] + g3[0] + g3[1]) / 16 + (
        fxy * (fxx + fyy) - gxy * (gxx + gyy) - fxx * gxx + fyy * gyy
    ) / (16 * omega)


def test_a_planar_field_with_quadratic_terms_matches_the_guckenheimer_holmes_formula():
    # f = a1 x² + a2 xy + a3 y² + a4 x³ + a5 x y², g = b1 x² + b2 xy + b3 y² + b4 x² y + b5 y³.
    a = (0.8, -1.1, 0.5, -0.6, 0.3)
    b = (-0.4, 0.9, 1.2, 0.2, -0.5)
    omega = 0.9

    def field(v):
        x, y = v
        f = a[0] * x * x + a[1] * x * y + a[2] * y * y + a[3] * x**3 + a[4] * x * y * y
        g = b[0] * x * x + b[1] * x * y + b[2] * y * y + b[3] * x * x * y + b[4] * y**3
        return np.array([-omega * y + f, omega * x + g])

    def jacobian(v):
        x, y = v
        fx = 2 * a[0] * x + a[1] * y + 3 * a[3] * x * x + a[4] * y * y
        fy = -omega + a[1] * x + 2 * a[2] * y + 2 * a[4] * x * y
        gx = omega + 2 * b[0] * x + b[1] * y + 2 * b[3] * x * y
        gy = b[1] * x + 2 * b[2] * y + b[3] * x * x + 3 * b[4] * y * y
        return np.array([[fx, fy], [gx, gy]])

    radial = guckenheimer_holmes(
        omega, (2 * a[0], a[1], 2 * a[2]), (2 * b[0], b[1], 2 * b[2]), (6 * a[3], 2 * a[4]), (2 * b[3], 6 * b[4])
    )
    result = first_lyapunov_coefficient(field, jacobian, np.zeros(2))
    assert result.coefficient == pytest.approx(2 * radial / omega, rel=1e-7)


def test_a_stable_direction_with_quadratic_coupling_in_rotated_coordinates():
    # ẋ = −ωy + xz, ẏ = ωx + yz, ż = −λz + b(x² + y²): the centre manifold is z = (b/λ)ρ² + O(ρ⁴),
    # so ρ̇ = (b/λ)ρ³ and l1 = 2b/(λω); a rotation y = Q x keeps |q| = 1 and hence l1.
    omega, lam, coupling = 1.3, 0.7, -0.9
    rotation = special_ortho_group.rvs(3, random_state=7)

    def base_field(v):
        x, y, z = v
        return np.array([-omega * y + x * z, omega * x + y * z, -lam * z + coupling * (x * x + y * y)])

    def base_jacobian(v):
        x, y, z = v
        return np.array([[z, -omega, x], [omega, z, y], [2 * coupling * x, 2 * coupling * y, -lam]])

    def field(u):
        return rotation @ base_field(rotation.T @ u)

    def jacobian(u):
        return rotation @ base_jacobian(rotation.T @ u) @ rotation.T

    result = first_lyapunov_coefficient(field, jacobian, np.zeros(3))
    assert result.coefficient == pytest.approx(2 * coupling / (lam * omega), rel=1e-7)
    assert result.criticality is Criticality.SUPER
    # The same coefficient from a state away from the origin: shift the field.
    shift = np.array([0.4, -2.0, 1.1])
    moved = first_lyapunov_coefficient(lambda u: field(u - shift), lambda u: jacobian(u - shift), shift)
    assert moved.coefficient == pytest.approx(result.coefficient, rel=1e-6)


def test_a_linear_rotation_is_degenerate_and_bad_points_are_refused():
    field, jacobian = normal_form(0.0, OMEGA, 0.0, 0.0)
    assert first_lyapunov_coefficient(field, jacobian, np.zeros(2)).criticality is Criticality.DEGENERATE
    with pytest.raises(ValueError, match="not an equilibrium"):
        first_lyapunov_coefficient(*normal_form(0.0, OMEGA, -1.0, 0.0), np.array([0.5, 0.0]))
    with pytest.raises(ValueError, match="not a Hopf point"):
        first_lyapunov_coefficient(*normal_form(0.3, OMEGA, -1.0, 0.0), np.zeros(2))
    with pytest.raises(ValueError, match="no complex eigenvalues"):
        first_lyapunov_coefficient(lambda v: -v, lambda v: -np.eye(2), np.zeros(2))
    with pytest.raises(ValueError, match="step"):
        first_lyapunov_coefficient(field, jacobian, np.zeros(2), step=-1.0)


@pytest.fixture(scope="module")
def desync_hopf(desync_problem):
    control = law(desync_problem, "-k*xdot0", k=0.03)
    engine = Crystalbox(ContinuationSettings(start_values=3))  # fewer starts: the branch through the Hopf point
    result = continue_law(desync_problem, control, "k", (0.0, 0.2), engine=engine)
    (hopf,) = [p for p in result.special_points if p.kind is PointKind.HOPF]
    system, parameter = continuation_parameter(desync_problem, control, "k")
    problem = ContinuationProblem(system=system, parameter=parameter, bounds=(0.0, 0.2))
    return problem, hopf, hopf_lyapunov(problem, np.array(hopf.state), hopf.value)


def test_the_desync_hopf_is_supercritical_with_the_transversality_of_the_eigenvalues(desync_hopf):
    problem, hopf, normal = desync_hopf
    assert hopf.value == pytest.approx(0.0311938767, abs=1e-9)
    assert normal.lyapunov.criticality is Criticality.SUPER
    assert normal.lyapunov.frequency == pytest.approx(0.01467, abs=1e-5)
    assert normal.lyapunov.error < 1e-3 * abs(normal.lyapunov.coefficient)
    # σ against a finite difference of the leading eigenvalue of re-converged equilibria.
    settings = ContinuationSettings()
    h = 1e-5
    real_parts = []
    for value in (hopf.value - h, hopf.value + h):
        start = normal.state + normal.equilibrium_slope * (value - hopf.value)
        state = correct_start(problem, start, value, settings)
        assert state is not None
        real_parts.append(problem.eigenvalues(state, value)[0].real)
    assert normal.transversality == pytest.approx((real_parts[1] - real_parts[0]) / (2 * h), rel=1e-5)
    assert normal.cycle_side == -1  # the cycle exists below k*, where the equilibrium is unstable
    assert math.isnan(normal.cycle_amplitude(hopf.value + 1e-4))
    payload = json.loads(json.dumps(normal.to_json(), allow_nan=False))
    assert payload["criticality"] == "super" and payload["cycle_side"] == "below"


def _measured_cycle_amplitude(problem: ContinuationProblem, start: np.ndarray, value: float, period: float,
                              periods: int) -> float:
    """Norm of the first Fourier coefficient of the settled orbit, over one measured period."""
    solution = solve_ivp(lambda t, y: problem.field(y, value), (0.0, periods * period), start,
                         method="DOP853", rtol=1e-8, atol=1e-10, dense_output=True)
    assert solution.success
    times = np.linspace(solution.t[-1] - 4 * period, solution.t[-1], 4000)
    phase = solution.sol(times)[-1]
    centred = phase - phase.mean()
    up = np.flatnonzero((centred[:-1] < 0) & (centred[1:] >= 0))
    crossings = times[up] - centred[up] * (times[up + 1] - times[up]) / (centred[up + 1] - centred[up])
    measured = float(np.mean(np.diff(crossings)))
    nodes = 256
    samples = solution.sol(crossings[-1] - measured + measured * np.arange(nodes) / nodes)
    return float(np.linalg.norm(samples @ np.exp(-2j * np.pi * np.arange(nodes) / nodes) / nodes))


@pytest.mark.slow
def test_the_cycle_of_the_averaged_desync_system_follows_the_amplitude_law(desync_hopf):
    problem, hopf, normal = desync_hopf
    ratios = {}
    measured = {}
    for delta, periods in ((2e-4, 45), (4e-4, 25)):  # the radial relaxation rate is 2σδ
        value = hopf.value - delta
        start = normal.predicted_cycle(value, np.array([0.0]))[0]
        measured[delta] = _measured_cycle_amplitude(problem, start, value, normal.period, periods)
        ratios[delta] = measured[delta] / normal.cycle_amplitude(value)
    assert all(abs(r - 1) < 0.03 for r in ratios.values()), ratios
    assert abs(ratios[2e-4] - 1) < abs(ratios[4e-4] - 1)  # the prediction is the δ → 0 limit
    assert measured[4e-4] / measured[2e-4] == pytest.approx(math.sqrt(2), rel=0.02)
