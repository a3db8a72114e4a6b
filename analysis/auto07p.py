"""AUTO-07p as a second continuation engine for the averaged amplitude/phase equations.

The paper tracked its branches with AUTO-07p (Doedel et al., *AUTO-07p: Continuation and
bifurcation software for ordinary differential equations*, 2007; the manual is
``/usr/share/doc/auto-07p/auto.pdf.gz`` of the Debian package). This module runs the same
tool on an :class:`~analysis.averaging.AveragedSystem` and reads its answer into the
result types of :mod:`analysis.branches`, so that the native engine can be checked
against it point by point.

How it is run
-------------
AUTO's Python front end is not needed: an AUTO run is the user's equation file compiled
and linked against AUTO's Fortran objects (``$AUTO_DIR/lib/*.o``), then executed with
the constants file on standard input (exactly what AUTO's ``@r`` command does through
``cmds.make``). The numbers come back in three text files: ``fort.7`` (one row per
continuation step: branch, point number, type, label, the parameter, the L2 norm, the
state, the overspecified parameters; a negative point number means stable), ``fort.8``
(restart data of the labelled points, not needed here) and ``fort.9`` (diagnostics:
eigenvalues per step and whether a special point's location converged).

* Equation file: ``FUNC`` evaluates the right-hand sides and their analytic derivatives
  with respect to the state (``DFDU``) and every parameter (``DFDP``), printed from the
  sympy expressions by :func:`sympy.fcode` (no text is evaluated anywhere). For the
  numerical averaging path the right-hand side is a fast-phase mean, so ``FUNC`` runs the
  same trapezoid quadrature over ``quadrature_nodes`` equally spaced phases as
  :meth:`AveragedSystem.vector_field`. ``PVLS`` copies the state into spare parameters
  (*parameter overspecification*, manual §10.7.10) so that ``fort.7`` prints every
  component with 11 digits and ``UZSTOP`` can stop the run where an amplitude reaches 0.
* Constants file: ``IPS=1`` (stationary solutions of an ODE, so Hopf points are
  detected), ``ILP=1`` (folds), ``ISP=1`` (branch and Hopf points), ``MXBF=0`` (no
  automatic branch switching: the branches are the ones through the given starts),
  ``UZSTOP`` at the parameter bounds and at zero amplitudes, the start state and
  parameter value as ``U``/``PAR`` overrides.
* Each start is continued twice (``DS`` > 0 and < 0) and the two halves are joined into
  one :class:`~analysis.branches.Branch`. AUTO does not notice that a branch closed on
  itself (an isola), so a return to the start is detected here and the branch cut there.

Kinds: AUTO's ``LP`` is a fold, ``HB`` a Hopf point, ``BP`` a branch point; the first
and last rows of the joined branch are end points (``UZ`` at a bound or at an amplitude
0, ``EP``/``MX`` where AUTO gave up). Near a zero amplitude the ψ equations (which divide
by R_j) make AUTO's behaviour depend on rounding: it may stop at R_j = 0, label a
spurious fold at R_j ≈ 1e-10, or step across zero. Every run is therefore cut at its
first amplitude below :data:`ZERO_AMPLITUDE` (or at the interpolated crossing), which
becomes an end point with :attr:`EndReason.ZERO_AMPLITUDE`: the locked state is born
from the trivial state there, not at an ordinary fold, as the native engine reports it.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy
from sympy.printing.codeprinter import PrintMethodNotImplementedError
from sympy.printing.fortran import FCodePrinter

from crystalbox import ControlLaw, CrystalboxError, ExpressionError, Problem

from .averaging import AMPLITUDE_FLOOR, AveragedSystem, AveragingMethod
from .branches import Branch, ContinuationResult, EndReason, PointKind, SpecialPoint
from .parameters import ContinuationParameter, continuation_parameter, system_parameter

logger = logging.getLogger(__name__)

ENGINE = "auto07p"
#: Where Debian's ``auto-07p`` package puts AUTO (overridden by ``$AUTO_DIR``).
DEFAULT_AUTO_DIR = Path("/usr/lib/auto-07p")
#: AUTO keeps PAR(11) for the period of periodic solutions; never used for our values.
_RESERVED_PARAMETER = 11
#: An amplitude below this where AUTO labels or ends a point counts as zero: AUTO locates
#: the zero crossing of an amplitude to ~1e-15, a regular point has amplitudes of order 1.
ZERO_AMPLITUDE = 1e-7
_TAU = sympy.Symbol("tau", real=True)
#: AUTO's numerical solution types (manual, table 6.1).
_TYPE_CODES = {1: "BP", 2: "LP", 3: "HB", 4: "RG", -4: "UZ", 9: "EP", -9: "MX", 0: ""}


class Auto07pError(CrystalboxError):
    """AUTO-07p is missing, or compiling or running an AUTO problem failed (the message says which)."""


# --------------------------------------------------------------------------- availability


def auto_directory() -> Path:
    """AUTO's installation directory: ``$AUTO_DIR`` if set, else Debian's ``/usr/lib/auto-07p``."""
    value = os.environ.get("AUTO_DIR")
    return Path(value) if value else DEFAULT_AUTO_DIR


def _fortran_compiler() -> str | None:
    return shutil.which(os.environ.get("FC", "gfortran"))


def _library_objects(directory: Path) -> list[Path]:
    return sorted((directory / "lib").glob("*.o"))


def auto07p_available() -> tuple[bool, str]:
    """Whether AUTO-07p can be run here, and why not when it cannot.

    Returns
    -------
    (bool, str)
        ``(True, description)`` when AUTO's Fortran objects and a Fortran compiler are
        found; else ``(False, reason)`` with what to install.
    """
    directory = auto_directory()
    objects = _library_objects(directory)
    if not any(o.name == "main.o" for o in objects):
        return False, (
            f"AUTO-07p library objects not found in {directory / 'lib'} "
            "(install the Debian package: apt-get install auto-07p gfortran, or set AUTO_DIR)"
        )
    compiler = _fortran_compiler()
    if compiler is None:
        return False, f"no Fortran compiler ({os.environ.get('FC', 'gfortran')}) on PATH (apt-get install gfortran)"
    return True, f"AUTO-07p in {directory} ({len(objects)} objects), compiler {compiler}"


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True, slots=True, kw_only=True)
class AutoSettings:
    """AUTO constants of a one-parameter continuation (names of the AUTO constants in brackets).

    Parameters
    ----------
    step
        First step along the branch, pseudo-arclength in (parameter, state) [DS].
    min_step, max_step
        Step bounds [DSMIN, DSMAX].
    max_steps
        Steps per direction [NMX].
    tolerance
        Newton convergence of parameter and state, relative [EPSL, EPSU].
    location_tolerance
        Convergence of the location of special points [EPSS].
    location_iterations
        Iterations allowed to locate a special point [ITMX].
    newton_iterations
        Corrector iterations per step [ITNW].
    stop_at_zero_amplitude
        Stop where an amplitude reaches zero (the polar coordinates end there).
    closure_tolerance
        A branch that comes back within this distance (max-norm, phases modulo 2π) of its
        start after leaving it is closed; None switches the check off.
    timeout
        Seconds allowed to compile, and to each AUTO run.
    workdir
        Keep the equation, constants and output files here (for inspection) instead of a
        temporary directory that is removed.
    """

    step: float = 1e-3
    min_step: float = 1e-7
    max_step: float = 1e-2
    max_steps: int = 3000
    tolerance: float = 1e-10
    location_tolerance: float = 1e-9
    location_iterations: int = 20
    newton_iterations: int = 8
    stop_at_zero_amplitude: bool = True
    closure_tolerance: float | None = 1e-3
    timeout: float = 60.0
    workdir: Path | None = None

    def __post_init__(self) -> None:
        if not 0 < self.min_step <= self.step <= self.max_step:
            raise ValueError(
                f"need 0 < min_step <= step <= max_step, got {self.min_step}, {self.step}, {self.max_step}"
            )
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        for name in ("tolerance", "location_tolerance", "timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.location_iterations < 1 or self.newton_iterations < 1:
            raise ValueError("location_iterations and newton_iterations must be >= 1")
        if self.closure_tolerance is not None and not self.closure_tolerance > 0:
            raise ValueError(f"closure_tolerance must be > 0 or None, got {self.closure_tolerance}")


# --------------------------------------------------------------------------- equation file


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


def _number(value: float) -> str:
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
    stops = [f"1: [{_number(bounds[0])}, {_number(bounds[1])}]"]
    if settings.stop_at_zero_amplitude:
        stops += [f"{m}: 0.0" for m in amplitudes]
    icp = ", ".join(str(i) for i in (1, *problem.monitor_indices))
    state = ", ".join(f"{j + 1}: {_number(v)}" for j, v in enumerate(start_state))
    s = settings
    return "\n".join(
        [
            f"# AUTO-07p constants written by crystalbox (analysis.auto07p): {problem.parameter.name} "
            f"over [{bounds[0]}, {bounds[1]}], direction {direction:+d}",
            f"NDIM= {n}, IPS= 1, IRS= 0, ILP= 1",
            f"RL0= {_number(bounds[0])}, RL1= {_number(bounds[1])}",
            f"ICP= [{icp}]",
            f"U= {{{state}}}",
            f"PAR= {{1: {_number(start_value)}}}",
            "NTST= 20, NCOL= 4, IAD= 0, ISP= 1, ISW= 1, IPLT= 0, NBC= 0, NINT= 0",
            f"NMX= {s.max_steps}, NPR= 0, MXBF= 0, IID= 2, ITMX= {s.location_iterations}, "
            f"ITNW= {s.newton_iterations}, NWTN= 3, JAC= 1",
            f"EPSL= {_number(s.tolerance)}, EPSU= {_number(s.tolerance)}, EPSS= {_number(s.location_tolerance)}",
            f"DS= {_number(direction * s.step)}, DSMIN= {_number(s.min_step)}, DSMAX= {_number(s.max_step)}, IADS= 1",
            f"NPAR= {problem.npar}, THL= {{}}, THU= {{}}",
            f"UZSTOP= {{{', '.join(stops)}}}",
            "",
        ]
    )


# --------------------------------------------------------------------------- output parsing


def fortran_float(token: str) -> float:
    """A number as Fortran writes it: ``1.5E+000``, ``1.5D-03``, ``1.7976+308`` (no E), ``NaN``."""
    text = token.strip().upper().replace("D", "E")
    if text in ("NAN", "+NAN", "-NAN"):
        return math.nan
    if text.lstrip("+-") in ("INF", "INFINITY"):
        return -math.inf if text.startswith("-") else math.inf
    if "E" not in text:
        # Three-digit exponents are written without the letter: 1.7976+308.
        for position in range(len(text) - 1, 0, -1):
            if text[position] in "+-" and text[position - 1].isdigit():
                text = text[:position] + "E" + text[position:]
                break
    return float(text)


@dataclass(frozen=True, slots=True, kw_only=True)
class DiagramRow:
    """One row of ``fort.7``: one continuation step.

    ``point`` is AUTO's signed point number (negative: stable); ``kind`` the type code
    (``LP``, ``HB``, ``BP``, ``UZ``, ``EP``, ``MX`` or ``""``); ``columns`` maps the header's
    column names (``PAR(1)``, ``L2-NORM``, ``U(1)``, ``PAR(14)``, …) to values.
    """

    branch: int
    point: int
    kind: str
    label: int
    columns: dict[str, float]

    @property
    def stable(self) -> bool:
        return self.point < 0


def parse_diagram(text: str) -> list[DiagramRow]:
    """Rows of an AUTO ``fort.7`` / ``b.<name>`` file, in file order.

    The column names come from the last header line (``0  PT  TY  LAB  PAR(1) …``) before
    the rows; AUTO writes the type as its number in this file.

    Raises
    ------
    Auto07pError
        A data row before any header, or with a different number of columns.
    """
    rows: list[DiagramRow] = []
    names: list[str] | None = None
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if fields[0] == "0":
            if len(fields) > 4 and fields[1:4] == ["PT", "TY", "LAB"]:
                names = fields[4:]
            continue
        if names is None:
            raise Auto07pError(f"fort.7 line {number}: data before the column header")
        if len(fields) != 4 + len(names):
            raise Auto07pError(f"fort.7 line {number}: {len(fields)} fields, header has {4 + len(names)}")
        code = int(fields[2])
        rows.append(
            DiagramRow(
                branch=int(fields[0]),
                point=int(fields[1]),
                kind=_TYPE_CODES.get(code, str(code)),
                label=int(fields[3]),
                columns={name: fortran_float(v) for name, v in zip(names, fields[4:])},
            )
        )
    return rows


@dataclass(frozen=True, slots=True, kw_only=True)
class Diagnostics:
    """What ``fort.9`` says about one continuation step (in ``fort.7`` row order)."""

    point: int
    eigenvalues: tuple[complex, ...]
    located: bool  # a special point's location converged at this step


def parse_diagnostics(text: str) -> list[Diagnostics]:
    """Per-step eigenvalues and location convergence from AUTO's ``fort.9`` / ``d.<name>``.

    Every step ends with a summary row under a ``BR PT TY LAB`` header; the eigenvalue
    block and the ``Location of special point : Convergence`` note before it belong to it.
    """
    out: list[Diagnostics] = []
    eigenvalues: list[complex] = []
    located = False
    summary_next = False
    for line in text.splitlines():
        fields = line.split()
        if not fields:
            continue
        if summary_next:
            summary_next = False
            out.append(Diagnostics(point=int(fields[1]), eigenvalues=tuple(eigenvalues), located=located))
            eigenvalues, located = [], False
            continue
        if fields[:4] == ["BR", "PT", "TY", "LAB"]:
            summary_next = True
        elif "Eigenvalues" in fields and ":" in fields:
            eigenvalues = []
        elif len(fields) >= 6 and fields[2] == "Eigenvalue" and fields[3].endswith(":"):
            eigenvalues.append(complex(fortran_float(fields[4]), fortran_float(fields[5])))
        elif "Location of special point" in line and "Convergence" in line:
            located = True
    return out


# --------------------------------------------------------------------------- running


def _run(command: list[str], cwd: Path, timeout: float, what: str, stdin: str | None = None) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    try:
        done = subprocess.run(
            command, cwd=cwd, input=stdin, capture_output=True, text=True, timeout=timeout, env=env, check=False
        )
    except subprocess.TimeoutExpired as error:
        raise Auto07pError(f"{what} timed out after {timeout:g} s: {' '.join(command)}") from error
    except OSError as error:
        raise Auto07pError(f"{what} could not start ({error}): {' '.join(command)}") from error
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-20:])
        raise Auto07pError(f"{what} failed (exit {done.returncode}) in {cwd}:\n{tail}")
    return done.stdout


def build(problem: AutoProblem, directory: Path, *, timeout: float = 60.0) -> Path:
    """Compile the equation file and link it with AUTO's objects; the executable's path.

    Raises
    ------
    Auto07pError
        AUTO or the compiler is missing, or compiling or linking fails (with its output).
    """
    ok, reason = auto07p_available()
    if not ok:
        raise Auto07pError(reason)
    compiler = _fortran_compiler()
    assert compiler is not None  # auto07p_available checked it
    source = directory / f"{problem.name}.f90"
    source.write_text(problem.source)
    obj = directory / f"{problem.name}.o"
    exe = directory / f"{problem.name}.exe"
    flags = ["-O1", "-fopenmp", "-ffree-line-length-none"]
    _run([compiler, *flags, "-c", source.name, "-o", obj.name], directory, timeout, "compiling the AUTO equation file")
    objects = [str(o) for o in _library_objects(auto_directory())]
    _run([compiler, "-fopenmp", obj.name, *objects, "-o", exe.name], directory, timeout, "linking with AUTO-07p")
    return exe


@dataclass(frozen=True, slots=True, kw_only=True)
class _Half:
    """One AUTO run from a start in one direction."""

    values: np.ndarray
    states: np.ndarray
    stable: np.ndarray
    eigenvalues: list[tuple[complex, ...]]
    kinds: list[str]
    located: list[bool]
    points: list[int]


def _run_direction(
    exe: Path, problem: AutoProblem, start: np.ndarray, value: float, bounds: tuple[float, float],
    direction: int, settings: AutoSettings, directory: Path,
) -> _Half:
    run_dir = directory / ("forward" if direction > 0 else "backward")
    run_dir.mkdir(exist_ok=True)
    constants = constants_file(problem, start, value, bounds, direction=direction, settings=settings)
    (run_dir / f"c.{problem.name}").write_text(constants)
    _run([str(exe)], run_dir, settings.timeout, "the AUTO-07p run", stdin=constants)
    try:
        diagram = parse_diagram((run_dir / "fort.7").read_text())
        diagnostics = parse_diagnostics((run_dir / "fort.9").read_text())
    except FileNotFoundError as error:
        raise Auto07pError(f"AUTO wrote no {error.filename} in {run_dir}") from error
    if not diagram:
        raise Auto07pError(f"AUTO wrote no branch point to {run_dir / 'fort.7'}")
    if len(diagnostics) != len(diagram) or any(
        abs(d.point) != abs(r.point) for d, r in zip(diagnostics, diagram)
    ):
        raise Auto07pError(
            f"fort.9 ({len(diagnostics)} steps) does not match fort.7 ({len(diagram)} rows) in {run_dir}"
        )
    monitors = [f"PAR({m})" for m in problem.monitor_indices]
    missing = [m for m in ["PAR(1)", *monitors] if m not in diagram[0].columns]
    if missing:
        raise Auto07pError(f"fort.7 lacks the columns {missing} in {run_dir}")
    # A start on a bound that steps outward never crosses the UZSTOP value (it starts on
    # it): AUTO then stops at the window RL0/RL1 one step outside. Such rows are cut.
    slack = 1e-8 * (1.0 + max(abs(bounds[0]), abs(bounds[1])))
    inside = [bounds[0] - slack <= r.columns["PAR(1)"] <= bounds[1] + slack for r in diagram]
    if not all(inside):
        keep = max(1, inside.index(False))
        diagram, diagnostics = diagram[:keep], diagnostics[:keep]
    half = _Half(
        values=np.array([r.columns["PAR(1)"] for r in diagram]),
        states=np.array([[r.columns[m] for m in monitors] for r in diagram]),
        stable=np.array([r.stable for r in diagram]),
        eigenvalues=[d.eigenvalues for d in diagnostics],
        kinds=[r.kind for r in diagram],
        located=[d.located for d in diagnostics],
        points=[abs(r.point) for r in diagram],
    )
    return _cut_at_zero_amplitude(half, problem.size) if settings.stop_at_zero_amplitude else half


def _cut_at_zero_amplitude(half: _Half, size: int) -> _Half:
    """End the run at the first zero amplitude.

    The ψ equations divide by R_j, so near R_j = 0 AUTO's Jacobian is nearly singular and
    what it does there depends on rounding: it stops at the UZSTOP value R_j = 0, or
    labels a spurious fold at R_j ≈ 1e-10 and turns, or steps across zero. The first row
    with an amplitude below :data:`ZERO_AMPLITUDE` ends the run; a step across zero is
    cut at the linearly interpolated crossing (not located).
    """
    amplitudes = half.states[:, :size]
    for i in range(1, len(half.values)):
        if np.min(np.abs(amplitudes[i])) < ZERO_AMPLITUDE:
            return _truncate(half, i + 1)
        crossed = np.flatnonzero(np.sign(amplitudes[i]) * np.sign(amplitudes[i - 1]) < 0)
        if crossed.size:
            fractions = amplitudes[i - 1, crossed] / (amplitudes[i - 1, crossed] - amplitudes[i, crossed])
            t = float(np.min(fractions))
            kept = _truncate(half, i)
            near = i - 1 if t < 0.5 else i
            return _Half(
                values=np.append(kept.values, (1 - t) * half.values[i - 1] + t * half.values[i]),
                states=np.vstack((kept.states, (1 - t) * half.states[i - 1] + t * half.states[i])),
                stable=np.append(kept.stable, half.stable[near]),
                eigenvalues=[*kept.eigenvalues, half.eigenvalues[near]],
                kinds=[*kept.kinds, ""],
                located=[*kept.located, False],
                points=[*kept.points, half.points[i]],
            )
    return half


def _wrapped_difference(a: np.ndarray, b: np.ndarray, size: int) -> np.ndarray:
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., size:] = np.remainder(d[..., size:] + np.pi, 2 * np.pi) - np.pi
    return d


def _segment_distances(point: np.ndarray, path: np.ndarray, size: int) -> np.ndarray:
    """Max-norm distance of ``point`` to each segment of ``path`` (rows (parameter, state)), phases modulo 2π."""
    if len(path) == 1:
        return np.max(np.abs(_wrapped_difference(point, path, size + 1)), axis=1)
    a, b = path[:-1], path[1:]
    offset = _wrapped_difference(point, a, size + 1)  # the point, phase-shifted next to each a
    segment = b - a
    length2 = np.einsum("ij,ij->i", segment, segment)
    t = np.clip(np.einsum("ij,ij->i", offset, segment) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.max(np.abs(offset - t[:, None] * segment), axis=1)


def _closure_index(half: _Half, size: int, tolerance: float) -> int | None:
    """Rows to keep when the run comes back to its start (None if it does not).

    The run must first leave the start by 10× the tolerance; then the first segment that
    passes within the tolerance of the start closes the loop (AUTO's steps are up to
    DSMAX long, so the rows themselves may miss a small ball around the start).
    """
    path = np.column_stack((half.values, half.states))
    start = path[0]
    distance = np.max(np.abs(_wrapped_difference(path, start, size + 1)), axis=1)
    left = np.flatnonzero(distance > 10 * tolerance)
    if left.size == 0:
        return None
    first = int(left[0])
    gaps = _segment_distances(start, path[first:], size)
    back = np.flatnonzero(gaps < tolerance)
    return None if back.size == 0 else first + int(back[0]) + 1


def _on_branch(point: np.ndarray, branch: Branch, size: int, tolerance: float) -> bool:
    """Whether (parameter, state) lies within ``tolerance`` of a segment of the branch."""
    path = np.column_stack((branch.values, branch.states))
    return bool(np.min(_segment_distances(point, path, size)) < tolerance)


def _sorted_eigenvalues(values: Sequence[complex], dimension: int) -> np.ndarray:
    out = np.full(dimension, complex(np.nan, np.nan))
    ordered = sorted(values, key=lambda z: (-z.real, -z.imag))[:dimension]
    out[: len(ordered)] = ordered
    return out


def _describe(count: int) -> str:
    return "stable" if count == 0 else f"unstable ({count} unstable eigenvalue{'s' if count > 1 else ''})"


def _meaning(kind: PointKind, parameter: str, value: float, lower: int, upper: int, fold_side: str) -> str:
    """A sentence about the stability change; ``lower``/``upper``: unstable counts on either side."""
    if kind is PointKind.FOLD:
        return (
            f"fold at {parameter} = {value:.6g}: a {_describe(lower)} and an {_describe(upper)} locked state "
            f"meet and vanish as {parameter} {fold_side} past it"
        ).replace("an stable", "a stable").replace("a unstable", "an unstable")
    if kind is PointKind.HOPF:
        if lower == 0 < upper:
            change = "loses stability"
        elif upper == 0 < lower:
            change = "regains stability"
        else:
            change = f"goes from {_describe(lower)} to {_describe(upper)}"
        return f"Hopf point at {parameter} = {value:.6g}: the locked state {change} as {parameter} increases"
    return (
        f"branch point at {parameter} = {value:.6g}: another branch of locked states crosses; "
        f"{_describe(lower)} below, {_describe(upper)} above"
    )


def _end_reason(kind: str, value: float, state: np.ndarray, bounds: tuple[float, float], size: int,
                point: int, settings: AutoSettings) -> EndReason:
    """Why AUTO stopped (or labelled a point) here."""
    amplitude = float(np.min(np.abs(state[:size])))
    bound_gap = min(abs(value - bounds[0]), abs(value - bounds[1])) / (1.0 + max(map(abs, bounds)))
    if settings.stop_at_zero_amplitude and amplitude < ZERO_AMPLITUDE:
        return EndReason.ZERO_AMPLITUDE
    if kind == "MX":
        return EndReason.CORRECTOR_FAILED
    if bound_gap < 1e-6:
        return EndReason.PARAMETER_BOUND
    if point >= settings.max_steps:
        return EndReason.MAX_STEPS
    return EndReason.CORRECTOR_FAILED


def _residual(system: AveragedSystem, problem: AutoProblem, value: float, state) -> float:
    """Max-norm of the crystalbox vector field at AUTO's point (inf where it is singular)."""
    f = system.vector_field(np.asarray(state, dtype=float), {**problem.values, **problem.parameter.overrides(value)})
    return float(np.max(np.abs(f))) if np.all(np.isfinite(f)) else math.inf


