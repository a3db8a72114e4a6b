"""What a worker accepts from a peer: its own bounds on a received problem.

A problem announced on the bus is the sender's word. The model's own validation
(:class:`~crystalbox.model.OscillatorNetwork`, :class:`~crystalbox.problem.Problem`, ...)
makes it *consistent*, so that no array built from it is shorter than it says; these
limits make it *affordable*: the receiver, not the sender, decides how many oscillators,
samples, steps, fit simulations and bytes one evaluation may take. A problem beyond them
is refused (:class:`LimitExceeded`, naming the field, its value and the limit) before
anything is allocated for it, and a request's laws are held to the stricter of the
problem's tree limits and the worker's.

The defaults admit every preset in ``examples/`` with room to spare and keep one
evaluation of a hostile problem far from hurting a machine (the numbers, and what the
presets need, are beside each field of :class:`WorkerLimits`). This module loads no
numpy, so that ``crystalbox worker --help`` can show them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..errors import CrystalboxError

if TYPE_CHECKING:
    from ..expression import TreeLimits
    from ..problem import Problem

#: Most candidates in one request (:class:`~crystalbox.io.protocol.EvaluationRequest`): so
#: the most laws one kernel call of a worker scores.
MAX_CANDIDATES = 4096
#: Candidates per request that :meth:`WorkerLimits.admitting` makes room for: four times the
#: dispatcher's default batch (``DispatchSettings.batch_size`` = 4), all of them fitted.
ADMITTED_BATCH = 16

# Bytes per (sample × oscillator) an evaluation holds at its peak: the sampled positions
# alone (8), or, for the trajectory costs (Kuramoto r, effort), the whole state (16), its
# finiteness mask, the centred positions and the Hilbert transform's complex arrays (~96).
_BYTES_PER_SAMPLE = {False: 8, True: 96}
# Bytes per coupling-matrix entry while the kernel's arrays are built (kappa, epsilon, the
# N × 2N linear part, its remainder and index arrays): 16 float64 arrays of N².
_BYTES_PER_COUPLING_ENTRY = 16 * 8


class LimitExceeded(CrystalboxError):
    """A received problem is beyond the receiver's limits; ``field``, ``value`` and ``limit`` say which."""

    def __init__(self, field: str, value: object, limit: object, option: str) -> None:
        super().__init__(f"{field} = {value} exceeds this worker's limit {limit} ({option})")
        self.field = field
        self.value = value
        self.limit = limit
        self.option = option


