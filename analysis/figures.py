"""Figures of the analysis report, drawn like the paper's: PNG files with labelled axes.

Every ``draw_*`` function takes computed results and returns a matplotlib
``Figure`` (the object API: no pyplot state, no display needed); :func:`save` writes it
as PNG. Nothing here computes science.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .branches import ContinuationResult, Curve, PointKind, wrap_phase
from .tongue import ArnoldTongue

_DPI = 120
_MARKERS = {PointKind.FOLD: ("v", "fold"), PointKind.HOPF: ("s", "Hopf"), PointKind.BRANCH: ("D", "branch point")}
_STATE_LABELS = {"R0": "$R_0$", "R1": "$R_1$", "psi1": r"$\Delta\Theta = \psi_1$"}
_PARAMETER_LABELS = {"k": "$k$", "c2": "$c$", "gamma": r"gain $\gamma$", "delta_omega": r"$\Delta\omega$"}


def parameter_label(name: str) -> str:
    """Axis label of a continuation parameter."""
    return _PARAMETER_LABELS.get(name, name)


def state_label(name: str) -> str:
    """Axis label of a reduced state component."""
    return _STATE_LABELS.get(name, name)


def _runs(mask: np.ndarray) -> list[slice]:
    """Maximal runs of equal values in a boolean array, as slices overlapping by one point."""
    if mask.size == 0:
        return []
    edges = np.flatnonzero(mask[1:] != mask[:-1]) + 1
    starts = np.concatenate([[0], edges])
    stops = np.concatenate([edges + 1, [mask.size]])
    return [slice(int(a), int(min(b, mask.size))) for a, b in zip(starts, stops)]


def _plotted(values: np.ndarray, column: np.ndarray, phase: bool) -> tuple[np.ndarray, np.ndarray]:
    """A branch's column ready to plot: a phase wrapped into (−π, π], with a gap where it wraps."""
    if not phase:
        return values, column
    wrapped = wrap_phase(column)
    jumps = np.flatnonzero(np.abs(np.diff(wrapped)) > np.pi) + 1
    return np.insert(values.astype(float), jumps, np.nan), np.insert(wrapped, jumps, np.nan)


def draw_bifurcation(
    results: Sequence[tuple[str, ContinuationResult]],
    *,
    title: str,
    states: Sequence[str] | None = None,
) -> Figure:
    """One panel per state component against the continuation parameter.

    Stable parts of a branch are solid, unstable parts dashed; folds, Hopf and branch
    points are marked; phases are drawn wrapped into (−π, π]. ``results`` pairs a legend label (``"c = 0.022"``) with a
    continuation result; all share one parameter.
    """
    if not results:
        raise ValueError("nothing to draw: no continuation results")
    names = tuple(states or results[0][1].state_names)
    figure = Figure(figsize=(4.2 * len(names), 3.6), layout="constrained")
    axes = figure.subplots(1, len(names), squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(len(results))]
    marked: set[PointKind] = set()
    for (label, result), colour in zip(results, colours):
        indices = [result.state_names.index(n) for n in names]
        for b, branch in enumerate(result.branches):
            for run in _runs(np.asarray(branch.stable, dtype=bool)):
                stable = bool(branch.stable[run.start])
                for ax, i in zip(axes, indices):
                    x, y = _plotted(branch.values[run], branch.states[run, i], result.state_names[i].startswith("psi"))
                    ax.plot(
                        x,
                        y,
                        color=colour,
                        linestyle="-" if stable else "--",
                        linewidth=1.6 if stable else 1.0,
                        label=label if (b == 0 and ax is axes[0] and run.start == 0) else None,
                    )
        for point in result.special_points:
            if point.kind not in _MARKERS:
                continue
            marker, name = _MARKERS[point.kind]
            for ax, i in zip(axes, indices):
                y = wrap_phase(point.state[i]) if result.state_names[i].startswith("psi") else point.state[i]
                ax.plot(
                    point.value, y, marker=marker, color="black", markersize=6, linestyle="none",
                    label=name if (point.kind not in marked and ax is axes[0]) else None,
                )
            marked.add(point.kind)
    parameter = results[0][1].parameter
    for ax, name in zip(axes, names):
        ax.set_xlabel(parameter_label(parameter))
        ax.set_ylabel(state_label(name))
        ax.grid(alpha=0.3)
    axes[0].plot([], [], color="grey", linestyle="-", label="stable")
    axes[0].plot([], [], color="grey", linestyle="--", label="unstable")
    axes[0].legend(fontsize=7, loc="best")
    figure.suptitle(title, fontsize=10)
    return figure