def _join(backward: _Half | None, forward: _Half) -> _Half:
    """Backward run reversed (without its start row), then the forward run."""
    if backward is None:
        return forward
    r = slice(None, 0, -1)
    return _Half(
        values=np.concatenate((backward.values[r], forward.values)),
        states=np.concatenate((backward.states[r], forward.states)),
        stable=np.concatenate((backward.stable[r], forward.stable)),
        eigenvalues=backward.eigenvalues[r] + forward.eigenvalues,
        kinds=backward.kinds[r] + forward.kinds,
        located=backward.located[r] + forward.located,
        points=backward.points[r] + forward.points,
    )


def _branch(
    system: AveragedSystem, problem: AutoProblem, backward: _Half | None, forward: _Half,
    closed: bool, index: int, bounds: tuple[float, float], settings: AutoSettings,
) -> Branch:
    size, n = system.size, system.dimension
    run = _join(backward, forward)
    values, states, stable = run.values, run.states, run.stable
    eig_rows, kinds = list(run.eigenvalues), list(run.kinds)
    if closed:  # close the loop on the start row
        values, states = np.append(values, values[0]), np.vstack((states, states[:1]))
        stable = np.append(stable, stable[0])
        eig_rows.append(eig_rows[0])
        kinds.append("")
    eigenvalues = np.array([_sorted_eigenvalues(e, n) for e in eig_rows])
    unstable = np.array([int(np.sum(np.real(np.asarray(e)) > 0)) for e in eig_rows], dtype=int)
    last = len(values) - 1

    def point(row: int, kind: PointKind, meaning: str, located: bool, reason: EndReason | None = None):
        lo, hi = max(row - 1, 0), min(row + 1, last)
        return SpecialPoint(
            kind=kind, parameter=problem.parameter.name, value=float(values[row]),
            state=tuple(float(s) for s in states[row]), located=located,
            bracket=(float(min(values[lo], values[hi])), float(max(values[lo], values[hi]))),
            residual=_residual(system, problem, float(values[row]), states[row]),
            eigenvalues=tuple(complex(z) for z in eigenvalues[row] if np.isfinite(z)),
            branch=index, meaning=meaning, end_reason=reason, engine=ENGINE,
        )

    specials: list[SpecialPoint] = []
    if closed:
        ends = (EndReason.CLOSED, EndReason.CLOSED)
        specials.append(point(0, PointKind.ENDPOINT, EndReason.CLOSED.message, False, EndReason.CLOSED))
    else:
        end_rows = (0, last)
        reasons = tuple(
            _end_reason(kinds[r], float(values[r]), states[r], bounds, size, run.points[r], settings) for r in end_rows
        )
        ends = (reasons[0], reasons[1])
    for row in range(len(kinds)):
        kind = kinds[row]
        if not closed and row in (0, last):
            reason = ends[0] if row == 0 else ends[1]
            # A start placed on a bound is exactly there; AUTO's own end rows carry its
            # location flag.
            on_bound = reason is EndReason.PARAMETER_BOUND and min(abs(values[row] - b) for b in bounds) == 0.0
            specials.append(point(row, PointKind.ENDPOINT, reason.message, run.located[row] or on_bound, reason))
            continue
        mapped = {"LP": PointKind.FOLD, "HB": PointKind.HOPF, "BP": PointKind.BRANCH}.get(kind)
        if mapped is None:
            continue  # regular rows, and AUTO's EP at the start of a run
        # (A fold or branch point at zero amplitude cannot be interior: the run was cut
        # there by _cut_at_zero_amplitude and it is an end point.)
        lo, hi = row - 1, row + 1
        if mapped is PointKind.FOLD:
            side = "increases" if max(values[lo], values[hi]) <= values[row] else "decreases"
            meaning = _meaning(
                mapped, problem.parameter.name, float(values[row]), int(unstable[lo]), int(unstable[hi]), side
            )
        else:
            below, above = (lo, hi) if values[lo] <= values[hi] else (hi, lo)
            meaning = _meaning(mapped, problem.parameter.name, float(values[row]), int(unstable[below]),
                               int(unstable[above]), "increases")
        specials.append(point(row, mapped, meaning, run.located[row]))
    return Branch(
        parameter=problem.parameter.name, values=values, states=states, eigenvalues=eigenvalues, stable=stable,
        unstable_count=unstable, special_points=tuple(specials), ends=ends,
    )


