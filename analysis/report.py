"""The analysis report: ``report.md`` with the equations, critical values and figures.

:func:`write_report` takes the studies of a front (:mod:`analysis.study`) and writes,
into one directory, a Markdown report and the PNG figures it links: for each law the
bifurcation diagrams against its parameter at several couplings and against the coupling
at several parameter values, the (c, parameter) plane, and the Kuramoto order parameter
controlled against uncontrolled; once, the Arnold tongue of the uncontrolled system.
:func:`analysis_record` is each law's ``/analysis`` log record.

The report is built from sections, plain data: :func:`law_section` draws one law's
figures and returns its :class:`ReportSection` (lines, figure names, its row of the
summary table), :func:`tongue_section` the same for the Arnold tongue, and
:func:`assemble_report` writes ``report.md`` from them. The analysis service studies each
law in a child process (:mod:`analysis.isolation`), which sends its section back as JSON
(:meth:`ReportSection.to_json`, checked by :meth:`ReportSection.from_json`); text that
came from a peer (the problem's name, the run id) goes through
:func:`crystalbox.terminal.printable` before it is written.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crystalbox import Problem, law_to_wire, to_infix
from crystalbox.records import json_number
from crystalbox.terminal import printable

from .branches import ContinuationResult
from .figures import draw_arnold_tongue, draw_bifurcation, draw_kuramoto, draw_parameter_plane, save
from .study import LawStudy, Stage, StageResult, StageStatus, locked_at
from .tongue import ArnoldTongue

#: |ΔΩ| below this is drawn as locked in the Arnold tongue.
TONGUE_THRESHOLD = 2e-3


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontReport:
    """What :func:`write_report` wrote: the Markdown file and every figure."""

    path: Path
    figures: tuple[Path, ...]


def stable_intervals(result: ContinuationResult, samples: int = 2001) -> list[tuple[float, float]]:
    """Parameter intervals where a stable locked state exists, read off the branches."""
    low, high = result.bounds
    grid = np.linspace(low, high, samples)
    locked = np.array([locked_at(result, v) for v in grid])
    intervals = []
    start = None
    previous = grid[0]
    for value, flag in zip(grid, locked):
        if flag and start is None:
            start = value
        if not flag and start is not None:
            intervals.append((float(start), float(previous)))
            start = None
        previous = value
    if start is not None:
        intervals.append((float(start), float(grid[-1])))
    return intervals


def _interval_text(intervals: Sequence[tuple[float, float]], name: str) -> str:
    if not intervals:
        return f"no stable locked state for {name} in the range studied"
    parts = [f"[{a:.4g}, {b:.4g}]" for a, b in intervals]
    return f"a stable locked state exists for {name} ∈ " + " ∪ ".join(parts)


#: A figure's file name: a plain name in the report directory (what a section may link).
FIGURE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}\.png")
_MAX_SECTION_LINES = 10_000
_SUMMARY_COLUMNS = 5
_MAX_LINE = 100_000


@dataclass(frozen=True, slots=True, kw_only=True)
class ReportSection:
    """A part of ``report.md``: its Markdown lines, the figures it links, and its summary row.

    Attributes
    ----------
    lines
        Markdown lines, in order.
    figures
        File names (:data:`FIGURE_NAME`) of the PNG files it links, in the report directory.
    summary
        For a law, its row of the front's summary table (index, law, regime at the nominal
        parameters, critical values predicted and on the full system, Floquet verdict);
        None for a section of the front (the Arnold tongue).
    """

    lines: tuple[str, ...]
    figures: tuple[str, ...] = ()
    summary: tuple[str, str, str, str, str] | None = None

    def to_json(self) -> dict:
        return {"lines": list(self.lines), "figures": list(self.figures),
                "summary": None if self.summary is None else list(self.summary)}

    @classmethod
    def from_json(cls, data: object) -> ReportSection:
        """A section from :meth:`to_json` data, every field checked (a child process sent it).

        Raises
        ------
        ValueError
            On a wrong shape or type, too many or too long lines, or a figure name that
            is not a plain ``.png`` name (no directory, no ``..``).
        """
        if not isinstance(data, dict) or set(data) != {"lines", "figures", "summary"}:
            raise ValueError("a report section is a map of lines, figures and summary")
        lines, figures, summary = data["lines"], data["figures"], data["summary"]
        if not isinstance(lines, list) or len(lines) > _MAX_SECTION_LINES or not all(
                isinstance(line, str) and len(line) <= _MAX_LINE for line in lines):
            raise ValueError(f"a report section's lines are at most {_MAX_SECTION_LINES} strings")
        if not isinstance(figures, list) or len(figures) > 100 or not all(
                isinstance(name, str) and FIGURE_NAME.fullmatch(name) for name in figures):
            raise ValueError("a report section's figures are plain .png file names")
        if summary is not None and (not isinstance(summary, list) or len(summary) != _SUMMARY_COLUMNS or not all(
                isinstance(cell, str) and len(cell) <= _MAX_LINE for cell in summary)):
            raise ValueError(f"a report section's summary is {_SUMMARY_COLUMNS} strings")
        return cls(lines=tuple(lines), figures=tuple(figures), summary=None if summary is None else tuple(summary))


def _file_stem(name: str) -> str:
    # Parameter names are identifiers (crystalbox.primitives checks them); the file name
    # does not rely on it.
    return re.sub(r"[^A-Za-z0-9_]", "_", name)[:40] or "p"


def _figures(study: LawStudy, directory: Path) -> dict[str, Path]:
    made: dict[str, Path] = {}
    stem = f"law{study.index}"
    name = study.law_parameter or "k"
    file_name = _file_stem(name)
    if study.law_family or study.law_continuation is not None:
        family = [(f"c = {c:.4g}", r) for c, r in study.law_family] or [("nominal c", study.law_continuation)]
        made["law_parameter"] = save(draw_bifurcation(
            family, title=f"law {study.index}: stationary states of the averaged system against {name}",
        ), directory / f"{stem}-vs-{file_name}.png")
    if study.coupling_family or study.coupling_continuation is not None:
        family = [(f"{name} = {p:.4g}", r) for p, r in study.coupling_family] or [
            (f"{name} nominal", study.coupling_continuation)]
        made["coupling"] = save(draw_bifurcation(
            family, title=f"law {study.index}: stationary states of the averaged system against c",
        ), directory / f"{stem}-vs-c.png")
    if study.curves or study.contours is not None:
        grid = contours = None
        if study.contours is not None:
            data = study.contours  # rows: c, columns: the law parameter
            grid = (data.rows, data.columns)
            contours = {name: data.component(name).T for name in data.state_names}
        made["plane"] = save(draw_parameter_plane(
            study.curves, title=f"law {study.index}: the (c, {name}) plane", grid=grid, contours=contours,
            axis_names=("c", name),
        ), directory / f"{stem}-plane.png")
    if study.kuramoto is not None:
        trace = study.kuramoto
        made["kuramoto"] = save(draw_kuramoto(
            trace.t, trace.controlled, trace.uncontrolled, title=f"law {study.index}: {study.infix}",
        ), directory / f"{stem}-kuramoto.png")
    return made


def _equations(study: LawStudy) -> list[str]:
    analysis = study.analysis
    lines = []
    latex = analysis.system.latex()
    if latex:
        lines.append("$$")
        lines.append(r"\begin{aligned}")
        lines.extend(line.replace(" = ", " &= ", 1) + r" \\" for line in latex)
        lines.append(r"\end{aligned}")
        lines.append("$$")
    else:
        lines.append(
            f"No closed form (the law is not a polynomial in the sensors): the averages are computed by the "
            f"trapezoid rule over the fast phase with {analysis.system.quadrature_nodes} nodes."
        )
    return lines


def _network_lines(study: LawStudy) -> list[str]:
    lines = []
    comparison = study.order_parameter
    if comparison is not None:
        predicted = comparison.predicted
        lines.append(f"- averaged amplitude equations (closed form, linear law): predicted mean Kuramoto r = "
                     f"{predicted.mean_r:.4f} ({predicted.status.code}); simulated {comparison.simulated_mean_r:.4f}"
                     f" ({comparison.simulation_status}); difference {comparison.difference:+.4f}")
    if study.kuramoto is not None:
        k = study.kuramoto
        lines.append(f"- Kuramoto order parameter after the transient: mean r = {k.window_mean(k.controlled):.4f} "
                     f"controlled, {k.window_mean(k.uncontrolled):.4f} uncontrolled.")
    return lines + [""]


def _law_section(study: LawStudy, figures: dict[str, Path], directory: Path) -> list[str]:
    lines = [f"## Law {study.index}: `{study.infix}`", ""]
    analysis = study.analysis
    if analysis is None:
        network = _network_lines(study) if study.order_parameter is not None or study.kuramoto is not None else []
        lines += network
        lines += ["Stages not completed:" if network else "The law could not be analysed:", "",
                  *_stage_table(study), ""]
        for key, path in figures.items():
            lines += [f"![{key}]({path.relative_to(directory).as_posix()})", ""]
        return lines
    prepared = analysis.prepared
    lines += [
        f"- simplified: ${prepared.latex}$ — {prepared.description}",
        f"- continuation parameter: `{study.law_parameter}` (nominal {study.nominal[study.law_parameter]:.6g});"
        f" coupling c = {study.nominal['c']:.6g}",
        f"- averaged prediction at the nominal parameters: "
        f"{'synchronised (a stable locked state exists)' if analysis.synchronised else 'not synchronised'}",
        *(f"- on the predicted orbit {_cell(text)}" for text in analysis.explanations),
        *(f"- **validity**: {_cell(text)}" for text in analysis.warnings),
        "",
        "Averaged amplitude/phase equations (first-order averaging, reference frequency ω̄ = mean ωⱼ):",
        "",
        *_equations(study),
        "",
        "Equilibria at the nominal parameters:",
        "",
        "| state | stability | largest Re λ |",
        "|---|---|---|",
    ]
    for equilibrium in analysis.search.equilibria:
        if equilibrium.trivial:
            state = "trivial (all amplitudes 0)"
        else:
            state = ", ".join(f"{n} = {v:.5g}" for n, v in zip(analysis.system.state_names, equilibrium.state))
        growth = max(v.real for v in equilibrium.eigenvalues)
        lines.append(f"| {state} | {equilibrium.stability.value} | {growth:+.3e} |")
    lines.append("")
    for result in (study.law_continuation, study.coupling_continuation):
        if result is not None:
            label = "c" if result.parameter in ("c", "c2") else result.parameter
            lines.append(f"- {_interval_text(stable_intervals(result), label)} "
                         f"(range studied [{result.bounds[0]:.4g}, {result.bounds[1]:.4g}]).")
    lines.append("")
    lines += _regime_lines(study)
    lines += _critical_lines(study)
    lines += _cycle_lines(study)
    lines += _harmonic_lines(study)
    lines += _orbit_lines(study)
    points = [p for r in (study.law_continuation, study.coupling_continuation) if r is not None
              for p in r.special_points]
    if points:
        lines += ["All special points found:", "", "| parameter | value | kind | located | meaning |",
                  "|---|---|---|---|---|"]
        for p in points:
            label = "c" if p.parameter in ("c", "c2") else p.parameter
            lines.append(f"| {label} | {p.value:.8g} | {p.kind} | {'yes' if p.located else 'no'} | {p.meaning} |")
        lines.append("")
    if study.floquet is not None:
        f = study.floquet
        if f.converged:
            moduli = ", ".join(f"{abs(m):.6f}" for m in f.nontrivial_multipliers)
            lines.append(f"- Floquet (full system, shooting): periodic orbit of period {f.period:.6g} "
                         f"(frequency {f.frequency:.6g}); non-trivial multipliers |μ| = {moduli}: "
                         f"**{f.stability.value}**; trivial multiplier error {f.trivial_error:.1e}.")
        else:
            lines.append(f"- Floquet (full system, shooting): {f.status.code} — {f.message}")
    if study.kuramoto is not None:
        k = study.kuramoto
        lines.append(f"- Kuramoto order parameter after the transient: mean r = {k.window_mean(k.controlled):.4f} "
                     f"controlled, {k.window_mean(k.uncontrolled):.4f} uncontrolled.")
    lines.append("")
    captions = {
        "law_parameter": f"stationary states against {study.law_parameter} at several couplings "
                         "(solid stable, dashed unstable)",
        "coupling": "stationary states against c at several parameter values",
        "plane": f"fold/Hopf curves and contour lines in the (c, {study.law_parameter}) plane",
        "kuramoto": "Kuramoto order parameter r(t), controlled (green) and uncontrolled (blue)",
    }
    for key, path in figures.items():
        lines += [f"![{captions[key]}]({path.relative_to(directory).as_posix()})", "", f"*{captions[key]}*", ""]
    if study.unsuccessful:
        lines += ["Stages not completed (the results above do not use them):", "", *_stage_table(study)]
    lines += ["", f"(analysed in {study.seconds:.1f} s)", ""]
    return lines


def _stage_table(study: LawStudy) -> list[str]:
    """A table of the stages that failed or were skipped: stage, status, message."""
    lines = ["| stage | status | message |", "|---|---|---|"]
    for stage in study.unsuccessful:
        lines.append(f"| {stage.title} | **{stage.status}** | {_cell(stage.message)} |")
    return lines


def _label(parameter: str) -> str:
    return "c" if parameter in ("c", "c2") else parameter


def _cell(text: str) -> str:
    """Text for a Markdown table cell: printable, on one line, its bars escaped (|ΔΩ| is in methods)."""
    return printable(str(text).replace("\n", " ")).replace("|", "\\|")


def _full_value(entry) -> str:
    """The full system's value of a critical value, or why there is none, for a table cell."""
    search = entry.search
    if math.isfinite(entry.full_system):
        if search is not None and search.status != "located":
            low, high = search.bracket
            return f"{entry.full_system:.6g} ({search.status}: within [{low:.6g}, {high:.6g}])"
        return f"{entry.full_system:.6g}"
    if search is not None:
        return f"not found ({search.status})"
    return "—"


