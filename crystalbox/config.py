"""Problem configuration: TOML in, frozen dataclasses out, every value validated.

``load_config(path)`` is the one way to read a configuration. Errors name the key and
the offending value (``oscillators.omega[1] must be > 0, got -1``); unknown keys are
errors too, with the nearest known key suggested. The file format is documented key by
key in ``docs/config.md``; ``examples/sync.toml`` and ``examples/desync.toml`` are the
paper's two reference experiments.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from .errors import ConfigError
from .expression import DEFAULT_MAX_BYTES, DEFAULT_MAX_HEIGHT, DEFAULT_MAX_NODES, TreeLimits
from .frequency import FrequencyMeasure, MeasureSettings
from .model import OscillatorNetwork, default_sensors, sensor_weights
from .primitives import FUNCTIONS, PAPER_FUNCTION_SET, Primitives
from .problem import ConstantFit, ConstantOptimizer, CostKind, Objectives, Problem
from .simulation import Integrator, KernelSettings, SimulationSettings
from .topology import Distribution, CouplingForm, Normalisation, Topology, adjacency, coupling_matrix, draw


@dataclass(frozen=True, slots=True, kw_only=True)
class ProblemConfig:
    """A whole configuration as the core reads it: the evaluation problem, and ``[gp]`` for the search.

    The search's own settings (population, operators, seed) are the coordinator's
    concern: ``[gp]`` is kept here as read (``gp_table``) and validated by
    :func:`coordinator.settings.search_config`, which also rejects its unknown keys. What
    the workers need of it is read here: the constant fit (``[gp].constant_*`` and
    ``initial_constant``), which :func:`search_problem` puts into the problem.
    """

    problem: Problem
    constant_fit: ConstantFit = ConstantFit(optimizer=ConstantOptimizer.LEASTSQ)
    gp_table: Mapping[str, Any] = dataclasses.field(default_factory=lambda: MappingProxyType({}))
    description: str = ""


# ------------------------------------------------------------------------------ reading

_MISSING: Any = object()


def _show(value: object) -> str:
    text = repr(value) if isinstance(value, str) else str(value).lower() if isinstance(value, bool) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Table:
    """One TOML table being read: every key must be taken exactly once.

    Public as :data:`ConfigTable` for the services' own tables (``[gp]`` in
    :mod:`coordinator.settings`), so that their messages read like the core's.
    """

    def __init__(self, data: object, path: str) -> None:
        if not isinstance(data, dict):
            raise ConfigError(f"{path} must be a table, got {_show(data)}")
        self.data = data
        self.path = path
        self.taken: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self.taken.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise ConfigError(f"{self.key(name)} is required")
        return default

    def table(self, name: str) -> _Table:
        return _Table(self.raw(name, {}), self.key(name))

    def finish(self) -> None:
        for name in self.data:
            if name not in self.taken:
                close = difflib.get_close_matches(name, sorted(self.taken), n=1)
                hint = f" (did you mean {self.key(close[0])}?)" if close else f" (known: {', '.join(sorted(self.taken))})"
                raise ConfigError(f"unknown key {self.key(name)}{hint}")

    # typed readers -------------------------------------------------------------------

    def number(self, name: str, default: Any = _MISSING, check: Callable[[float], str | None] | None = None) -> float:
        return _number(self.raw(name, default), self.key(name), check)

    def optional_number(self, name: str, check: Callable[[float], str | None] | None = None) -> float | None:
        value = self.raw(name, None)
        return None if value is None else _number(value, self.key(name), check)

    def integer(self, name: str, default: Any = _MISSING, minimum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.key(name)} must be an integer, got {_show(value)}")
        if minimum is not None and value < minimum:
            raise ConfigError(f"{self.key(name)} must be >= {minimum}, got {_show(value)}")
        return value

    def string(self, name: str, default: Any = _MISSING) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise ConfigError(f"{self.key(name)} must be a string, got {_show(value)}")
        return value

    def choice(self, name: str, kind: type[enum.StrEnum], default: Any = _MISSING) -> Any:
        value = self.raw(name, default)
        if isinstance(value, kind):
            return value
        allowed = [member.value for member in kind]
        if value not in allowed:
            raise ConfigError(f"{self.key(name)} must be one of {', '.join(map(repr, allowed))}, got {_show(value)}")
        return kind(value)

    def strings(self, name: str, default: Any = _MISSING) -> tuple[str, ...]:
        value = self.raw(name, default)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{self.key(name)} must be a list of strings, got {_show(value)}")
        for i, item in enumerate(value):
            if not isinstance(item, str):
                raise ConfigError(f"{self.key(name)}[{i}] must be a string, got {_show(item)}")
        return tuple(value)

    def vector(self, name: str, size: int | None, default: Any = _MISSING,
               check: Callable[[float], str | None] | None = None, scalar_ok: bool = False) -> tuple[float, ...]:
        value = self.raw(name, default)
        if scalar_ok and not isinstance(value, (list, tuple)):
            if size is None:
                raise ConfigError(f"{self.key(name)} must be a list of numbers, got {_show(value)}")
            return (_number(value, self.key(name), check),) * size
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{self.key(name)} must be a list of numbers, got {_show(value)}")
        if size is not None and len(value) != size:
            raise ConfigError(f"{self.key(name)} must have {size} entries (one per oscillator), got {len(value)}")
        return tuple(_number(item, f"{self.key(name)}[{i}]", check) for i, item in enumerate(value))

    def matrix(self, name: str, size: int, default: Any = _MISSING) -> tuple[tuple[float, ...], ...]:
        value = self.raw(name, default)
        if not isinstance(value, (list, tuple)) or len(value) != size:
            raise ConfigError(f"{self.key(name)} must be a {size}x{size} list of lists, got {_show(value)}")
        rows = []
        for i, row in enumerate(value):
            if not isinstance(row, (list, tuple)) or len(row) != size:
                raise ConfigError(f"{self.key(name)}[{i}] must be a list of {size} numbers, got {_show(row)}")
            rows.append(tuple(_number(item, f"{self.key(name)}[{i}][{j}]") for j, item in enumerate(row)))
        return tuple(rows)


ConfigTable = _Table


def _number(value: object, key: str, check: Callable[[float], str | None] | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} must be a number, got {_show(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{key} must be finite, got {_show(value)}")
    if check is not None:
        problem = check(number)
        if problem:
            raise ConfigError(f"{key} must be {problem}, got {_show(value)}")
    return number


def _positive(x: float) -> str | None:
    return None if x > 0 else "> 0"


def _non_negative(x: float) -> str | None:
    return None if x >= 0 else ">= 0"


def _fraction(x: float) -> str | None:
    return None if 0 <= x < 1 else "in [0, 1)"


def _open_fraction(x: float) -> str | None:
    return None if 0 < x <= 1 else "in (0, 1]"


def probability(x: float) -> str | None:
    """A check for ``ConfigTable.number``: None for a probability in [0, 1], else what it must be."""
    return None if 0 <= x <= 1 else "in [0, 1]"


# ------------------------------------------------------------------------------ sections


def _seed(table: _Table) -> int:
    return table.integer("seed", minimum=0)


def _drawn(value: object, key: str, size: int | None, check: Callable[[float], str | None] | None
           ) -> tuple[float, ...]:
    """N values from a distribution table ``{distribution = ..., seed = ...}``."""
    table = _Table(value, key)
    kind = table.choice("distribution", Distribution)
    if size is None:
        raise ConfigError(f"{key}: a drawn value needs oscillators.count (how many oscillators)")
    if kind is Distribution.NORMAL:
        first = table.number("mean")
        second = table.number("std", check=_non_negative)
    else:
        first = table.number("low")
        second = table.number("high")
        if not first < second:
            raise ConfigError(f"{table.key('high')} must be > {table.key('low')} ({_show(first)}), got {_show(second)}")
    values = draw(kind, size, seed=_seed(table), first=first, second=second)
    table.finish()
    if check is not None:
        for i, v in enumerate(values):
            problem = check(v)
            if problem:
                raise ConfigError(f"{key} drew {key}[{i}] = {v:.6g}, which must be {problem}: change the distribution")
    return values


def _per_oscillator(table: _Table, name: str, size: int | None, default: Any = _MISSING,
                    check: Callable[[float], str | None] | None = None, scalar_ok: bool = False
                    ) -> tuple[float, ...]:
    """A list of N numbers, one number for all (``scalar_ok``), or a distribution table."""
    value = table.raw(name, default)
    if isinstance(value, dict):
        return _drawn(value, table.key(name), size, check)
    return table.vector(name, size, default, check=check, scalar_ok=scalar_ok)


def _coupling_matrix(coupling: _Table, name: str, size: int, clusters: tuple[int, ...]
                     ) -> tuple[tuple[float, ...], ...]:
    """An explicit N×N matrix, or a generated one from ``{topology = ...}``."""
    value = coupling.raw(name, None)
    if value is None:
        return tuple((0.0,) * size for _ in range(size))
    if not isinstance(value, dict):
        return coupling.matrix(name, size)
    table = _Table(value, coupling.key(name))
    topology = table.choice("topology", Topology)
    options: dict[str, Any] = {}
    if topology is Topology.RING:
        options["neighbours"] = table.integer("neighbours", 1, minimum=1)
    elif topology is Topology.RANDOM:
        options["probability"] = table.number("probability", check=probability)
        options["seed"] = _seed(table)
    elif topology is Topology.HIERARCHICAL:
        if not clusters:
            raise ConfigError(f"{table.key('topology')} = 'hierarchical' needs oscillators.clusters (cluster sizes)")
        options.update(clusters=clusters, inside=table.number("inside"), between=table.number("between"))
    form = table.choice("form", CouplingForm, CouplingForm.DIFFUSIVE)
    normalisation = table.choice("normalise", Normalisation, Normalisation.NONE)
    table.finish()
    try:
        a = adjacency(topology, size, **options)
    except ValueError as error:
        raise ConfigError(f"{table.path}: {error}") from None
    return coupling_matrix(a, form=form, normalisation=normalisation)


def _actuator(control: _Table, network: dict, size: int) -> tuple[float, ...]:
    """Gains g_i: a list, ``"all"``, or ``{cluster = k, gain = g}`` (u into cluster k only)."""
    value = control.raw("actuator", "all")
    if value == "all":
        return (1.0,) * size
    if isinstance(value, dict):
        table = _Table(value, control.key("actuator"))
        cluster = table.integer("cluster", minimum=0)
        gain = table.number("gain", 1.0)
        table.finish()
        clusters = network["clusters"]
        if cluster >= len(clusters):
            raise ConfigError(f"{table.key('cluster')} must name one of the {len(clusters)} cluster(s) of "
                              f"oscillators.clusters, got {cluster}")
        start = sum(clusters[:cluster])
        return tuple(gain if start <= i < start + clusters[cluster] else 0.0 for i in range(size))
    if isinstance(value, str):
        raise ConfigError(f"{control.key('actuator')} must be \"all\", a list of {size} gains or "
                          f"{{cluster = k, gain = g}}, got {_show(value)}")
    return control.vector("actuator", size)


def _network(root: _Table, control: _Table) -> OscillatorNetwork:
    oscillators = root.table("oscillators")
    count = oscillators.raw("count", None)
    if count is not None:
        count = oscillators.integer("count", minimum=1)
    omega = _per_oscillator(oscillators, "omega", count, check=_positive)
    if not omega:
        raise ConfigError("oscillators.omega must list at least one frequency")
    size = len(omega)
    if count is not None and count != size:
        raise ConfigError(f"oscillators.omega must have oscillators.count = {count} entries, got {size}")
    raw_clusters = oscillators.raw("clusters", [])
    if not isinstance(raw_clusters, list) or not all(
        isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in raw_clusters
    ):
        raise ConfigError(f"oscillators.clusters must be a list of cluster sizes >= 1, got {_show(raw_clusters)}")
    clusters = tuple(raw_clusters)
    if clusters and sum(clusters) != size:
        raise ConfigError(f"oscillators.clusters must add up to the {size} oscillators, got {sum(clusters)}")
    network: dict[str, Any] = dict(
        omega=omega,
        alpha=_per_oscillator(oscillators, "alpha", size, check=_non_negative, scalar_ok=True),
        beta=_per_oscillator(oscillators, "beta", size, check=_positive, scalar_ok=True),
        x_initial=_per_oscillator(oscillators, "x_initial", size, scalar_ok=True),
        xdot_initial=_per_oscillator(oscillators, "xdot_initial", size, scalar_ok=True),
    )
    if clusters:  # only then: a network without clusters keeps its old problem hash
        network["clusters"] = clusters
    oscillators.finish()
    coupling = root.table("coupling")
    network.update(
        c1=coupling.number("c1", 0.0),
        c2=coupling.number("c2", 0.0),
        kappa=_coupling_matrix(coupling, "kappa", size, clusters),
        epsilon=_coupling_matrix(coupling, "epsilon", size, clusters),
    )
    coupling.finish()
    network["actuator"] = _actuator(control, {"clusters": clusters}, size)
    return OscillatorNetwork(**network)


def _primitives(control: _Table, network: OscillatorNetwork) -> Primitives:
    sensors = control.strings("sensors", list(default_sensors(network.size)))
    for i, name in enumerate(sensors):
        try:
            sensor_weights(name, network)
        except ValueError as error:
            raise ConfigError(f"control.sensors[{i}]: {error}") from None
    functions = control.strings("functions", list(PAPER_FUNCTION_SET))
    for i, name in enumerate(functions):
        if name not in FUNCTIONS:
            raise ConfigError(f"control.functions[{i}] must be one of {', '.join(FUNCTIONS)}, got {name!r}")
    constants = control.strings("constants", ["k"])
    control.finish()
    return Primitives(functions=functions, sensors=sensors, constants=constants)


def _simulation(root: _Table) -> SimulationSettings:
    table = root.table("simulation")
    t_start = table.number("t_start", 0.0)
    t_end = table.number("t_end")
    if t_end <= t_start:
        raise ConfigError(f"simulation.t_end must be > simulation.t_start ({_show(t_start)}), got {_show(t_end)}")
    settings = SimulationSettings(
        t_start=t_start,
        t_end=t_end,
        n_samples=table.integer("n_samples", minimum=3),
        integrator=table.choice("integrator", Integrator, Integrator.DOP853),
        rtol=table.number("rtol", 1e-9, check=_positive),
        atol=table.number("atol", 1e-11, check=_positive),
        max_steps=table.integer("max_steps", 500_000, minimum=1),
        min_step=table.number("min_step", 1e-6, check=_positive),
        max_abs_state=table.number("max_abs_state", 1e6, check=_positive),
    )
    table.finish()
    return settings


def _kernel(root: _Table) -> KernelSettings:
    table = root.table("kernel")
    settings = KernelSettings(
        rtol=table.number("rtol", 1e-6, check=_positive),
        atol=table.number("atol", 1e-9, check=_positive),
    )
    table.finish()
    return settings


def _measure(root: _Table) -> MeasureSettings:
    table = root.table("measure")
    settings = MeasureSettings(
        kind=table.choice("kind", FrequencyMeasure, FrequencyMeasure.PAPER),
        transient_fraction=table.number("transient_fraction", 0.1, check=_fraction),
        amplitude_threshold=table.number("amplitude_threshold", 1e-6, check=_non_negative),
        amplitude_window_fraction=table.number("amplitude_window_fraction", 0.1, check=_open_fraction),
        quench_fraction=table.number("quench_fraction", 0.05, check=_fraction),
    )
    table.finish()
    return settings


def _objectives(root: _Table) -> Objectives:
    table = root.table("objectives")
    names = table.strings("costs", ["abs_freq_diff", "length"])
    allowed = [member.value for member in CostKind]
    costs = []
    for i, name in enumerate(names):
        if name not in allowed:
            raise ConfigError(f"objectives.costs[{i}] must be one of {', '.join(map(repr, allowed))}, got {name!r}")
        costs.append(CostKind(name))
    if not costs:
        raise ConfigError("objectives.costs must name at least one cost")
    if len(set(costs)) != len(costs):
        raise ConfigError(f"objectives.costs must not repeat a cost, got {names}")
    objectives = Objectives(costs=tuple(costs), penalty=table.number("penalty", 1000.0, check=_positive))
    table.finish()
    return objectives


def _limits(root: _Table) -> TreeLimits:
    table = root.table("limits")
    limits = TreeLimits(
        max_nodes=table.integer("max_nodes", DEFAULT_MAX_NODES, minimum=1),
        max_height=table.integer("max_height", DEFAULT_MAX_HEIGHT, minimum=0),
        max_bytes=table.integer("max_bytes", DEFAULT_MAX_BYTES, minimum=64),
    )
    table.finish()
    return limits


#: The keys of ``[gp]`` that the core reads: the workers' constant fit. The others are the search's.
CONSTANT_FIT_KEYS = ("constant_optimizer", "initial_constant", "constant_budget", "constant_lower", "constant_upper")


def _constant_fit(gp: _Table) -> ConstantFit:
    """``[gp]``'s constant fit (its other keys are left to the coordinator, unread)."""
    optimizer = gp.choice("constant_optimizer", ConstantOptimizer, ConstantOptimizer.LEASTSQ)
    initial = gp.number("initial_constant", 1.0)
    budget = gp.integer("constant_budget", 20, minimum=1)
    lower = gp.number("constant_lower", -10.0)
    upper = gp.number("constant_upper", 10.0)
    if not lower < upper:
        raise ConfigError(f"gp.constant_upper must be > gp.constant_lower ({lower}), got {upper}")
    return ConstantFit(optimizer=optimizer, initial=initial, budget=budget, lower=lower, upper=upper)


