"""The ``crystalbox`` command: the one package that wires the services together.

Sub-commands, one module per group, each importing its service only when it runs (so
that ``crystalbox --help`` loads neither Zenoh nor numba nor sympy):

- :mod:`crystalbox.cli.evaluate`: ``evaluate CONFIG LAW ...``, control laws scored on a
  problem by the workers' compiled kernel, the scipy reference or the workers on a bus.
- :mod:`crystalbox.cli.search`: ``run CONFIG`` (the GP search: embedded router, local
  workers, the final front) and ``replay RUN.mcap`` (a run log's settings, generations,
  front; ``run --resume`` continues it).
- :mod:`crystalbox.cli.analysis`: ``analyze`` (a run's front or one law: averaging,
  continuation, bifurcations, report), ``validate`` (the averaged prediction against full
  simulations) and ``analysis-service`` (the fronts published on the bus).
- :mod:`crystalbox.cli.bus`: ``worker --connect ENDPOINT`` and ``router --listen ENDPOINT``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from ..errors import CrystalboxError
from ..io.endpoints import BUS_CONFIG_ENV
from ..terminal import PrintableFormatter, printable
from . import analysis, bus, evaluate, search
from .common import law_option_values

__all__ = ["build_parser", "main"]


class _VersionAction(argparse.Action):
    """``--version``, reading the installed distribution's metadata only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import PackageNotFoundError, version

        try:
            installed = version("crystalbox")
        except PackageNotFoundError:  # a source tree that is not installed
            installed = "0+unknown"
        print(f"crystalbox {installed}")  # on stdout, as argparse's own version action does
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crystalbox", description="Explainable machine-learning control: find control laws, prove them robust."
    )
    parser.add_argument("--version", action=_VersionAction, help="show the version and exit")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("--bus-config", metavar="FILE",
                        help=f"bus security settings (TLS, user/password, access control; see deploy/README.md); "
                        f"default ${BUS_CONFIG_ENV}, else an open bus on loopback")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    evaluate.add_commands(commands)
    search.add_commands(commands)
    bus.add_commands(commands)
    analysis.add_commands(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(law_option_values(sys.argv[1:] if argv is None else list(argv)))
    handler = logging.StreamHandler()
    handler.setFormatter(PrintableFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)], handlers=[handler])
    if args.bus_config is not None:
        # Every session (router, coordinator, workers and their child processes) reads it from here.
        os.environ[BUS_CONFIG_ENV] = str(Path(args.bus_config).resolve()) if args.bus_config else ""
    try:
        return args.handler(args)
    except BrokenPipeError:  # the reader (| head) went away: nothing left to say
        _silence_stdout()
        return 0
    except (CrystalboxError, OSError) as error:
        # An error may quote a peer's or a file's text (a refusal, a law): never escapes to the terminal.
        print(f"crystalbox: error: {printable(error, max_chars=4000, keep_newlines=True)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("crystalbox: interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    # Python flushes stdout again at exit, which would raise a second BrokenPipeError.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