def _critical_lines(study: LawStudy) -> list[str]:
    if not study.critical:
        return ["No parameter value in the ranges studied changes the regime.", ""]
    lines = ["Critical values: each edge of a region, predicted by the averaged system (or harmonic balance) "
             "and located on the full system by direct simulations (averaging predicts, the full system "
             "decides):", "",
             "| parameter | predicted | what | below → above (predicted) | full system | averaging error | method |",
             "|---|---|---|---|---|---|---|"]
    for entry in study.critical:
        error = entry.full_system - entry.predicted
        relative = f"{error:+.4g} ({100 * error / abs(entry.predicted):+.2f} %)" if (
            math.isfinite(error) and entry.predicted) else "—"
        seen = ""
        if entry.search is not None and entry.search.below is not None:
            seen = f" (full system: {entry.search.below} → {entry.search.above})"
        predicted = f"{entry.predicted:.8g}" if math.isfinite(entry.predicted) else "— (none)"
        what = entry.edge.kind + ("" if entry.predicted_by == "averaged" else f" ({entry.predicted_by})")
        lines.append(f"| {_cell(_label(entry.parameter))} | {predicted} | {_cell(what)} | "
                     f"{entry.edge.below} → {entry.edge.above} | {_full_value(entry)}{seen} | {relative} | "
                     f"{_cell(entry.method)} |")
    return lines + [""]


