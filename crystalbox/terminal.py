"""Text from a peer or a file, made safe to print on an operator's terminal.

A law, a run id, a worker name or an error message that arrived over the bus or from a
run log is a label: it may carry terminal escape sequences (``ESC [ 2 J`` clears the
screen, OSC 8 forges links, OSC 52 writes the clipboard) or bidirectional overrides that
make one text read as another. :func:`printable` shows every such character as a visible
``\\x1b``/``\\u202e`` escape instead, so what is printed is exactly what was received,
and cuts the text to a bound.
"""

from __future__ import annotations

import logging
import unicodedata

__all__ = ["PrintableFormatter", "printable"]

# Control characters (C0, DEL, C1), format characters (bidi overrides and isolates,
# zero-width joiners), and line/paragraph separators and private-use and unassigned
# code points: none of them belongs in a label, all of them can disguise one.
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"})


def _shown(character: str) -> str:
    code = ord(character)
    if code < 0x100:
        return f"\\x{code:02x}"
    if code < 0x10000:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"


def printable(text: object, *, max_chars: int = 1000, keep_newlines: bool = False) -> str:
    """``text`` with every control, format and separator character shown as an escape.

    Parameters
    ----------
    text
        Anything; non-strings are shown through ``str``.
    max_chars
        Longer results are cut and end in ``…`` (a 10 MB name must not flood a terminal).
    keep_newlines
        Keep ``\\n`` (for multi-line messages); tabs and all else are still escaped.

    Examples
    --------
    >>> printable("xdot0\\x1b[2J")
    'xdot0\\\\x1b[2J'
    """
    text = text if isinstance(text, str) else str(text)
    shown = []
    length = 0
    for character in text:
        if character == "\n" and keep_newlines:
            piece = character
        elif unicodedata.category(character) in _UNSAFE_CATEGORIES:
            piece = _shown(character)
        else:
            piece = character
        length += len(piece)
        if length > max_chars:
            shown.append("…")
            break
        shown.append(piece)
    return "".join(shown)


class PrintableFormatter(logging.Formatter):
    """A log formatter whose output is :func:`printable` (newlines kept, for tracebacks).

    The command line's second line of defence: a log record that quotes a peer's text
    (a worker name, a refused law, an error message from a reply) cannot reach the
    terminal as escape sequences even where the code that logged it forgot to filter.
    """

    MAX_CHARS = 20_000

    def format(self, record: logging.LogRecord) -> str:
        return printable(super().format(record), max_chars=self.MAX_CHARS, keep_newlines=True)
