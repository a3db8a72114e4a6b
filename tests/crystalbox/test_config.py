"""Problem configuration: the presets match the paper's tables; bad input names its key."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest

from coordinator.settings import load_search_config, search_config
from crystalbox import ConfigError, CostKind, FrequencyMeasure, load_config, parse_config
from crystalbox.config import ConstantOptimizer

from ..conftest import EXAMPLES


def test_sync_preset_is_the_papers_table(sync_config):
    problem, gp = sync_config.problem, search_config(sync_config).gp
    net = problem.network
    assert net.omega == (math.log(4), math.log(4) + 0.04)
    assert net.alpha == (0.1, 0.1) and net.beta == (1.0, 1.0)
    assert (net.c1, net.c2) == (0.0, 0.022)
    assert net.epsilon == ((-1.0, 1.0), (1.0, -1.0))
    assert net.x_initial == (1.0, 1.0) and net.xdot_initial == (0.0, 0.0)
    assert net.actuator == (1.0, 1.0)
    assert problem.simulation.t_start == 0.0
    assert problem.simulation.t_end == pytest.approx(2000 * 2 * math.pi / math.log(4), rel=1e-15)
    assert problem.simulation.n_samples == 40000
    assert problem.primitives.sensors == ("xdot0", "xdot1") and problem.primitives.constants == ("k",)
    assert problem.primitives.functions == ("add", "mul", "neg", "sin", "cos", "exp")
    assert problem.objectives.costs == (CostKind.ABS_FREQ_DIFF, CostKind.LENGTH)
    assert problem.measure.kind is FrequencyMeasure.PAPER
    assert gp.seed == 3464542173339676227
    assert (gp.population, gp.generations, gp.min_height, gp.max_height, gp.tournament_size) == (500, 20, 1, 4, 2)
    assert (gp.crossover_probability, gp.mutation_probability) == (0.5, 0.2)
    assert (gp.crossover_max_height, gp.mutation_max_height) == (20, 20)
    assert gp.constant_optimizer is ConstantOptimizer.LEASTSQ


def test_desync_preset_differs_only_where_the_paper_says(desync_config, sync_config):
    net = desync_config.problem.network
    assert net.omega == (math.log(4), math.log(4) + 0.015)
    assert desync_config.problem.objectives.costs == (CostKind.EXP_NEG_ABS_FREQ_DIFF, CostKind.LENGTH)
    assert search_config(desync_config).gp.seed == 2590675513212712687
    assert desync_config.problem.simulation == sync_config.problem.simulation
    assert net.epsilon == sync_config.problem.network.epsilon


def _preset() -> dict:
    with open(EXAMPLES / "sync.toml", "rb") as f:
        return tomllib.load(f)


def _with(path: str, value) -> dict:
    data = copy.deepcopy(_preset())
    *tables, key = path.split(".")
    node = data
    for table in tables:
        node = node.setdefault(table, {})
    if value is _DELETE:
        del node[key]
    else:
        node[key] = value
    return data


_DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("oscillators.omega", [1.0, -1], r"oscillators\.omega\[1\] must be > 0, got -1$"),
        ("oscillators.omega", "fast", r"oscillators\.omega must be a list of numbers, got 'fast'"),
        ("oscillators.alpha", [0.1], r"oscillators\.alpha must have 2 entries"),
        ("oscillators.beta", 0, r"oscillators\.beta must be > 0, got 0"),
        ("oscillators.x_initial", [1.0, True], r"oscillators\.x_initial\[1\] must be a number, got true"),
        ("oscillators.omega_1", 3.0, r"unknown key oscillators\.omega_1 \(did you mean oscillators\.omega\?\)"),
        ("coupling.epsilon", [[1.0, 0.0]], r"coupling\.epsilon must be a 2x2 list of lists"),
        ("coupling.epsilon", [[1.0, 0.0], [0.0, "x"]], r"coupling\.epsilon\[1\]\[1\] must be a number"),
        ("control.sensors", ["xdot0", "xdot7"], r"control\.sensors\[1\]: sensor 'xdot7' refers to oscillator 7"),
        ("control.sensors", ["velocity"], r"control\.sensors\[0\]: sensor 'velocity' is not a state component"),
        ("control.functions", ["add", "no_such_function"], r"control\.functions\[1\] must be one of"),
        ("control.constants", ["xdot0"], r"clashes with a sensor"),
        ("simulation.t_end", -5.0, r"simulation\.t_end must be > simulation\.t_start"),
        ("simulation.n_samples", 2.5, r"simulation\.n_samples must be an integer, got 2\.5"),
        ("simulation.rtol", 0.0, r"simulation\.rtol must be > 0, got 0\.0"),
        ("simulation.t_end", _DELETE, r"simulation\.t_end is required"),
        ("simulation.integrator", "euler", r"simulation\.integrator must be one of 'DOP853', 'RK45', got 'euler'"),
        ("measure.kind", "fft", r"measure\.kind must be one of 'paper', 'robust', got 'fft'"),
        ("measure.transient_fraction", 1.0, r"measure\.transient_fraction must be in \[0, 1\)"),
        ("objectives.costs", ["abs_freq_diff", "energy"], r"objectives\.costs\[1\] must be one of"),
        ("gp.population", 1, r"gp\.population must be >= 2, got 1"),
        ("gp.seed", "42", r"gp\.seed must be an integer, got '42'"),
        ("gp.mutation_probability", 0.6, r"crossover_probability \+ gp\.mutation_probability must be <= 1"),
        ("gp.crossover", "two_point", r"gp\.crossover must be one of 'one_point', got 'two_point'"),
        ("gp.populaton", 10, r"unknown key gp\.populaton \(did you mean gp\.population\?\)"),
        ("limits.max_nodes", 0, r"limits\.max_nodes must be >= 1, got 0"),
        ("extra", {"a": 1}, r"unknown key extra"),
    ],
)
def test_bad_values_name_the_key_and_the_value(path, value, message):
    # [gp] beyond the constant fit is the search's: checked when a search reads the configuration.
    with pytest.raises(ConfigError, match=message):
        search_config(parse_config(_with(path, value)))


def test_the_core_leaves_gp_to_the_search_and_the_search_rejects_a_typo(tmp_path):
    data = _with("gp.populaton", 10)
    config = parse_config(data)  # crystalbox evaluate / analyze: [gp] is not theirs
    assert config.gp_table["populaton"] == 10 and config.constant_fit.optimizer is ConstantOptimizer.LEASTSQ
    typo = tmp_path / "typo.toml"
    typo.write_text((EXAMPLES / "sync.toml").read_text().replace("population = 500", "populaton = 500"))
    with pytest.raises(ConfigError, match=r"typo\.toml: unknown key gp\.populaton \(did you mean gp\.population\?\)"):
        load_search_config(typo)
    with pytest.raises(ConfigError, match=r"gp\.seed is required"):
        search_config(parse_config(_with("gp.seed", _DELETE)))


def test_scalar_parameters_apply_to_every_oscillator_and_defaults_fill_in():
    data = {
        "oscillators": {"omega": [1.0, 2.0, 3.0], "alpha": 0.2, "beta": [1.0, 2.0, 3.0],
                        "x_initial": [1.0, 0.0, 0.0], "xdot_initial": [0.0, 0.0, 0.0]},
        "simulation": {"t_end": 10.0, "n_samples": 100},
        "gp": {"seed": 1},
    }
    config = parse_config(data)
    net = config.problem.network
    assert net.alpha == (0.2, 0.2, 0.2)
    assert net.kappa == ((0.0,) * 3,) * 3 and net.actuator == (1.0, 1.0, 1.0)
    assert config.problem.primitives.sensors == ("xdot0", "xdot1", "xdot2")
    assert config.problem.simulation.rtol == 1e-9 and config.problem.simulation.atol == 1e-11


def test_load_config_reports_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[oscillators\nomega = 1")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_config(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text((EXAMPLES / "sync.toml").read_text().replace("n_samples = 40000", "n_samples = -4"))
    with pytest.raises(ConfigError, match=r"wrong\.toml: simulation\.n_samples must be >= 3, got -4"):
        load_config(wrong)
