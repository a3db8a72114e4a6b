"""Records as data: the one convention for numbers that JSON cannot spell.

JSON has no NaN or infinity. Everywhere crystalbox writes JSON (the run and analysis
logs, ``front.json``, every ``--json``), a non-finite float is the string ``"nan"``,
``"inf"`` or ``"-inf"``: lossless, so that a log read back gives the same floats (an
unmeasured frequency stays NaN, a diverged residual stays infinite), and a finite float
is written by ``repr`` and read back exactly. msgpack carries floats natively.
"""

from __future__ import annotations

import math

#: JSON Schema of one number in this convention.
NUMBER_SCHEMA = {"type": ["number", "string"], "description": "a float; non-finite as \"nan\", \"inf\" or \"-inf\""}

_NON_FINITE = ("nan", "inf", "-inf")


def json_number(value: float) -> float | str:
    """A float for JSON: finite as is, else ``"nan"``, ``"inf"`` or ``"-inf"``."""
    value = float(value)
    return value if math.isfinite(value) else str(value)


def number_from_json(value: object, where: str, *, legacy_null: bool = False) -> float:
    """The inverse of :func:`json_number` (msgpack's native non-finite floats pass too).

    Parameters
    ----------
    value
        A decoded JSON or msgpack value.
    where
        Where the value was read, for the error message.
    legacy_null
        Read ``null`` as NaN: version-1 analysis records wrote non-finite numbers so.

    Raises
    ------
    ValueError
        On anything but a number or one of the three strings.
    """
    if isinstance(value, bool):
        raise ValueError(f"{where}: expected a number, got a boolean")
    if isinstance(value, (int, float)):
        return float(value)
    if value in _NON_FINITE:
        return float(value)
    if value is None and legacy_null:
        return math.nan
    raise ValueError(f"{where}: expected a number, got {value!r:.60}")
