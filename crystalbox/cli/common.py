"""Arguments and helpers shared by the command groups; nothing heavy is imported here."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence

#: Options whose value may begin with '-' (a law such as -k*xdot0, a range such as -1:1).
_SIGNED_VALUE_OPTIONS = ("--law", "--range")


def law_option_values(argv: Sequence[str]) -> list[str]:
    """``--law -k*xdot0`` as ``--law=-k*xdot0``, so that argparse does not take the law for an option.

    A following token that begins with ``--`` is left alone: it is another option, and the
    missing value gets argparse's own message.
    """
    joined: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        if token in _SIGNED_VALUE_OPTIONS:
            value = next(tokens, None)
            if value is not None and value.startswith("-") and not value.startswith("--"):
                joined.append(f"{token}={value}")
                continue
            joined.append(token)
            if value is not None:
                joined.append(value)
            continue
        if token == "--":  # everything after it is positional
            joined.append(token)
            joined.extend(tokens)
            break
        joined.append(token)
    return joined


def constant_assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not sep or not name.strip() or not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a finite number, got {text!r}")
    return name.strip(), number


def measure_kind(text: str) -> str:
    """A ``--measure`` value, checked against the measures the core defines (loaded only when used)."""
    from ..frequency import FrequencyMeasure

    known = [m.value for m in FrequencyMeasure]
    if text not in known:
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(known)})")
    return text


def add_measure_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--measure", type=measure_kind, metavar="KIND",
                        help="override measure.kind: paper, robust, ... (docs/config.md)")


def add_namespace_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="key prefix, so that deployments can share a router")


def add_const_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--const", action="append", type=constant_assignment, default=[], metavar="NAME=VALUE",
        help="value of a constant (default 1.0, the paper's initial guess); repeatable",
    )


def add_law_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--law", required=True, help="formula, e.g. '-k*xdot0'")
    parser.add_argument("--problem", required=True, help="problem configuration (TOML)")
    add_const_argument(parser)


def parse_laws(formulas: Sequence[str], config, assignments: Sequence[tuple[str, float]]):
    """Laws typed on the command line, with the --const values checked against the problem."""
    from ..errors import ExpressionError
    from ..expression import parse_infix

    problem = config.problem
    constants = dict(assignments)
    for name in constants:
        if name not in problem.primitives.constants:
            raise ExpressionError(f"--const {name}=...: no constant {name!r} (constants: "
                                  f"{', '.join(problem.primitives.constants) or 'none'})")
    return [
        parse_infix(formula, problem.primitives, constants, limits=problem.limits,
                    default_constant=config.constant_fit.initial)
        for formula in formulas
    ]


def law_and_problem(args: argparse.Namespace):
    from ..config import load_config

    config = load_config(args.problem)
    (law,) = parse_laws([args.law], config, args.const)
    return config.problem, law


def say(message: str) -> None:
    """A time-stamped progress line on stderr."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def count_type(minimum: int):
    """An argparse type: an integer >= ``minimum``, else a usage error (exit 2) before anything runs."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


def seconds_type(text: str) -> float:
    """An argparse type: a finite number of seconds > 0, else a usage error (exit 2)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0, got {text!r}")
    return value
