"""Text from a peer or a file reaches the terminal as visible escapes, never as control sequences."""

from __future__ import annotations

import logging
import subprocess
import sys

from crystalbox.terminal import PrintableFormatter, printable


def test_control_format_and_separator_characters_are_shown_not_sent():
    assert printable("xdot0\x1b[2J") == "xdot0\\x1b[2J"
    assert printable("\x9b31m") == "\\x9b31m"  # the C1 form of ESC [
    assert printable("safe\u202egnp.exe") == "safe\\u202egnp.exe"  # a right-to-left override
    assert printable("a\u2028b") == "a\\u2028b"
    assert printable("line\nnext") == "line\\x0anext"
    assert printable("line\nnext", keep_newlines=True) == "line\nnext"
    # What a law or a report legitimately prints goes through unchanged.
    for text in ("-k*xdot0", "Γ1 = 0.875, ẋ0·sin(ẋ1)", "\\dot{x}_0", "exp(−1)"):
        assert printable(text) == text


def test_long_text_is_cut():
    shown = printable("a" * 10_000, max_chars=100)
    assert len(shown) == 101 and shown.endswith("…")
    assert len(printable("\x1b" * 1000, max_chars=40)) <= 41


def test_the_command_lines_log_records_and_errors_are_filtered():
    record = logging.LogRecord("crystalbox.io.dispatch", logging.WARNING, __file__, 1,
                               "refusing a reply from %s", ("evil\x1b]52;c;cm0gLXJmIH4=\x07",), None)
    formatted = PrintableFormatter("%(levelname)s %(message)s").format(record)
    assert "\x1b" not in formatted and "\x07" not in formatted
    assert formatted == "WARNING refusing a reply from evil\\x1b]52;c;cm0gLXJmIH4=\\x07"
    # An error naming a file whose name carries an escape: printed by `crystalbox` itself.
    done = subprocess.run([sys.executable, "-m", "crystalbox.cli", "replay", "/nonexistent/\x1b[2Jrun.mcap"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "\x1b" not in done.stderr and "\\x1b[2J" in done.stderr, done.stderr
