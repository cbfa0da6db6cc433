"""Scenario parsing, validation and configuration indexing."""

import warnings
from pathlib import Path

import pytest

from recorder import ScenarioError, ScenarioWarning, load_scenario, parse_scenario, shipped_scenarios


BASE = """
name = "t"
grid = '''
#####
#S1H#
#####
'''
[cells.1]
options = ["empty", "wall"]
"""


def test_shipped_rescue_has_32_configurations(rescue):
    """The default scenario has five uncertain cells: 1-4 empty or wall, 5 empty or injury."""
    assert "rescue" in shipped_scenarios()
    assert rescue.n_theta == 32
    assert [opts for _, opts in rescue.cells] == [("empty", "wall")] * 4 + [("empty", "injury")]


def test_theta_index_is_mixed_radix_lowest_label_least_significant(rescue, tiny):
    """θ = Σ option_i · 2^(i-1) for binary cells; mixed radix for a three-option cell."""
    assert rescue.theta_cells(0) == {str(i): "empty" for i in range(1, 5)} | {"5": "empty"}
    assert rescue.theta_cells(1)["1"] == "wall" and rescue.theta_cells(1)["2"] == "empty"
    assert rescue.theta_cells(16) == {"1": "empty", "2": "empty", "3": "empty", "4": "empty", "5": "injury"}
    assert rescue.theta_of_cells({"1": "empty", "2": "wall", "3": "empty", "4": "wall", "5": "injury"}) == 2 + 8 + 16
    # tiny: cell 1 has 3 options (least significant), cell 2 has 2
    assert tiny.n_theta == 6
    assert tiny.theta_digits(5) == (2, 1)
    assert [tiny.theta_index(tiny.theta_digits(t)) for t in range(6)] == list(range(6))


def test_path_and_name_give_the_same_scenario(tmp_path, rescue):
    """--scenario takes a shipped name or a path; the hash ignores comments and formatting."""
    p = tmp_path / "copy.toml"
    p.write_text("# a comment\n" + rescue.source)
    assert load_scenario(p).sha256 == rescue.sha256
    assert load_scenario(str(p)).name == "rescue"


def test_defaults_fill_missing_tables():
    """Only name, grid and the cells are required; the rest takes the documented defaults."""
    s = parse_scenario(BASE)
    assert (s.p_intended, s.p_correct, s.horizon, s.eta, s.gamma) == (0.9, 0.9, 100, 10.0, 0.95)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("#S1H#", "#S1H?"), "grid line 2 '#S1H?': unknown character '?'"),
    (lambda t: t.replace("#S1H#", "#S1H##"), "grid line 2 '#S1H##': has 6 columns"),
    (lambda t: t.replace("#S1H#", "#.1H#"), "grid: has no start cell"),
    (lambda t: t.replace("#S1H#", "#S12#"), "grid cell 2: has no [cells.2] table"),
    (lambda t: t + '[cells.7]\noptions = ["empty", "wall"]\n', "[cells.7]: has no digit '7'"),
    (lambda t: t.replace('["empty", "wall"]', '["empty"]'), "cells.1.options: needs two or more options"),
    (lambda t: t.replace('["empty", "wall"]', '["empty", "lava"]'), "cells.1.options: unknown option 'lava'"),
    (lambda t: t.replace('["empty", "wall"]', '"empty,wall"'), "cells.1.options: must be a list of option names"),
    (lambda t: t + "[dynamics]\np_intended = 1.5\n", "dynamics.p_intended: must lie in [0, 1]"),
    (lambda t: t + "[observation]\np_correct = -0.1\n", "observation.p_correct: must lie in [0, 1]"),
    (lambda t: t + "[episode]\nhorizon = 0\n", "episode.horizon: must be an integer of at least 1"),
    (lambda t: t + "[dynamics]\np_intendd = 0.5\n", "dynamics.p_intendd: unknown key"),
    (lambda t: t.replace("#S1H#", "#S1.#"), "has no injury"),
    (lambda t: t.replace('name = "t"', 'name = "t"\ngrid2 = 1'), "grid2: unknown key"),
    (lambda t: t + "[reward\n", "not valid TOML"),
    (lambda t: t.replace('name = "t"', 'name = "../x"'), "name: '../x' is not a safe file name"),
    (lambda t: t.replace('name = "t"', 'name = "a/b"'), "name: 'a/b' is not a safe file name"),
    (lambda t: t + "[reward]\ninjury = nan\n", "reward.injury: must be a finite number, got nan"),
    (lambda t: t + "[reward]\nstep = inf\n", "reward.step: must be a finite number, got inf"),
    (lambda t: t + "[human]\neta = nan\n", "human.eta: must be a finite number"),
    (lambda t: t + "[human]\neta = inf\n", "human.eta: must be a finite number"),
    (lambda t: t + "[reward]\ngamma = 0.9999\n", "reward.gamma: must lie in [0, 0.999]"),
    (lambda t: t + "[reward]\ngamma = -0.5\n", "reward.gamma: must lie in [0, 0.999]"),
    (lambda t: t + "[episode]\nhorizon = 100000000000\n", "episode.horizon: must lie in [1, 1e+07]"),
])
def test_bad_scenarios_name_the_file_and_field(edit, message):
    """Every malformed scenario fails with a message naming the file and the field or grid line; names that
    would leave --out and non-finite or out-of-range numbers too."""
    with pytest.raises(ScenarioError) as e:
        parse_scenario(edit(BASE), origin="bad.toml")
    assert str(e.value).startswith("bad.toml: ")
    assert message in str(e.value)