def draw_parameter_plane(
    curves: Sequence[Curve],
    *,
    title: str,
    grid: tuple[np.ndarray, np.ndarray] | None = None,
    contours: Mapping[str, np.ndarray] | None = None,
    axis_names: tuple[str, str] = ("c2", "k"),
) -> Figure:
    """The two-parameter plane: fold and Hopf curves and contour lines of the stable state.

    ``grid`` is ``(first_values, second_values)`` of the contour data; each entry of
    ``contours`` is an array of shape ``(len(second), len(first))`` with NaN where no
    stable locked state exists. One panel per contour quantity (or one without).
    """
    names = list(contours or {}) or [None]
    figure = Figure(figsize=(4.4 * len(names), 3.8), layout="constrained")
    axes = figure.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        if name is not None and grid is not None:
            first, second = grid
            values = np.asarray(contours[name], dtype=float)
            if np.isfinite(values).any():
                lines = ax.contour(first, second, values, levels=8, cmap="viridis", linewidths=0.9)
                ax.clabel(lines, fontsize=6, fmt="%.3g")
            ax.set_title(f"contours of {state_label(name)}", fontsize=9)
        for curve in curves:
            order = [curve.parameters.index(a) for a in axis_names]
            style = "-" if curve.kind is PointKind.FOLD else ":"
            colour = "black" if curve.kind is PointKind.FOLD else "tab:red"
            ax.plot(curve.values[:, order[0]], curve.values[:, order[1]], style, color=colour,
                    label="fold curve" if curve.kind is PointKind.FOLD else "Hopf curve")
        ax.set_xlabel(parameter_label(axis_names[0]))
        ax.set_ylabel(parameter_label(axis_names[1]))
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            unique = dict(zip(labels, handles))
            ax.legend(unique.values(), unique.keys(), fontsize=7)
    figure.suptitle(title, fontsize=10)
    return figure


def draw_kuramoto(
    t: np.ndarray,
    controlled: np.ndarray,
    uncontrolled: np.ndarray,
    *,
    title: str,
    window: tuple[float, float] | None = None,
) -> Figure:
    """Kuramoto order parameter r(t), controlled (green) against uncontrolled (blue), as in the paper."""
    figure = Figure(figsize=(7.0, 3.2), layout="constrained")
    ax = figure.subplots()
    ax.plot(t, uncontrolled, color="tab:blue", linewidth=0.8, label="uncontrolled")
    ax.plot(t, controlled, color="tab:green", linewidth=0.8, label="controlled")
    if window is not None:
        ax.set_xlim(*window)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time $t$")
    ax.set_ylabel("Kuramoto order parameter $r$")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    return figure


def draw_arnold_tongue(tongue: ArnoldTongue, *, title: str, threshold: float) -> Figure:
    """|ΔΩ| of the uncontrolled pair over (Δω, c) with the locked region and Adler's boundary."""
    figure = Figure(figsize=(5.6, 4.0), layout="constrained")
    ax = figure.subplots()
    mesh = ax.pcolormesh(tongue.detunings, tongue.couplings, tongue.frequency_difference, shading="nearest",
                         cmap="magma")
    figure.colorbar(mesh, ax=ax, label=r"observed $|\Delta\Omega|$")
    locked = tongue.locked(threshold).astype(float)
    if 0 < locked.sum() < locked.size:
        ax.contour(tongue.detunings, tongue.couplings, locked, levels=[0.5], colors="white", linewidths=1.2)
    ax.plot([], [], color="white", label=rf"simulated locking ($|\Delta\Omega| \leq$ {threshold:g})")
    c = np.linspace(0.0, float(tongue.couplings.max()), 50)
    ax.plot(c, c, "--", color="cyan", linewidth=1.0, label=r"Adler: $|\Delta\omega| = c$")
    ax.plot(-c, c, "--", color="cyan", linewidth=1.0)
    ax.set_xlim(float(tongue.detunings.min()), float(tongue.detunings.max()))
    ax.set_ylim(float(tongue.couplings.min()), float(tongue.couplings.max()))
    ax.set_xlabel(r"detuning $\Delta\omega = \omega_1 - \omega_0$")
    ax.set_ylabel("coupling $c$")
    ax.legend(fontsize=7, loc="upper right", facecolor="grey", framealpha=0.6)
    ax.set_title(title, fontsize=9)
    return figure


def save(figure: Figure, path: str | Path) -> Path:
    """Write a figure as PNG (directories created) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=_DPI)
    return path
