"""The one exception hierarchy of crystalbox.

Exceptions are for bad input and for bugs. Numerical failure of a candidate is not an
exception: it is an :class:`~crystalbox.simulation.IntegrationStatus` carried in the
result and turned into a documented penalty cost.
"""

from __future__ import annotations


class CrystalboxError(Exception):
    """Base class of every error crystalbox raises on purpose."""


class ConfigError(CrystalboxError, ValueError):
    """A problem configuration is malformed; the message names the key and the value."""


class ExpressionError(CrystalboxError, ValueError):
    """A control law (wire form or typed formula) is malformed or uses unknown primitives."""


class ProtocolError(CrystalboxError, ValueError):
    """A message on the bus or in a log cannot be decoded."""