@dataclass(frozen=True, slots=True, kw_only=True)
class WorkerLimits:
    """A worker's bounds on the problems it evaluates; ``crystalbox worker --max-*`` sets them.

    Parameters
    ----------
    max_oscillators
        N. 512: the presets have 2 and 100; a dense N × N coupling of 512 is about what a
        4 MiB announcement can carry at all.
    max_samples
        ``simulation.n_samples``. 200 000: five times the paper's 40 000.
    max_window
        ``simulation.t_end - t_start``, in the model's time unit. 100 000: eleven times
        the paper's 2000 periods (9 065).
    max_steps
        ``simulation.max_steps``, per simulation. 2 000 000: four times the presets' 500 000.
    max_work
        ``max_steps`` times the terms of the vector field (:func:`step_terms`: N, the
        nonzero entries of the linear coupling, the oscillators mean-field sensors
        average), which bounds one simulation's arithmetic. 10¹⁰: the 100-oscillator
        presets need 5.2·10⁹ (10 400 terms × 500 000 steps), the paper's pair 4·10⁶; a
        simulation within it takes a few minutes of one core at most.
    max_fit_budget
        ``constant_fit.budget`` (simulations per candidate), checked when a fit is asked
        for. 200: ten times the presets' 20.
    max_request_work
        The work of one request (:func:`request_work`): the simulations it may cost (one
        per candidate, ``constant_fit.budget`` per candidate with constants to fit, one
        more for the uncontrolled reference of a problem not yet set up) times
        ``max_steps`` times the step terms, checked before anything is simulated. 10¹²:
        a batch of the dispatcher's 4 candidates, all fitted, needs at most 1.7·10¹¹
        (network-global-100 and network-hierarchical: 33 simulations × 5.2·10⁹), the
        paper's pair 3.2·10⁸; without it a request of :data:`MAX_CANDIDATES` candidates at
        ``max_fit_budget`` simulations each could hold a core for days. It bounds the
        *budgeted* steps: a preset's simulations take a small fraction of their ``max_steps``.
    max_memory_mb
        The arrays one evaluation allocates (:func:`evaluation_bytes`), in MiB. 1024: the
        presets need under 40.
    max_magnitude
        The largest ``|value|`` of a network's parameters and initial state (ω, α, β, c1,
        c2, κ, ε, the actuator gains, x(t0), ẋ(t0)) and of ``simulation.t_start``. 10⁶: the
        presets' are at most 2 (``t_start`` 0); beyond it ω² and the state bound
        (``max_abs_state``, 10⁶ by default) lose their meaning, and a time of 10¹⁷ has no
        resolution left for a sample step.
    max_nodes, max_height
        Tree limits of the laws in a request; the stricter of these and the problem's
        apply. 1000 and 64, :class:`~crystalbox.expression.TreeLimits`' defaults.

    Raises
    ------
    ValueError
        If a limit is not a positive integer (``max_height`` may be 0) or ``max_window``
        or ``max_magnitude`` is not a finite positive number.
    """

    max_oscillators: int = 512
    max_samples: int = 200_000
    max_window: float = 100_000.0
    max_steps: int = 2_000_000
    max_work: int = 10**10
    max_fit_budget: int = 200
    max_request_work: int = 10**12
    max_memory_mb: int = 1024
    max_magnitude: float = 1e6
    max_nodes: int = 1000
    max_height: int = 64

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name in _REAL_LIMITS:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                        math.isfinite(value) and value > 0):
                    raise ValueError(f"WorkerLimits.{field.name} must be a finite number > 0, got {value!r}")
                continue
            minimum = 0 if field.name == "max_height" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"WorkerLimits.{field.name} must be an integer >= {minimum}, got {value!r}")

    def tree_limits(self, problem_limits: TreeLimits) -> TreeLimits:
        """The stricter of the problem's tree limits and this worker's."""
        return dataclasses.replace(problem_limits, max_nodes=min(problem_limits.max_nodes, self.max_nodes),
                                   max_height=min(problem_limits.max_height, self.max_height))

    def check(self, problem: Problem) -> None:
        """Refuse ``problem`` if it is beyond a limit; the cheap bounds come first, so that
        nothing of the size of the problem is computed before its size is known to be affordable.

        Raises
        ------
        LimitExceeded
            Naming the first field beyond its limit, the value and the limit.
        """
        simulation = problem.simulation
        fit = problem.constant_fit
        self._within("network.size (oscillators)", problem.network.size, "max_oscillators")
        self._within("simulation.n_samples", simulation.n_samples, "max_samples")
        field, magnitude = largest_magnitude(problem)
        self._within(f"|{field}|", magnitude, "max_magnitude")
        self._within("simulation.t_end - t_start", simulation.t_end - simulation.t_start, "max_window")
        self._within("simulation.max_steps", simulation.max_steps, "max_steps")
        if fit.optimizer.value != "none":  # an unused budget costs nothing
            self._within("constant_fit.budget", fit.budget, "max_fit_budget")
        megabytes = math.ceil(evaluation_bytes(problem) / 2**20)
        self._within("the evaluation's memory (MiB)", megabytes, "max_memory_mb")
        self._within("simulation.max_steps × step terms", simulation.max_steps * step_terms(problem), "max_work")

    def admitting(self, problem: Problem) -> WorkerLimits:
        """These limits, each raised as far as ``problem`` needs and no further.

        For the local workers of ``crystalbox run``: they serve the operator's own problem,
        whatever its size, and stay bounded for anything else a peer on the bus sends.
        """
        simulation = problem.simulation
        fit = problem.constant_fit
        needs = {
            "max_oscillators": problem.network.size,
            "max_samples": simulation.n_samples,
            "max_window": simulation.t_end - simulation.t_start,
            "max_steps": simulation.max_steps,
            "max_work": simulation.max_steps * step_terms(problem),
            "max_fit_budget": fit.budget if fit.optimizer.value != "none" else 1,
            "max_request_work": request_work(problem, fitted=ADMITTED_BATCH, plain=0, set_up=True),
            "max_memory_mb": math.ceil(evaluation_bytes(problem) / 2**20),
            "max_magnitude": largest_magnitude(problem)[1],
            "max_nodes": problem.limits.max_nodes,
            "max_height": problem.limits.max_height,
        }
        return dataclasses.replace(self, **{name: max(getattr(self, name), need) for name, need in needs.items()})

    def check_request(self, problem: Problem, *, fitted: int, plain: int, set_up: bool) -> None:
        """Refuse a request whose work (:func:`request_work`) is beyond ``max_request_work``.

        ``problem`` is one :meth:`check` admitted; ``fitted`` and ``plain`` count the
        request's candidates with constants the problem's fit optimises and the others;
        ``set_up``: the problem's evaluator is not built yet (its uncontrolled reference
        is one simulation more).

        Raises
        ------
        LimitExceeded
            Naming the simulations, steps and terms the work is made of, and the limit.
        """
        work = request_work(problem, fitted=fitted, plain=plain, set_up=set_up)
        if work > self.max_request_work:
            fit = problem.constant_fit
            simulations = _simulations(problem, fitted=fitted, plain=plain, set_up=set_up)
            parts = [f"{fitted} candidate(s) fitted at constant_fit.budget {fit.budget} each"] if fitted else []
            parts += [f"{plain} not fitted"] if plain else []
            parts += ["1 uncontrolled reference"] if set_up else []
            self._within(f"the request's work ({simulations} simulations: {', '.join(parts)}; × max_steps "
                         f"{problem.simulation.max_steps} × {step_terms(problem)} step terms)", work,
                         "max_request_work")

    def _within(self, field: str, value: float, limit_name: str) -> None:
        limit = getattr(self, limit_name)
        if value > limit:
            raise LimitExceeded(field, value, limit, option_of(limit_name))

    def arguments(self) -> list[str]:
        """These limits as ``crystalbox worker`` options (for the children of ``--procs N``)."""
        return [item for field in dataclasses.fields(self)
                for item in (option_of(field.name), repr(getattr(self, field.name)))]


