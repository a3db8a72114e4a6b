"""Reading AUTO-07p's output: ``fort.7`` (the bifurcation diagram) and ``fort.9`` (diagnostics).

``fort.7`` has one row per continuation step: branch, point number, type, label, the
parameter, the L2 norm, the state, the overspecified parameters; a negative point number
means stable. ``fort.9`` has the eigenvalues per step and whether a special point's
location converged. ``fort.8`` (restart data) is not needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .settings import Auto07pError

#: AUTO's numerical solution types (manual, table 6.1).
_TYPE_CODES = {1: "BP", 2: "LP", 3: "HB", 4: "RG", -4: "UZ", 9: "EP", -9: "MX", 0: ""}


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
