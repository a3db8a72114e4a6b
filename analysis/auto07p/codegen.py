"""AUTO-07p's input files from an averaged system: the Fortran equation file and the constants file.

``FUNC`` evaluates the right-hand sides and their analytic derivatives with respect to
the state (``DFDU``) and every parameter (``DFDP``), printed from the sympy expressions by
:func:`sympy.fcode` (no text is evaluated anywhere). For the numerical averaging path
the right-hand side is a fast-phase mean, so ``FUNC`` runs the same trapezoid quadrature
over ``quadrature_nodes`` equally spaced phases as :meth:`AveragedSystem.vector_field`.
``PVLS`` copies the state into spare parameters (*parameter overspecification*, manual
§10.7.10) so that ``fort.7`` prints every component with 11 digits and ``UZSTOP`` can
stop the run where an amplitude reaches 0. The constants file is in AUTO's keyword
format (manual §10.1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import sympy
from sympy.printing.codeprinter import PrintMethodNotImplementedError
from sympy.printing.fortran import FCodePrinter

from crystalbox import ExpressionError

from ..averaging import AveragedSystem, AveragingMethod
from ..parameters import ContinuationParameter, system_parameter
from .settings import AutoSettings

#: AUTO keeps PAR(11) for the period of periodic solutions; never used for our values.
_RESERVED_PARAMETER = 11
_TAU = sympy.Symbol("tau", real=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class AutoProblem:
    """An averaged system laid out for AUTO: which PAR index holds what.

    Attributes
    ----------
    name
        Equation name (files ``<name>.f90``, ``c.<name>``).
    dimension, size
        NDIM = 2N − 1 and the number of oscillators N.
    parameter
        The continuation parameter; its value is ``PAR(1)``.
    parameter_indices
        Every system parameter → its PAR index (from 2; PAR(11) is skipped: AUTO's
        period). Those the continuation parameter moves are computed from ``PAR(1)``.
    monitor_indices
        PAR indices that ``PVLS`` fills with ``U(1) … U(NDIM)``.
    values
        Values of the parameters that stay fixed (written into ``STPNT``).
    source
        The Fortran 90 equation file.
    """

    name: str
    dimension: int
    size: int
    parameter: ContinuationParameter
    parameter_indices: dict[str, int]
    monitor_indices: tuple[int, ...]
    values: dict[str, float]
    source: str

    @property
    def npar(self) -> int:
        return max((*self.parameter_indices.values(), *self.monitor_indices))


class _Printer(FCodePrinter):
    """Fortran printer that writes every float with all 17 digits and no PARAMETER lines.

    sympy's printer writes a Float with its decimal precision (15 digits) and turns ``pi``
    into a ``parameter`` declaration; both would break a generated body.
    """

    def _print_Float(self, expr: sympy.Float) -> str:
        return fortran_literal(float(expr))

    def _print_NumberSymbol(self, expr: sympy.Expr) -> str:
        return fortran_literal(float(expr))

    def _print_Exp1(self, expr: sympy.Expr) -> str:
        return fortran_literal(math.e)

    def _print_Pi(self, expr: sympy.Expr) -> str:
        return fortran_literal(math.pi)


def fortran_literal(value: float) -> str:
    """A double-precision Fortran literal that reads back to exactly ``value``."""
    if not math.isfinite(value):
        raise ValueError(f"cannot write {value} as a Fortran literal")
    return f"{value:.17e}".replace("e", "d")


def _statement(target: str, expression: sympy.Expr) -> list[str]:
    printer = _Printer({"standard": 95, "source_format": "free", "strict": True})
    try:
        code = printer.doprint(expression, assign_to=sympy.Symbol(target))
    except PrintMethodNotImplementedError as error:
        raise ExpressionError(f"cannot write the averaged equations in Fortran: {error}".splitlines()[0]) from error
    return ["  " + line for line in code.splitlines()]


def _indices(names: Sequence[str], dimension: int) -> tuple[dict[str, int], tuple[int, ...]]:
    free = (i for i in range(2, 10_000) if i != _RESERVED_PARAMETER)
    indices = {name: next(free) for name in names}
    monitors = tuple(next(free) for _ in range(dimension))
    return indices, monitors


def resolve_parameter(system: AveragedSystem, parameter: str | ContinuationParameter) -> ContinuationParameter:
    """A raw system parameter name as a :class:`ContinuationParameter`; checks a given one."""
    continued = system_parameter(system, parameter) if isinstance(parameter, str) else parameter
    unknown = sorted(set(continued.symbols) - set(system.parameter_names))
    if unknown:
        raise ValueError(
            f"the system has no parameter(s) {', '.join(unknown)}; it has {', '.join(system.parameter_names)}"
        )
    return continued


def equation_file(
    system: AveragedSystem,
    parameter: str | ContinuationParameter,
    *,
    fixed: Mapping[str, float] | None = None,
    name: str = "averaged",
) -> AutoProblem:
    """Write AUTO's equation file for an averaged system, continued in ``parameter``.

    Parameters
    ----------
    system
        The averaged system (symbolic or numerical path).
    parameter
        A raw system parameter name (``"k"``, ``"c2"``) or a
        :class:`~analysis.parameters.ContinuationParameter` (an affine direction in the
        system's parameters, e.g. ``delta_omega``); its value is ``PAR(1)``.
    fixed
        Values overriding the system's parameter values (those the continuation
        parameter moves are set by it).
    name
        Equation name.

    Returns
    -------
    AutoProblem

    Raises
    ------
    ValueError
        Unknown parameter names.
    ExpressionError
        An expression that Fortran cannot express (sympy's strict printer).
    """
    continued = resolve_parameter(system, parameter)
    values = system.parameters
    if fixed:
        unknown = sorted(set(fixed) - set(values))
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(values)}")
        values.update({k: float(v) for k, v in fixed.items()})
    moved = dict(continued.direction)
    base = dict(continued.base)
    values = {k: v for k, v in values.items() if k not in moved}
    n = system.dimension
    indices, monitors = _indices(system.parameter_names, n)
    # Fortran names are case-insensitive and may clash with AUTO's arguments, so every
    # symbol gets a generated lower-case name.
    state_locals = [f"su{j + 1}" for j in range(n)]
    par_locals = {name: f"pa{i}" for name, i in indices.items()}
    mapping = {sympy.Symbol(s, real=True): sympy.Symbol(local) for s, local in zip(system.state_names, state_locals)}
    mapping |= {sympy.Symbol(p, real=True): sympy.Symbol(local) for p, local in par_locals.items()}
    numerical = system.method is AveragingMethod.NUMERICAL
    if numerical:
        mapping[_TAU] = sympy.Symbol("tq")
    known = set(mapping)

    def prepare(expression: sympy.Expr) -> sympy.Expr:
        extra = expression.free_symbols - known
        if extra:
            raise ValueError(f"expression has symbols that are neither state nor parameter: {sorted(map(str, extra))}")
        return expression.xreplace(mapping)

    def assignment(p: str) -> str:
        local = par_locals[p]
        if p not in moved:
            return f"  {local} = PAR({indices[p]})"
        if moved[p] == 1.0 and base[p] == continued.value:
            return f"  {local} = PAR(1)  ! {p} = {continued.name}"
        return (
            f"  {local} = {fortran_literal(base[p])} + {fortran_literal(moved[p])} * "
            f"(PAR(1) - {fortran_literal(continued.value)})  ! {p} moves with {continued.name}"
        )

    own = [p for p in indices if p not in moved]
    rhs = [prepare(e) for e in system.right_hand_sides]
    jac = [[prepare(e) for e in row] for row in system.jacobian_entries]
    along = [sympy.Add(*(c * sympy.diff(e, sympy.Symbol(p, real=True)) for p, c in moved.items()))
             for e in system.right_hand_sides]
    dpar = [[prepare(a)] + [prepare(sympy.diff(e, sympy.Symbol(p, real=True))) for p in own]
            for a, e in zip(along, system.right_hand_sides)]

    lines = [
        f"! AUTO-07p equation file written by crystalbox (analysis.auto07p) for {name}.",
        f"! Averaged amplitude/phase equations ({system.method.value} averaging"
        + (f", {system.quadrature_nodes}-node trapezoid rule in FUNC" if numerical else "")
        + ").",
        "! State: " + ", ".join(f"U({j + 1}) = {s}" for j, s in enumerate(system.state_names)),
        f"! PAR(1) = {continued.name} (continued). Parameters: "
        + ", ".join(f"PAR({indices[p]}) = {p}" for p in own),
        "! Monitors (PVLS): " + ", ".join(f"PAR({m}) = U({j + 1})" for j, m in enumerate(monitors)),
        "SUBROUTINE FUNC(NDIM, U, ICP, PAR, IJAC, F, DFDU, DFDP)",
        "  IMPLICIT NONE",
        "  INTEGER, INTENT(IN) :: NDIM, ICP(*), IJAC",
        "  DOUBLE PRECISION, INTENT(IN) :: U(NDIM), PAR(*)",
        "  DOUBLE PRECISION, INTENT(OUT) :: F(NDIM)",
        "  DOUBLE PRECISION, INTENT(INOUT) :: DFDU(NDIM, NDIM), DFDP(NDIM, *)",
        "  DOUBLE PRECISION :: " + ", ".join(state_locals + list(par_locals.values())),
    ]
    if numerical:
        lines += ["  DOUBLE PRECISION :: tq, acc", "  INTEGER :: node"]
    lines += [f"  {local} = U({j + 1})" for j, local in enumerate(state_locals)]
    lines += [assignment(p) for p in par_locals]

    def block(targets: list[tuple[str, sympy.Expr]], zero: list[str]) -> list[str]:
        if not numerical:
            return [line for target, e in targets for line in _statement(target, e)]
        m = system.quadrature_nodes
        out = [f"  {z} = 0.0d0" for z in zero]
        out += [f"  DO node = 0, {m - 1}", f"    tq = {fortran_literal(2 * math.pi)} * node / {m}.0d0"]
        for target, e in targets:
            out += ["  " + line for line in _statement("acc", e)]
            out.append(f"    {target} = {target} + acc")
        out.append("  END DO")
        out += [f"  {z} = {z} / {m}.0d0" for z in zero]
        return out

    lines += block([(f"F({i + 1})", e) for i, e in enumerate(rhs)], ["F"])
    lines.append("  IF (IJAC == 0) RETURN")
    lines += block(
        [(f"DFDU({i + 1}, {j + 1})", e) for i, row in enumerate(jac) for j, e in enumerate(row)], ["DFDU"]
    )
    lines.append("  IF (IJAC == 1) RETURN")
    cols = [1] + [indices[p] for p in own]
    lines += block(
        [(f"DFDP({i + 1}, {c})", e) for i, row in enumerate(dpar) for c, e in zip(cols, row)],
        [f"DFDP(:, {c})" for c in cols],
    )
    lines += ["END SUBROUTINE FUNC", ""]
    lines += [
        "SUBROUTINE STPNT(NDIM, U, PAR, T)",
        "  IMPLICIT NONE",
        "  INTEGER, INTENT(IN) :: NDIM",
        "  DOUBLE PRECISION, INTENT(INOUT) :: U(NDIM), PAR(*)",
        "  DOUBLE PRECISION, INTENT(IN) :: T",
        "  ! The start state and parameter value come from the constants file (U, PAR).",
        "  U = 0.0d0",
    ]
    lines += [f"  PAR({indices[p]}) = {fortran_literal(values[p])}  ! {p}" for p in own]
    lines += ["END SUBROUTINE STPNT", ""]
    lines += [
        "SUBROUTINE PVLS(NDIM, U, PAR)",
        "  IMPLICIT NONE",
        "  INTEGER, INTENT(IN) :: NDIM",
        "  DOUBLE PRECISION, INTENT(IN) :: U(NDIM)",
        "  DOUBLE PRECISION, INTENT(INOUT) :: PAR(*)",
    ]
    lines += [f"  PAR({m}) = U({j + 1})" for j, m in enumerate(monitors)]
    lines += ["END SUBROUTINE PVLS", ""]
    for unused in ("BCND", "ICND", "FOPT"):
        lines += [f"SUBROUTINE {unused}", f"END SUBROUTINE {unused}", ""]
    return AutoProblem(
        name=name,
        dimension=n,
        parameter=continued,
        parameter_indices=indices,
        monitor_indices=monitors,
        values=values,
        source="\n".join(lines),
        size=system.size,
    )


def _constant(value: float) -> str:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"constants must be finite, got {value}")
    return repr(value)


def constants_file(
    problem: AutoProblem,
    start_state: Sequence[float],
    start_value: float,
    bounds: tuple[float, float],
    *,
    direction: int,
    settings: AutoSettings,
) -> str:
    """AUTO's constants file (new keyword format, manual §10.1) for one direction of one branch."""
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    n = problem.dimension
    amplitudes = problem.monitor_indices[: problem.size]
    stops = [f"1: [{_constant(bounds[0])}, {_constant(bounds[1])}]"]
    if settings.stop_at_zero_amplitude:
        stops += [f"{m}: 0.0" for m in amplitudes]
    icp = ", ".join(str(i) for i in (1, *problem.monitor_indices))
    state = ", ".join(f"{j + 1}: {_constant(v)}" for j, v in enumerate(start_state))
    s = settings
    return "\n".join(
        [
            f"# AUTO-07p constants written by crystalbox (analysis.auto07p): {problem.parameter.name} "
            f"over [{bounds[0]}, {bounds[1]}], direction {direction:+d}",
            f"NDIM= {n}, IPS= 1, IRS= 0, ILP= 1",
            f"RL0= {_constant(bounds[0])}, RL1= {_constant(bounds[1])}",
            f"ICP= [{icp}]",
            f"U= {{{state}}}",
            f"PAR= {{1: {_constant(start_value)}}}",
            "NTST= 20, NCOL= 4, IAD= 0, ISP= 1, ISW= 1, IPLT= 0, NBC= 0, NINT= 0",
            f"NMX= {s.max_steps}, NPR= 0, MXBF= 0, IID= 2, ITMX= {s.location_iterations}, "
            f"ITNW= {s.newton_iterations}, NWTN= 3, JAC= 1",
            f"EPSL= {_constant(s.tolerance)}, EPSU= {_constant(s.tolerance)}, "
            f"EPSS= {_constant(s.location_tolerance)}",
            f"DS= {_constant(direction * s.step)}, DSMIN= {_constant(s.min_step)}, "
            f"DSMAX= {_constant(s.max_step)}, IADS= 1",
            f"NPAR= {problem.npar}, THL= {{}}, THU= {{}}",
            f"UZSTOP= {{{', '.join(stops)}}}",
            "",
        ]
    )