def _regime_lines(study: LawStudy) -> list[str]:
    lines = []
    for regimes in study.regimes:
        source = ("the full system's periodic orbit: first-order averaging does not see this law"
                  if study.blind is not None and regimes.parameter == study.law_parameter else
                  "all attractors of the averaged system: phase-locked equilibria, libration and rotation cycles, "
                  "the trivial state")
        lines += [f"Regimes against {_label(regimes.parameter)} (from {source}):", "",
                  "| from | to | regime | attractors |", "|---|---|---|---|"]
        for region in regimes.regions:
            lines.append(f"| {region.low:.6g} | {region.high:.6g} | **{region.regime}** | "
                         f"{', '.join(str(a) for a in region.attractors)} |")
        lines.append("")
    return lines


def _cycle_lines(study: LawStudy) -> list[str]:
    lines = []
    for family in study.cycles:
        for cycle in family.cycles:
            lines.append(f"- limit cycle of the averaged system from the Hopf point {_label(cycle.parameter)} = "
                         f"{cycle.hopf_value:.6g} ({len(cycle.points)} cycles, frame of oscillator "
                         f"{cycle.reference}): {cycle.message}")
            for point in cycle.special_points:
                lines.append(f"  - {point.kind} at {_label(cycle.parameter)} = {point.value:.8g}"
                             f"{'' if point.located else ' (bracketed)'}: {point.meaning}")
        for failure in family.failures:
            lines.append(f"- {failure}")
    return lines + ([""] if lines else [])