def search_problem(config: ProblemConfig) -> Problem:
    """The problem the GP search evaluates: ``config.problem`` with ``[gp]``'s constant fit.

    ``config.problem`` itself keeps :attr:`ConstantOptimizer.NONE`, so that scoring given
    laws (``crystalbox evaluate``) uses their constants as written.
    """
    return dataclasses.replace(config.problem, constant_fit=config.constant_fit)


def parse_config(data: dict, *, name: str = "problem") -> ProblemConfig:
    """Validate a parsed TOML document (a dict) into a :class:`ProblemConfig`.

    ``[gp]`` is checked only for its constant fit here; ``coordinator.settings.search_config``
    validates the rest of it for a search.

    Raises
    ------
    ConfigError
        Naming the first offending key and its value.
    """
    root = _Table(data, "")
    problem_name = root.string("name", name)
    description = root.string("description", "")
    control = root.table("control")
    network = _network(root, control)
    primitives = _primitives(control, network)
    problem = Problem(
        name=problem_name,
        network=network,
        primitives=primitives,
        simulation=_simulation(root),
        kernel=_kernel(root),
        measure=_measure(root),
        objectives=_objectives(root),
        limits=_limits(root),
    )
    gp = root.table("gp")
    fit = _constant_fit(gp)
    root.finish()
    return ProblemConfig(problem=problem, constant_fit=fit, gp_table=MappingProxyType(dict(gp.data)),
                         description=description)


def load_config(path: str | Path) -> ProblemConfig:
    """Read and validate a TOML problem configuration.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not TOML, or fails validation.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"cannot read {path}: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    try:
        return parse_config(data, name=path.stem)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None