def continue_with_auto(
    system: AveragedSystem,
    parameter: str | ContinuationParameter,
    starts: Sequence[tuple[Sequence[float], float]],
    bounds: tuple[float, float],
    *,
    fixed: Mapping[str, float] | None = None,
    settings: AutoSettings = AutoSettings(),
) -> ContinuationResult:
    """Continue equilibria of an averaged system in one parameter with AUTO-07p.

    Each start ``(state, parameter value)`` (an equilibrium, e.g. from
    :func:`analysis.equilibria.find_equilibria`) is continued in both directions until a
    parameter bound, a zero amplitude, AUTO's step budget or a return to the start; a
    start that lies on a branch already computed is skipped.

    Parameters
    ----------
    system
        The averaged system (symbolic or numerical path).
    parameter
        A system parameter name, or a :class:`~analysis.parameters.ContinuationParameter`
        (as :func:`analysis.parameters.continuation_parameter` makes for ``c``,
        ``delta_omega``, ``gamma``).
    starts
        Equilibria ``(state, value)`` with positive amplitudes.
    bounds
        ``(low, high)`` of the parameter; every start must lie inside.
    fixed
        Values of other parameters overriding the system's.
    settings
        AUTO constants and run limits.

    Returns
    -------
    ContinuationResult
        ``engine="auto07p"``; special points from AUTO's labels (fold, Hopf, branch and end
        points), eigenvalues from ``fort.9``, residuals recomputed with
        :meth:`AveragedSystem.vector_field`.

    Raises
    ------
    Auto07pError
        AUTO or gfortran missing, or a compile or run failure (with AUTO's output).
    ValueError
        Bad parameter name, bounds or start.
    """
    low, high = float(bounds[0]), float(bounds[1])
    if not low < high:
        raise ValueError(f"bounds must be (low, high) with low < high, got {bounds}")
    problem = equation_file(system, parameter, fixed=fixed)
    name = problem.parameter.name
    checked = []
    for state, value in starts:
        state = np.asarray(state, dtype=float)
        if state.shape != (system.dimension,) or not np.all(np.isfinite(state)):
            raise ValueError(f"a start state must be {system.dimension} finite numbers, got {state}")
        if np.any(state[: system.size] <= AMPLITUDE_FLOOR):
            raise ValueError(f"start amplitudes must be positive (polar coordinates), got {state}")
        if not low <= float(value) <= high:
            raise ValueError(f"start value {name} = {value} outside the bounds {bounds}")
        checked.append((state, float(value)))
    branches: list[Branch] = []
    with tempfile.TemporaryDirectory(prefix="crystalbox-auto-") as scratch:
        directory = Path(settings.workdir) if settings.workdir is not None else Path(scratch)
        directory.mkdir(parents=True, exist_ok=True)
        began = time.perf_counter()
        exe = build(problem, directory, timeout=settings.timeout)
        logger.debug("AUTO equation file for %s compiled in %.2f s", name, time.perf_counter() - began)
        for number, (state, value) in enumerate(checked):
            point = np.concatenate(([value], state))
            if any(_on_branch(point, b, system.size, settings.max_step / 10) for b in branches):
                logger.debug("start %d lies on a branch already computed; skipped", number)
                continue
            branch_dir = directory / f"start{number}"
            branch_dir.mkdir(exist_ok=True)
            forward = _run_direction(exe, problem, state, value, (low, high), 1, settings, branch_dir)
            closed = False
            backward = None
            if settings.closure_tolerance is not None:
                cut = _closure_index(forward, system.size, settings.closure_tolerance)
                if cut is not None:
                    closed = True
                    forward = _truncate(forward, cut)
            if not closed:
                backward = _run_direction(exe, problem, state, value, (low, high), -1, settings, branch_dir)
            branches.append(
                _branch(system, problem, backward, forward, closed, len(branches), (low, high), settings)
            )
    return ContinuationResult(
        parameter=name, bounds=(low, high), state_names=system.state_names, fixed=dict(problem.values),
        branches=tuple(branches), engine=ENGINE,
    )