def option_of(field: str) -> str:
    """The ``crystalbox worker`` option that sets ``field``: ``max_memory_mb`` is ``--max-memory``."""
    return "--" + field.removesuffix("_mb").replace("_", "-")


# The limits that are real numbers (the rest are integers).
_REAL_LIMITS = ("max_window", "max_magnitude")


def largest_magnitude(problem: Problem) -> tuple[str, float]:
    """``(field, |value|)`` of the largest number among the network's and ``simulation.t_start``.

    Linear in the size of the network: :meth:`WorkerLimits.check` calls it after the
    number of oscillators is known to be within its limit.
    """
    network = problem.network
    fields = {name: getattr(network, name) for name in
              ("omega", "alpha", "beta", "actuator", "x_initial", "xdot_initial")}
    fields.update(c1=(network.c1,), c2=(network.c2,))
    fields.update(kappa=[value for row in network.kappa for value in row],
                  epsilon=[value for row in network.epsilon for value in row])
    best = ("simulation.t_start", abs(problem.simulation.t_start))
    for name, values in fields.items():
        largest = max(map(abs, values), default=0.0)
        if largest > best[1]:
            best = (f"network.{name}", largest)
    return best


def _simulations(problem: Problem, *, fitted: int, plain: int, set_up: bool) -> int:
    fit = problem.constant_fit
    per_fitted = fit.budget if fit.optimizer.value != "none" else 1
    return fitted * per_fitted + plain + int(set_up)


def request_work(problem: Problem, *, fitted: int, plain: int, set_up: bool) -> int:
    """The most arithmetic a request may cost, in step terms: its simulations × ``max_steps`` × :func:`step_terms`.

    A candidate with constants costs ``constant_fit.budget`` simulations when the problem
    fits constants (one otherwise), any other candidate one, and a problem whose
    evaluator is still to be set up (``set_up``) one more, the uncontrolled reference
    its quenching flags compare with.
    """
    simulations = _simulations(problem, fitted=fitted, plain=plain, set_up=set_up)
    return simulations * problem.simulation.max_steps * step_terms(problem)


def step_terms(problem: Problem) -> int:
    """Terms of the vector field per right-hand side: N, the nonzero entries of the linear
    part ``[−diag(ω²) + c1 κ | c2 ε]``, and the oscillators each mean-field sensor averages.

    An upper bound, up to a constant factor, of the compiled kernel's arithmetic per step
    (it multiplies uniform couplings in O(N)); counted from the problem's tuples, so that no
    array is built before :meth:`WorkerLimits.check` knows the problem is affordable.
    """
    network = problem.network
    size = network.size
    linear = 0
    for i in range(size):
        kappa, epsilon = network.kappa[i], network.epsilon[i]
        if network.c1 != 0.0:
            linear += sum(1 for j, value in enumerate(kappa) if value != 0.0 and j != i)
        # omega * omega: ``**`` raises OverflowError past 1.3e154 where the product is inf
        linear += int(-network.omega[i] * network.omega[i] + network.c1 * kappa[i] != 0.0)  # the diagonal
        if network.c2 != 0.0:
            linear += sum(1 for value in epsilon if value != 0.0)
    readings = 0
    for name in problem.primitives.sensors:
        if name.startswith("X"):  # a mean field: X, Xdot, X_c<k>, Xdot_c<k>
            cluster = name.partition("_c")[2]
            readings += size if not cluster else network.clusters[int(cluster)]
    return size + linear + readings


def evaluation_bytes(problem: Problem) -> int:
    """An estimate of the bytes one evaluation of ``problem`` allocates at its peak.

    The samples (the positions, or for trajectory costs the whole state and the Hilbert
    transform: :data:`_BYTES_PER_SAMPLE` per sample and oscillator, plus the sample times),
    the coupling arrays being built (16 float64 arrays of N²), and the per-candidate
    outputs of the largest batch (frequency and amplitude per oscillator for
    :data:`MAX_CANDIDATES` candidates, or the fit's budget if a fit is asked for and larger).
    """
    size = problem.network.size
    samples = problem.simulation.n_samples
    per_sample = _BYTES_PER_SAMPLE[problem.objectives.needs_trajectory]
    fitting = problem.constant_fit.optimizer.value != "none"
    batch = max(MAX_CANDIDATES, problem.constant_fit.budget) if fitting else MAX_CANDIDATES
    return (samples * (16 + size * per_sample) + size * size * _BYTES_PER_COUPLING_ENTRY
            + batch * size * 16)