def _harmonic_lines(study: LawStudy) -> list[str]:
    harmonic = study.harmonic_balance
    if harmonic is None:
        return []
    lines = ["Harmonic balance of the full system's locked orbit (the frequency's convergence in the number "
             "of harmonics H):", "", "| H | status | Ω | first-harmonic amplitudes |", "|---|---|---|---|"]
    for result in harmonic.convergence:
        amplitudes = ", ".join(f"{a:.5g}" for a in result.first_harmonic_amplitudes)
        lines.append(f"| {result.harmonics} | {result.status.code} | {result.frequency:.8g} | {amplitudes} |")
    branch = harmonic.branch
    if branch is not None:
        fold = "no fold" if branch.threshold is None else f"a fold at {branch.parameter} = {branch.threshold:.6g}"
        lines += ["", f"- continued in {branch.parameter} with H = {branch.harmonics}: {fold} (the locked orbit "
                  f"exists on the nominal side only; harmonic balance does not decide stability): {branch.message}"]
    return lines + [""]


def _orbit_lines(study: LawStudy) -> list[str]:
    orbit = study.orbit
    if orbit is None:
        return []
    lines = [f"- the full system's periodic orbit continued in {_label(orbit.parameter)} (shooting, Floquet "
             f"multipliers; first-order averaging does not see this law): {len(orbit.points)} orbits; {orbit.message}"]
    for point in orbit.special_points:
        lines.append(f"  - {point.kind} at {_label(orbit.parameter)} = {point.value:.8g}"
                     f"{'' if point.located else ' (bracketed)'}: {point.meaning}")
    lines += [f"- {_cell(note)}" for note in study.blind.notes]
    return lines + [""]