def _truncate(half: _Half, cut: int) -> _Half:
    """The run up to (excluding) the row where it came back to its start."""
    return _Half(
        values=half.values[:cut], states=half.states[:cut], stable=half.stable[:cut],
        eigenvalues=half.eigenvalues[:cut], kinds=half.kinds[:cut], located=half.located[:cut],
        points=half.points[:cut],
    )


def continue_law_with_auto(
    problem: Problem,
    law: ControlLaw,
    parameter: str,
    bounds: tuple[float, float],
    settings: AutoSettings = AutoSettings(),
    *,
    method: AveragingMethod = AveragingMethod.AUTO,
    start_values: int = 9,
) -> ContinuationResult:
    """AUTO-07p's counterpart of :func:`analysis.continuation.continue_law` (``--engine auto07p``).

    The law is averaged and the parameter resolved as for the native engine
    (:func:`analysis.parameters.continuation_parameter`); the starts are the native
    engine's multi-start Newton equilibria at ``start_values`` parameter values
    (:func:`analysis.continuation.start_points`), and AUTO continues each that is not on a
    branch already computed.

    Raises
    ------
    crystalbox.ConfigError
        On a parameter name the law and problem do not have.
    Auto07pError
        AUTO missing, or a compile or run failure.
    """
    from .continuation import ContinuationProblem, ContinuationSettings, start_points

    system, continued = continuation_parameter(problem, law, parameter, method=method)
    native = ContinuationProblem(system=system, parameter=continued, bounds=bounds)
    starts = start_points(native, ContinuationSettings(start_values=start_values))
    return continue_with_auto(system, continued, [(state, value) for value, state in starts], bounds, settings=settings)
