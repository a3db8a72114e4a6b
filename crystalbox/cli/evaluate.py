"""``crystalbox evaluate``: control laws scored on a problem."""

from __future__ import annotations

import argparse
import functools
import json
import math
import time

from .common import add_const_argument, add_measure_argument, add_namespace_argument, parse_laws


def add_commands(commands) -> None:
    ev = commands.add_parser(
        "evaluate",
        help="score control laws on a problem",
        description="Score control laws on a problem. "
        "The law 0 is the uncontrolled system; write '--' before laws that begin with '-'.",
    )
    ev.add_argument("config", help="problem configuration (TOML), e.g. examples/sync.toml")
    ev.add_argument("laws", nargs="+", metavar="LAW", help="formula, e.g. '-xdot0' or 'cos(xdot1)'")
    add_measure_argument(ev)
    add_const_argument(ev)
    ev.add_argument(
        "--evaluator", choices=["fast", "reference"], default="fast",
        help="the workers' compiled kernel (default) or the scipy reference (seconds per law)",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON array instead of a table")
    ev.add_argument("--connect", metavar="ENDPOINT", help="evaluate on the workers of the router at ENDPOINT")
    add_namespace_argument(ev)
    ev.set_defaults(handler=evaluate_command)


def evaluation_record(formula: str, evaluation, elapsed_ms: float) -> dict:
    """The JSON object ``crystalbox evaluate --json`` prints for one law.

    The law as typed, its length and the time it took, around every field of the
    evaluation's one record (:func:`crystalbox.records.codec`; non-finite numbers as
    ``"nan"``, ``"inf"``, ``"-inf"``): the documented keys ``omega``, ``amplitude``,
    ``costs``, ``flags``, ``penalty``, then ``penalty_message``, ``steps``, ``rhs_calls``
    and the fitted ``constants``, and whatever field ``Evaluation`` gains next.
    """
    from ..evaluation import Evaluation
    from ..records import codec

    return {"law": formula, "length": evaluation.law.length, **codec(Evaluation).to_record(evaluation),
            "elapsed_ms": elapsed_ms}


_PER_OSCILLATOR_COLUMNS = 4


class _Table:
    """Rows printed as they are computed, in fixed-width columns."""

    def __init__(self, problem, law_width: int) -> None:
        from ..problem import CostKind

        # A population's Ω and amplitudes do not fit a row: from this size on only the costs.
        self.size = size = problem.network.size if problem.network.size <= _PER_OSCILLATOR_COLUMNS else 0
        cost_names = [
            "length" if kind is CostKind.LENGTH else "Γ1" if kind.value.endswith("freq_diff") else kind.value
            for kind in problem.objectives.costs
        ]
        self.law_width = max(law_width, 3)
        self.columns = (
            [("law", self.law_width)]
            + [(f"Ω{j}", 9) for j in range(size)]
            + [(name, 6 if name == "length" else max(9, len(name))) for name in cost_names]
            + [(f"amp{j}", 9) for j in range(size)]
        )

    def header(self) -> str:
        cells = [name.ljust(width) if i == 0 else name.rjust(width) for i, (name, width) in enumerate(self.columns)]
        line = "  ".join(cells) + "  flags / penalty"
        return f"{line}\n{'-' * len(line)}"

    def row(self, formula: str, evaluation) -> str:
        values = [formula.ljust(self.law_width)]
        numbers = list(evaluation.omega[:self.size]) + list(evaluation.costs) + list(evaluation.amplitude[:self.size])
        for (name, width), value in zip(self.columns[1:], numbers, strict=True):
            if name == "length":
                values.append(f"{int(value)}".rjust(width))
            elif math.isnan(value):
                values.append("-".rjust(width))
            else:
                values.append(f"{value:.4g}".rjust(width) if name.startswith("amp") else f"{value:.6f}".rjust(width))
        notes = list(evaluation.flags)
        if evaluation.penalty:
            notes.append(f"PENALTY {evaluation.penalty}: {evaluation.penalty_message}")
        return "  ".join(values) + "  " + ", ".join(notes)


def _local_evaluations(problem, laws, evaluator: str):
    """(evaluation, elapsed ms) per law, in this process."""
    from ..evaluation import evaluate, uncontrolled_amplitudes

    # Compilation and the quenching yardstick (the uncontrolled system) are start-up,
    # outside the per-law timings.
    if evaluator == "fast":
        from workers.fast import FastEvaluator, warm_up

        warm_up(problem)
        score = FastEvaluator(problem).evaluate
    else:
        uncontrolled_amplitudes(problem)
        score = functools.partial(evaluate, problem)
    for law in laws:
        started = time.perf_counter()
        evaluation = score(law)
        yield evaluation, 1000.0 * (time.perf_counter() - started)


def _bus_evaluations(problem, laws, connect: str, namespace: str):
    """(evaluation, ms of the request that carried it) per law, from the workers at ``connect``.

    Only replies on the assigned worker's key from the session holding its token count
    (:mod:`crystalbox.io.dispatch`); how many others were dropped is said on stderr.
    """
    import sys

    from ..io.bus import Bus
    from ..io.dispatch import Dispatcher, DispatchSettings

    settings = DispatchSettings(batch_size=1)  # one law per request, so its duration is its own
    with Bus.client(connect) as bus, Dispatcher(bus, problem, namespace=namespace, settings=settings,
                                                endpoint=connect) as dispatcher:
        outcomes = dispatcher.evaluate_outcomes(laws)
        rejected = dispatcher.rejected_replies
    if rejected:
        print(f"crystalbox evaluate: {rejected} repl{'y' if rejected == 1 else 'ies'} rejected: not from the "
              "worker each law was sent to (another session answered on the bus)", file=sys.stderr)
    for outcome in outcomes:
        yield outcome.evaluation, 1000.0 * outcome.duration


def evaluate_command(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..evaluation import with_measure
    from ..frequency import FrequencyMeasure

    config = load_config(args.config)
    problem = config.problem
    if args.measure:
        problem = with_measure(problem, FrequencyMeasure(args.measure))
    laws = parse_laws(args.laws, config, args.const)
    if args.connect:
        results = _bus_evaluations(problem, laws, args.connect, args.namespace)
    else:
        results = _local_evaluations(problem, laws, args.evaluator)
    table = None if args.json else _Table(problem, max(len(f) for f in args.laws))
    if table:
        print(table.header(), flush=True)
    records = []
    for formula, (evaluation, elapsed_ms) in zip(args.laws, results, strict=True):
        if table:
            print(table.row(formula, evaluation), flush=True)
        else:
            records.append(evaluation_record(formula, evaluation, elapsed_ms))
    if not table:
        print(json.dumps(records, indent=1))
    return 0