def _summary(study: LawStudy) -> tuple[str, str, str, str, str]:
    values = "; ".join(
        f"{_label(p.parameter)}* = " + (f"{p.predicted:.4g}" if math.isfinite(p.predicted) else "(no prediction)")
        + (f" → {p.full_system:.4g}" + ("" if p.search is None or p.search.status == "located" else " (?)")
           if math.isfinite(p.full_system) else " ✗")
        for p in study.critical
    ) or "none"
    regime = "—"
    for regimes in study.regimes:
        if regimes.parameter == study.law_parameter:
            here = regimes.regime_at(study.nominal.get(study.law_parameter, math.nan))
            regime = "—" if here is None else str(here)
    verdict = "—" if study.floquet is None else (
        study.floquet.stability.value if study.floquet.converged else study.floquet.status.code)
    return (str(study.index), f"`{study.infix}`", regime, values, verdict)


def law_section(study: LawStudy, directory: str | Path) -> ReportSection:
    """Draw one law's figures into ``directory`` and return its section of the report."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    figures = _figures(study, directory)
    return ReportSection(lines=tuple(_law_section(study, figures, directory)),
                         figures=tuple(path.name for path in figures.values()), summary=_summary(study))


def refused_section(index: int, reason: str) -> ReportSection:
    """The section of a law the analysis did not take (beyond the service's limits, or its deadline): why."""
    reason = printable(reason).replace("|", "\\|")
    return ReportSection(lines=(f"## Law {index}: not analysed", "", f"{reason}", ""),
                         summary=(str(index), "(not analysed)", "—", "—", "—"))


def tongue_section(tongue: ArnoldTongue, directory: str | Path) -> ReportSection:
    """Draw the Arnold tongue into ``directory`` and return its section of the report."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = save(draw_arnold_tongue(tongue, title="uncontrolled system: observed |ΔΩ|", threshold=TONGUE_THRESHOLD),
                directory / "arnold-tongue.png")
    return ReportSection(lines=("## The uncontrolled system", "", f"![Arnold tongue]({path.name})", "",
                                f"*Arnold tongue: observed |ΔΩ| of the uncontrolled pair over detuning and coupling; "
                                f"white: |ΔΩ| ≤ {TONGUE_THRESHOLD:g}; dashed: Adler's |Δω| = c.*", ""),
                         figures=(path.name,))


def write_report(
    directory: str | Path,
    problem: Problem,
    studies: Sequence[LawStudy],
    *,
    title: str,
    tongue: ArnoldTongue | None = None,
) -> FrontReport:
    """Write ``report.md`` and its figures into ``directory`` (created if missing).

    The studies' sections (:func:`law_section`) and the tongue's (:func:`tongue_section`)
    put together by :func:`assemble_report`.
    """
    directory = Path(directory)
    sections = [law_section(study, directory) for study in studies]
    front = () if tongue is None else (tongue_section(tongue, directory),)
    return assemble_report(directory, problem, sections, title=title, front=front)


def assemble_report(
    directory: str | Path,
    problem: Problem,
    laws: Sequence[ReportSection],
    *,
    title: str,
    front: Sequence[ReportSection] = (),
) -> FrontReport:
    """Write ``report.md`` into ``directory`` from the laws' sections and the front's (the tongue).

    The figures the sections link must already be in ``directory``. ``title`` and the
    problem's name are shown through :func:`~crystalbox.terminal.printable` (they may
    come from a peer).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    network = problem.network
    name = printable(problem.name, max_chars=200).replace("`", "'")
    lines = [
        f"# {printable(title, max_chars=300)}",
        "",
        f"Problem `{name}`: {network.size} van der Pol oscillators, ω = "
        f"{', '.join(f'{w:.6g}' for w in network.omega)}, α = {', '.join(f'{a:g}' for a in network.alpha)}, "
        f"β = {', '.join(f'{b:g}' for b in network.beta)}, coupling c1 = {network.c1:g}, c2 = c = {network.c2:g}.",
        "",
        "Each law is simplified, averaged (Krylov–Bogoliubov, first order), and the stationary states of the "
        "averaged amplitude/phase system are continued (pseudo-arclength) in the law's parameter and in the "
        "coupling; folds, Hopf and branch points are located on the augmented systems, the cycles born at Hopf "
        "points are continued, and the regime (phase-locked, libration, drifting, quenched) is decided from all "
        "attractors; each edge of a region is then located on the full system by direct simulations.",
        "",
        "| # | law | regime (averaged, nominal) | critical values: predicted → full system | Floquet |",
        "|---|---|---|---|---|",
    ]
    for section in laws:
        if section.summary is not None:
            lines.append("| " + " | ".join(section.summary) + " |")
    lines += ["", "(predicted: the averaged system, or the full system's periodic orbit and harmonic balance where "
              "averaging does not see the law; → the full system's value: where direct simulations change regime, or "
              "where its periodic orbit loses stability; (?) a search stopped by its budget; ✗ none found)", ""]
    written: list[Path] = []
    for section in (*front, *laws):
        lines += section.lines
        written.extend(directory / name for name in section.figures)
    path = directory / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return FrontReport(path=path, figures=tuple(written))


