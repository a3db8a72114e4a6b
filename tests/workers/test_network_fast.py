"""Networks in the compiled kernel: agreement with the reference, dense and sparse coupling,
and the 100-oscillator preset (synchronised uncontrolled, de-synchronised by mean-field feedback)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from crystalbox import CostKind, evaluate, load_config, parse_config, parse_infix
from crystalbox.evaluation import UNCONTROLLED
from workers.fast import FastEvaluator

from ..conftest import EXAMPLES


def _network_problem(tolerance: float | None = None):
    """Ten oscillators in two clusters, hierarchical velocity coupling, cluster sensors."""
    data = {
        "oscillators": {"count": 10, "clusters": [5, 5], "alpha": 0.5, "beta": 1.0,
                        "omega": {"distribution": "normal", "mean": 1.0, "std": 0.03, "seed": 11},
                        "x_initial": {"distribution": "uniform", "low": -2.0, "high": 2.0, "seed": 12},
                        "xdot_initial": 0.0},
        "coupling": {"c1": 0.02, "kappa": {"topology": "ring"},
                     "c2": 0.2, "epsilon": {"topology": "hierarchical", "inside": 0.1, "between": 0.02}},
        "control": {"sensors": ["X", "Xdot", "Xdot_c0", "xdot3"], "actuator": {"cluster": 1, "gain": 1.5}},
        "simulation": {"t_end": 120.0, "n_samples": 1201, "rtol": 1e-10, "atol": 1e-12},
        "kernel": {"rtol": tolerance or 1e-6, "atol": (tolerance or 1e-6) * 1e-3},
        "measure": {"transient_fraction": 0.3},
        "objectives": {"costs": ["mean_r", "one_minus_mean_r", "effort", "length"]},
        "gp": {"seed": 1},
    }
    return parse_config(data).problem


LAWS = ["0.0", "-0.3*Xdot", "sin(k*Xdot_c0) + -0.1*xdot3", "0.2*X*Xdot"]


def test_fast_and_reference_agree_on_r_and_effort_for_ten_oscillators():
    problem = _network_problem(tolerance=1e-9)
    fast = FastEvaluator(problem)
    for formula in LAWS:
        law = parse_infix(formula, problem.primitives, {"k": 0.8})
        reference, compiled = evaluate(problem, law), fast.evaluate(law)
        assert reference.penalty is None and compiled.penalty is None
        mean_r, one_minus, effort, length = compiled.costs
        assert one_minus == pytest.approx(1 - mean_r, abs=1e-15) and length == law.length
        np.testing.assert_allclose(compiled.costs, reference.costs, rtol=1e-8, atol=1e-9, err_msg=formula)
        np.testing.assert_allclose(compiled.omega, reference.omega, rtol=1e-6)


def test_sparse_coupling_is_the_dense_product():
    problem = _network_problem()
    sparse, dense = FastEvaluator(problem, dense_max_size=0), FastEvaluator(problem, dense_max_size=10)
    assert sparse.arrays.sparse and not dense.arrays.sparse
    assert sparse.arrays.nonzeros < dense.arrays.nonzeros
    for formula in LAWS:
        law = parse_infix(formula, problem.primitives, {"k": 0.8})
        a, b = sparse.trajectory(law), dense.trajectory(law)
        # same method, same steps; only the summation order differs (rounding)
        assert a.steps == b.steps
        np.testing.assert_allclose(a.states, b.states, rtol=1e-7, atol=1e-9)


def test_mean_field_sensors_read_the_population_in_the_kernel():
    """u = Xdot_c0 in the kernel is the cluster mean of the trajectory's own velocities."""
    problem = dataclasses.replace(_network_problem(), objectives=dataclasses.replace(
        _network_problem().objectives, costs=(CostKind.EFFORT,)))
    fast = FastEvaluator(problem)
    law = parse_infix("Xdot_c0", problem.primitives)
    trajectory = fast.trajectory(law)
    start = int(0.3 * len(trajectory.t))
    expected = np.mean(trajectory.xdot[start:, :5].mean(axis=1) ** 2)
    assert fast.evaluate(law).costs[0] == pytest.approx(expected, rel=1e-12)


@pytest.fixture(scope="module")
def global_100():
    return FastEvaluator(load_config(EXAMPLES / "network-global-100.toml").problem)


def test_uncontrolled_population_is_synchronised(global_100):
    evaluation = global_100.evaluate(UNCONTROLLED)
    assert evaluation.penalty is None
    mean_r, effort, _ = evaluation.costs
    assert mean_r > 0.9 and effort == 0.0


def test_linear_mean_field_feedback_desynchronises(global_100):
    """Scan u = k·Ẋ: positive k reinforces the coupling, negative k beyond a threshold
    cancels it (k = −c2 removes the mean-field term) and r falls below 0.3."""
    problem = global_100.problem
    law = parse_infix("k*Xdot", problem.primitives)
    gains = [0.2, 0.1, -0.05, -0.1, -0.2, -0.4]
    scan = {k: global_100.evaluate(law.with_constants({"k": k})).costs for k in gains}
    assert all(costs[0] > 0.9 for k, costs in scan.items() if k > 0)
    best = min(gains, key=lambda k: scan[k][0])
    assert best < 0 and scan[best][0] < 0.3
    assert scan[-0.2][0] < 0.3  # the gain the GP run is compared with


def test_a_coupling_without_sparse_structure_stays_dense(rng):
    weights = rng.normal(0.0, 0.1, size=(10, 10)).tolist()  # every entry different: no uniform part
    data = {
        "oscillators": {"count": 10, "omega": {"distribution": "uniform", "low": 0.9, "high": 1.1, "seed": 1},
                        "alpha": 0.5, "beta": 1.0, "x_initial": 1.0, "xdot_initial": 0.0},
        "coupling": {"c2": 1.0, "epsilon": weights},
        "control": {"sensors": ["Xdot"]},
        "simulation": {"t_end": 10.0, "n_samples": 101},
        "gp": {"seed": 1},
    }
    problem = parse_config(data).problem
    # CSR would index more entries than the dense product multiplies
    assert not FastEvaluator(problem, dense_max_size=0, flag_quenching=False).arrays.sparse
    # a half-filled 0/1 matrix is sparse once its majority value is taken out
    data["coupling"]["epsilon"] = {"topology": "random", "probability": 0.8, "seed": 2, "form": "adjacency"}
    arrays = FastEvaluator(parse_config(data).problem, dense_max_size=0, flag_quenching=False).arrays
    assert arrays.sparse and arrays.uniform[1] == 1.0 and arrays.nonzeros < 60