def test_missing_scenario_lists_the_shipped_ones():
    """An unknown scenario name says which ones ship."""
    with pytest.raises(ScenarioError, match="rescue"):
        load_scenario("no-such-maze")


def test_tiny_world_tables(tiny):
    """Moves into walls, off the grid or into a θ-wall stay put; observations are normalised."""
    w = tiny.world
    import numpy as np

    assert np.allclose(w.obs_probs.sum(axis=2), 1.0)
    assert np.allclose(w.move_probs.sum(axis=1), 1.0)
    start = w.start
    up, right = 0, 3
    assert (w.next_pos[:, start, up] == start).all()  # off the grid
    cell1 = w.index_of[0, 1]
    wall_theta = [t for t in range(tiny.n_theta) if tiny.theta_cells(t)["1"] == "wall"]
    open_theta = [t for t in range(tiny.n_theta) if tiny.theta_cells(t)["1"] != "wall"]
    assert (w.next_pos[wall_theta, start, right] == start).all()
    assert (w.next_pos[open_theta, start, right] == cell1).all()


def test_too_large_a_scenario_is_refused_before_allocating():
    """9 cells of 3 options: the size estimate and the limit are in the message, nothing is built."""
    grid = "#S123456789H#"
    text = f'name = "big"\ngrid = """\n{grid}\n"""\n' + "".join(
        f'[cells.{i}]\noptions = ["empty", "wall", "injury"]\n' for i in range(1, 10))
    with pytest.raises(ScenarioError, match=r"big\.toml: cells: 19683 configurations .* GiB .* limit of 4 GiB"):
        parse_scenario(text, origin="big.toml")


def test_non_utf8_scenario_file_is_a_clear_error(tmp_path):
    """A Latin-1 comment or a binary file fails with the file name and the offending byte."""
    p = tmp_path / "latin1.toml"
    p.write_bytes(("# caf\xe9\n" + BASE).encode("latin-1"))
    with pytest.raises(ScenarioError, match=r"latin1\.toml: not UTF-8 text \(byte 0xe9 at offset 5\)"):
        load_scenario(p)


def test_scenario_file_with_a_byte_order_mark_loads(tmp_path):
    """A file saved by Notepad starts with a UTF-8 byte-order mark: it loads as the same scenario (its hash
    too), not as "not valid TOML at line 1, column 1"."""
    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_text(BASE, encoding="utf-8")
    marked.write_bytes(BASE.encode("utf-8-sig"))
    assert load_scenario(marked).sha256 == load_scenario(plain).sha256


def test_unreachable_injury_warns_naming_the_cell():
    """A configuration that walls the injury off from the start gives a warning naming the cell."""
    from recorder import ScenarioWarning

    with pytest.warns(ScenarioWarning, match=r"injury at row 2, column 4 cannot be reached under 1 of 2"):
        parse_scenario(BASE, origin="w.toml")


BENCHMARK_SCENARIOS = sorted((Path(__file__).parents[1] / "benchmarks" / "scenarios").glob("*.toml"))
# the sizes their comments state, and the one that walls injuries off on purpose
SIZES = {"atrium": 36, "cellar": 24, "corridor": 6, "docks": 48, "fork": 24, "hundred": 128, "lanes": 48, "loops": 24, "nine": 512, "ward": 12, "wide": 64, "yard": 24}


@pytest.mark.parametrize("path", BENCHMARK_SCENARIOS, ids=lambda p: p.stem)
def test_benchmark_scenarios_parse_as_described(path):
    """Every scenario of benchmarks/scenarios/ parses, has the configurations its comment states, and only
    `wide` warns (its comment says which of its layouts wall an injury off)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scenario = load_scenario(path)
    assert scenario.name == path.stem
    assert scenario.n_theta == SIZES[path.stem]
    assert f"{scenario.n_theta} configurations" in path.read_text()
    warned = [w for w in caught if issubclass(w.category, ScenarioWarning)]
    assert bool(warned) == (path.stem == "wide"), [str(w.message) for w in warned]


def test_benchmark_scenarios_are_all_listed():
    assert {p.stem for p in BENCHMARK_SCENARIOS} == set(SIZES)


def test_a_maze_without_uncertain_cells_simulates_but_is_refused_for_inference(tmp_path, capsys):
    """A grid with no uncertain cell has one configuration: it simulates and records (the simulator's own
    tests use such mazes), while infer, demo and train refuse it naming the file, before they write anything."""
    from inference import ExactMethod, OnlineFilter
    from percept.cli import main

    path = tmp_path / "plain.toml"
    path.write_text('name = "plain"\ngrid = "S.H"\n')
    assert load_scenario(path).n_theta == 1
    assert main(["record", "--scenario", str(path), "--episodes", "1", "--out", str(tmp_path / "rec")]) == 0
    capsys.readouterr()
    for argv in (["infer", str(tmp_path / "rec"), "--out", str(tmp_path / "r.parquet")],
                 ["demo", "--scenario", str(path), "--out", str(tmp_path / "demo")],
                 ["train", "--scenario", str(path), "--out", str(tmp_path / "bank")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "has no uncertain cell" in err and "plain" in err, argv
    assert not any((tmp_path / name).exists() for name in ("r.parquet", "demo", "bank"))
    with pytest.raises(ScenarioError, match="has no uncertain cell"):
        OnlineFilter(ExactMethod(load_scenario(path))).update((0, 0))