def analysis_record(study: LawStudy, *, run_id: str, source: str, report: Path | None) -> dict:
    """The ``/analysis`` log record of one law (schema in :mod:`crystalbox.io.runlog`)."""
    analysis = study.analysis
    unsuccessful = study.unsuccessful
    record: dict = {
        "run_id": run_id,
        "front_index": study.index,
        "source": source,
        # The averaging decides whether there is an analysis at all (else the first stage
        # that failed or was skipped: the simplification, the closed form of a large
        # network); every stage's own status is in "stages".
        "status": "ok" if analysis is not None else (str(unsuccessful[0].status) if unsuccessful else "failed"),
        "message": "; ".join(f"{s.stage}: {s.status}: {s.message}" for s in unsuccessful) or None,
        "stages": [s.to_json() for s in study.stages],
        "law": {"tree": law_to_wire(study.law), "infix": to_infix(study.law)},
        "seconds": study.seconds,
        "report": None if report is None else str(report),
    }
    if analysis is not None:
        system = analysis.system
        record["simplified"] = {"infix": str(analysis.prepared.folded), "latex": analysis.prepared.latex, "tree": None}
        record["averaged_equations"] = {
            "variables": list(system.state_names),
            "equations": [{"lhs": line.split(" = ", 1)[0], "rhs": line.split(" = ", 1)[1]}
                          for line in system.latex()],
            "parameters": {n: json_number(v) for n, v in system.parameters.items()},
        }
        record["equilibria"] = [
            {"state": [json_number(math.nan if v is None else v) for v in e.state],
             "state_names": list(system.state_names),
             "stable": e.stable,
             "eigenvalues": [[json_number(v.real), json_number(v.imag)] for v in e.eigenvalues],
             "kind": "trivial" if e.trivial else "locked"}
            for e in analysis.search.equilibria
        ]
    record["continuation"] = [r.to_json() for r in (study.law_continuation, study.coupling_continuation)
                              if r is not None]
    record["curves"] = [c.to_json() for c in study.curves]
    if study.order_parameter is not None:
        comparison = study.order_parameter
        record["order_parameter"] = {
            "predicted_mean_r": json_number(comparison.predicted.mean_r),
            "prediction_status": comparison.predicted.status.code,
            "simulated_mean_r": json_number(comparison.simulated_mean_r),
            "simulation_status": comparison.simulation_status,
        }
    record["critical_values"] = [p.to_json() for p in study.critical]
    record["regions"] = [{"parameter": m.parameter, "regions": m.to_json()} for m in study.regimes]
    record["cycles"] = [cycle.to_json() for family in study.cycles for cycle in family.cycles]
    if study.harmonic_balance is not None:
        record["harmonic_balance"] = study.harmonic_balance.to_json()
    if study.orbit is not None:
        record["orbit"] = study.orbit.to_json()
    record["warnings"] = [] if analysis is None else list(analysis.warnings)
    record["notes"] = (list(study.notes) + [note for family in study.cycles for note in family.notes]
                       + ([] if study.blind is None else list(study.blind.notes)))
    if analysis is not None:
        record["explanations"] = list(analysis.explanations)
    if study.floquet is not None:
        f = study.floquet
        record["floquet"] = {
            "verdict": f.stability.value if f.converged else f.status.code,
            "multipliers": [[json_number(m.real), json_number(m.imag)] for m in f.multipliers],
            "message": f.message,
        }
    return record


def refused_record(index: int, tree: Mapping[str, Any], reason: str, *, run_id: str, source: str,
                   report: Path | None) -> dict:
    """The ``/analysis`` record of a law the analysis did not take: its wire tree as received and why.

    No infix: a tree beyond the limits may be too deep to print.
    """
    stage = StageResult(stage=Stage.ADMISSION, title="the service's limits", status=StageStatus.FAILED,
                        message=reason).to_json()
    wire = {"tokens": list(tree["tokens"]), "constants": dict(tree["constants"])}
    return {"run_id": run_id, "front_index": index, "source": source, "status": str(StageStatus.FAILED),
            "message": f"{Stage.ADMISSION}: {StageStatus.FAILED}: {reason}", "stages": [stage],
            "law": {"tree": wire, "infix": ""}, "seconds": 0.0, "report": None if report is None else str(report)}
