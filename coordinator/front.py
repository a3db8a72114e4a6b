"""The final front as data (``front.json``) and as the paper's kind of table (``front.txt``)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import sympy

from crystalbox.expression import simplified, to_infix
from crystalbox.front import FrontMember
from crystalbox.records import codec

from .evolution import Scored


FRONT_MEMBER = codec(FrontMember)


def front_member(member: Scored) -> FrontMember:
    """The record of a front's member: its law, costs and flags (the evaluation's and the penalty)."""
    return FrontMember.of(member.law, member.costs, member.flags)


def front_records(front: Sequence[Scored]) -> list[dict]:
    """One plain-data record per member, :class:`~crystalbox.front.FrontMember`'s JSON form.

    Keys: law (infix), tree (wire form), length, constants, costs, flags; costs follow
    :mod:`crystalbox.records` (a non-finite one as ``"nan"``, ``"inf"``, ``"-inf"``).
    """
    return [FRONT_MEMBER.to_record(front_member(member)) for member in front]


def front_json(front: Sequence[Scored]) -> str:
    """``front.json``'s text: a JSON array, byte-identical for identical fronts (floats by repr)."""
    return json.dumps(front_records(front), indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def _expression(member: Scored) -> str:
    try:
        return str(simplified(member.law, substitute_constants=True))
    except (sympy.SympifyError, TypeError, ValueError, RecursionError):  # show the tree as written instead
        return to_infix(member.law)


def front_table(front: Sequence[Scored], cost_names: Sequence[str] | None = None) -> str:
    """A plain-text table: Γ1, length, simplified law (constants substituted), fitted constants, flags.

    With ``cost_names`` (the problem's cost kinds, in order) every cost but the length
    gets a column under its name instead of the paper's single Γ1.
    """
    named = [(i, name) for i, name in enumerate(cost_names or ()) if name != "length"] or [(0, "Γ1")]
    rows = [tuple(name for _, name in named) + ("length", "law (simplified)", "constants", "flags")]
    for member in front:
        costs = tuple(member.costs[i] for i, _ in named)
        rows.append((
            *(f"{cost:.6g}" if math.isfinite(cost) else str(cost) for cost in costs),
            str(member.law.length),
            _expression(member),
            ", ".join(f"{name} = {value:.6g}" for name, value in member.law.constants) or "-",
            ", ".join(member.flags) or "-",
        ))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(lines) + "\n"
