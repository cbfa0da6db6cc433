"""Fuzz suite: every command on malformed scenarios, recordings, banks and flags.

For each case the command must exit with status 2 and one error line that names the file and the
field (or the flag), with no traceback, nothing written outside its output path, no input changed,
within ``TIME_LIMIT_S``. Properties are checked with hypothesis (bounded, derandomized, so CI sees the
same cases every run) and on a small fixed corpus of malformed files that the tests generate; a few
corpus cases also run as real processes, where a traceback would show in stderr.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from percept.cli import main
from recorder import RecordingError, ScenarioError, make_agent, parse_scenario, read, record, topics
from recorder.scenario import NAME_PATTERN

from conftest import TINY

TIME_LIMIT_S = 30
FUZZ = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
FLIPS = settings(FUZZ, max_examples=200)
CUTS = settings(FUZZ, max_examples=100)
ROOT = Path(__file__).resolve().parents[1]


class _TimeLimit(BaseException):
    """Raised by the alarm when a command runs past the time limit (a BaseException: no command
    may swallow it)."""


def _alarm(signum, frame):
    raise _TimeLimit


def _snapshot(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root`` (folders as 'dir')."""
    out = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@dataclass
class Sandbox:
    """A folder holding a case's inputs; ``out`` is the only place the command may write."""

    root: Path

    @property
    def out(self) -> Path:
        return self.root / "out"


def refused(capsys, monkeypatch, box: Sandbox, args: list[str], *names: str) -> str:
    """Run ``percept ARGS`` in-process in ``box``; assert it is refused as the suite demands, the
    error line naming each of ``names``. Returns the error line."""
    monkeypatch.chdir(box.root)
    capsys.readouterr()
    before = _snapshot(box.root)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, TIME_LIMIT_S)
    try:
        try:
            rc = main([str(a) for a in args])
        except SystemExit as e:  # argparse: a flag of the wrong type
            rc = e.code
    except _TimeLimit:
        pytest.fail(f"percept {' '.join(map(str, args))} ran past {TIME_LIMIT_S} s")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    err = capsys.readouterr().err
    after = _snapshot(box.root)
    assert rc == 2, f"exit {rc} for {args}: {err}"
    assert "Traceback" not in err
    assert not any(line.startswith("usage:") for line in err.splitlines()), err  # flag errors are one line too
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1, err
    for name in names:
        assert str(name) in errors[0], (name, errors[0])
    changed = {p for p in before.keys() | after.keys() if before.get(p) != after.get(p)}
    assert all(p == "out" or p.startswith("out" + os.sep) for p in changed), changed
    return errors[0]


@pytest.fixture
def box(tmp_path_factory) -> Sandbox:
    return Sandbox(tmp_path_factory.mktemp("box"))


def _fresh(tmp_path_factory) -> Sandbox:
    """A new sandbox per hypothesis example (function fixtures are shared across examples)."""
    return Sandbox(tmp_path_factory.mktemp("case"))


# --- scenarios ---------------------------------------------------------------------------------

NUMBERS = {"dynamics.p_intended": "p_intended = 0.8", "observation.p_correct": "p_correct = 0.7",
           "reward.injury": "injury = 5.0", "reward.step": "step = -0.2", "reward.exit": "exit = 3.0",
           "reward.gamma": "gamma = 0.9", "episode.horizon": "horizon = 12", "human.eta": "eta = 2.0"}
BAD_VALUES = ["nan", "inf", "-inf", "-1", "1e300", "-1e300", '"abc"', "true", "[]", "100000000000", "1.5e7"]
SCENARIO_COMMANDS = [["record", "--episodes", "1", "--theta", "0"], ["train"], ["demo"], ["play"]]


def _scenario_case(capsys, monkeypatch, tmp_path_factory, text: str | bytes, command: list[str], *names: str):
    box = _fresh(tmp_path_factory)
    path = box.root / "scenario.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return refused(capsys, monkeypatch, box, [command[0], "--scenario", path, "--out", box.out, *command[1:]],
                   path, *names)


@FUZZ
@given(field=st.sampled_from(sorted(NUMBERS)), value=st.sampled_from(BAD_VALUES),
       command=st.sampled_from(SCENARIO_COMMANDS))
def test_scenario_numbers(capsys, monkeypatch, tmp_path_factory, field, value, command):
    """A non-finite, out-of-range or non-number value of any scenario number is refused, naming it."""
    key = field.split(".")[1]
    text = TINY.replace(NUMBERS[field], f"{key} = {value}")
    try:
        parse_scenario(text)
    except ScenarioError:
        pass
    else:
        assume(False)  # the value happens to be valid for this field
    _scenario_case(capsys, monkeypatch, tmp_path_factory, text, command, field)


@FUZZ
@given(name=st.text(st.characters(codec="utf-8", exclude_characters='"\\\n\r'), min_size=0, max_size=80),
       command=st.sampled_from(SCENARIO_COMMANDS))
def test_scenario_names(capsys, monkeypatch, tmp_path_factory, name, command):
    """A name that is not a safe file name (path separators, '..', spaces, control characters) is refused."""
    assume(not NAME_PATTERN.fullmatch(name))
    assume(all(ord(c) >= 0x20 and c != "\x7f" for c in name))
    text = TINY.replace('name = "tiny"', f"name = {json.dumps(name, ensure_ascii=False)}")
    _scenario_case(capsys, monkeypatch, tmp_path_factory, text, command, "name")


@FUZZ
@given(data=st.binary(min_size=0, max_size=300), command=st.sampled_from(SCENARIO_COMMANDS))
def test_scenario_bytes(capsys, monkeypatch, tmp_path_factory, data, command):
    """Arbitrary bytes (binary, Latin-1, truncated TOML) as a scenario file: an error naming the file."""
    _scenario_case(capsys, monkeypatch, tmp_path_factory, data, command)


@FUZZ
@given(prefix=st.integers(0, len(TINY)), junk=st.sampled_from(["\xe9", "\x00", "?", "9", "S", "[cells.7]", "'''"]))
def test_scenario_edits(capsys, monkeypatch, tmp_path_factory, prefix, junk):
    """A scenario cut short or with a stray character: refused with the file named, or recorded normally."""
    text = TINY[:prefix] + junk + TINY[prefix:]
    try:
        parse_scenario(text)
    except ScenarioError:
        pass
    else:
        assume(False)
    encoded = text.encode("latin-1") if junk == "\xe9" else text.encode()
    _scenario_case(capsys, monkeypatch, tmp_path_factory, encoded, SCENARIO_COMMANDS[0])


def test_too_large_scenario_and_horizon_are_refused_quickly(capsys, monkeypatch, box):
    """19,683 configurations, a horizon of 10^11, or training replay of 10^6-step episodes: refused with
    the estimate or the limit, in well under a second."""
    grid = "#S123456789H#"
    big = f'name = "big"\ngrid = """\n{grid}\n"""\n' + "".join(
        f'[cells.{i}]\noptions = ["empty", "wall", "injury"]\n' for i in range(1, 10))
    (box.root / "big.toml").write_text(big)
    t = time.perf_counter()
    line = refused(capsys, monkeypatch, box, ["record", "--scenario", box.root / "big.toml", "--out", box.out], "GiB", "limit")
    assert time.perf_counter() - t < 2, line
    (box.root / "long.toml").write_text(TINY.replace("horizon = 12", "horizon = 100000000000"))
    refused(capsys, monkeypatch, box, ["record", "--scenario", box.root / "long.toml", "--out", box.out], "episode.horizon")
    (box.root / "train.toml").write_text(TINY.replace("horizon = 12", "horizon = 1000000"))
    refused(capsys, monkeypatch, box, ["train", "--scenario", box.root / "train.toml", "--out", box.out], "GiB", "limit")


# --- recordings --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_scenario():
    return parse_scenario(TINY, origin="tiny.toml")


@pytest.fixture(scope="module")
def good(tmp_path_factory, tiny_scenario) -> Path:
    """One tiny planner episode, θ=1."""
    out = tmp_path_factory.mktemp("good")
    return record(tiny_scenario, make_agent("planner", tiny_scenario), [1], 1, 3, out, {"fuzz": True})[0]


def _craft(path: Path, scenario, observations, *, actions=None, states=None, meta=None, attachment=None,
           extra=(), drop_meta=False):
    """A recording written message by message, for malformed content the writer would never produce."""
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile=topics.PROFILE, library="fuzz")
        ch = {}
        for topic, schema in topics.SCHEMAS.items():
            sid = w.register_schema(schema["title"], SchemaEncoding.JSONSchema, orjson.dumps(schema))
            ch[topic] = w.register_channel(topic, MessageEncoding.JSON, sid)
        if not drop_meta:
            m = {"scenario": scenario.name, "scenario_sha256": scenario.sha256, "agent": "fuzz", "eta": "2.0",
                 "seed": "0", "horizon": "12", "created_at": "now", "percept_version": "0"} | (meta or {})
            w.add_metadata(topics.SESSION_METADATA, m)
        if attachment is not False:
            w.add_attachment(0, 0, topics.SCENARIO_ATTACHMENT, "application/toml",
                             scenario.source.encode() if attachment is None else attachment)
        for k, obs in enumerate(observations):
            if actions is not None and k > 0:
                w.add_message(ch[topics.ACTION], k, orjson.dumps(actions[k - 1]), k)
            if states is not None:
                w.add_message(ch[topics.GT_STATE], k, orjson.dumps(states[k]), k)
            w.add_message(ch[topics.OBSERVATION], k, obs if isinstance(obs, bytes) else orjson.dumps(obs), k)
        for topic, message in extra:
            w.add_message(ch[topic], 99, orjson.dumps(message), 99)
        w.finish()
    return path


def _corpus(box: Sandbox, good: Path, scenario) -> dict[str, tuple[Path, tuple[str, ...]]]:
    """{case: (file, names the error must mention)} of malformed recordings, written into ``box``."""
    ep = read(good)
    obs = [{"step": k, "row": int(r), "col": int(c)} for k, (r, c) in enumerate(ep.observations)]
    acts = [{"step": k, "action": int(a), "name": "up"} for k, a in enumerate(ep.actions)]
    wall = tuple(int(v) for v in np.argwhere(scenario.world.index_of < 0)[0])
    d = box.root
    cases = {}

    def case(name, *names, **kw):
        path = _craft(d / f"{name}.mcap", scenario, kw.pop("observations", obs), **kw)
        cases[name] = (path, names)

    case("off_grid", "/observation", "step 1", observations=[obs[0], {"step": 1, "row": -4, "col": 0}, *obs[2:]])
    case("in_wall", "/observation", "step 1", "wall",
         observations=[obs[0], {"step": 1, "row": wall[0], "col": wall[1]}, *obs[2:]])
    case("teleport", "/observation", "step 1", observations=[{"step": 0, "row": 0, "col": 0},
                                                           {"step": 1, "row": 2, "col": 2}, *obs[2:]])
    case("step_gap", "/observation", "step 1", observations=[obs[0], *obs[2:]])
    case("not_json", "/observation", "not JSON", observations=[obs[0], b"{\"step\": 1,"])
    case("not_object", "/observation", "not a JSON object", observations=[obs[0], b"[1, 2]"])
    case("string_field", "/observation", "integers", observations=[obs[0], {"step": 1, "row": "0", "col": 0}])
    case("no_observation", "/observation", observations=[])
    case("action_range", "/action", "0..3", actions=[{**a, "action": 7} for a in acts])
    case("state_missing_field", "/ground_truth/state", "'row'", extra=[(topics.GT_THETA, {"theta": 1, "cells": {}})],
         states=[{"step": k, "col": 0, "rescued": [], "reward": 0.0} for k in range(len(obs))])
    case("theta_out_of_range", "/ground_truth/theta", extra=[(topics.GT_THETA, {"theta": 99, "cells": {}})])
    case("bad_end_reason", "/episode_end.reason", extra=[(topics.EPISODE_END, {"step": 0, "reason": "exploded"})])
    case("wrong_sha", "scenario_sha256", meta={"scenario_sha256": "0" * 64})
    case("eta_not_number", "eta", meta={"eta": "fast"})
    case("attachment_latin1", "scenario.toml", "UTF-8", attachment="# caf\xe9\n".encode("latin-1"))
    case("attachment_other", "scenario_sha256", "another scenario", attachment=TINY.replace("p_correct = 0.7", "p_correct = 0.6").encode())
    case("attachment_bad", "scenario.toml", "grid", attachment=TINY.replace("S1.", "S1?").encode())
    case("no_attachment", "scenario.toml", attachment=False)
    case("no_metadata", "percept.session", drop_meta=True)
    cut_at = good.read_bytes().index(b"application/toml") + 40  # inside the attachment
    (d / "cut_in_attachment.mcap").write_bytes(good.read_bytes()[:cut_at])
    cases["cut_in_attachment"] = (d / "cut_in_attachment.mcap", ("cut off", "scenario.toml"))
    (d / "empty.mcap").write_bytes(b"")
    cases["empty"] = (d / "empty.mcap", ("not an MCAP file",))
    (d / "magic_only.mcap").write_bytes(good.read_bytes()[:8])
    cases["magic_only"] = (d / "magic_only.mcap", ("cut off at byte 8",))
    (d / "folder.mcap").mkdir()
    cases["folder"] = (d / "folder.mcap", ("folder.mcap",))
    return cases


CASES = ["off_grid", "in_wall", "teleport", "step_gap", "not_json", "not_object", "string_field", "no_observation",
         "action_range", "state_missing_field", "theta_out_of_range", "bad_end_reason", "wrong_sha", "eta_not_number",
         "attachment_latin1", "attachment_other", "attachment_bad", "no_attachment", "no_metadata",
         "cut_in_attachment", "empty", "magic_only", "folder"]
RECORDING_COMMANDS = {
    "inspect": lambda f, box: ["inspect", f],
    "infer": lambda f, box: ["infer", f, "--out", box.out / "r.parquet"],
    "infer-strict": lambda f, box: ["infer", f, "--out", box.out / "r.parquet", "--strict", "--rrd", box.out / "r.rrd"],
    "view": lambda f, box: ["view", f, "--rrd", box.out / "v.rrd"],
}


@pytest.mark.parametrize("command", sorted(RECORDING_COMMANDS))
def test_malformed_recordings(capsys, monkeypatch, box, good, tiny_scenario, command):
    """Every file of the corpus is refused by every reading command, naming the file and the field."""
    cases = _corpus(box, good, tiny_scenario)
    assert sorted(cases) == sorted(CASES)
    for name in CASES:
        path, names = cases[name]
        if name == "eta_not_number" and command in ("inspect", "view"):
            continue  # inspect and view show η as recorded; only a replay needs it as a number
        refused(capsys, monkeypatch, box, RECORDING_COMMANDS[command](path, box), path, *names)


def test_unreadable_files_in_a_folder_are_skipped_by_name(capsys, monkeypatch, box, good, tiny_scenario):
    """`infer DIR` names each unreadable file, goes on with the rest, and counts them; --strict stops."""
    cases = _corpus(box, good, tiny_scenario)
    folder = box.root / "mixed"
    folder.mkdir()
    for name in ("empty", "no_observation", "teleport"):
        cases[name][0].rename(folder / cases[name][0].name)
    (folder / "good.mcap").write_bytes(good.read_bytes())
    monkeypatch.chdir(box.root)
    capsys.readouterr()
    assert main(["infer", str(folder), "--out", str(box.out / "r.parquet")]) == 0
    captured = capsys.readouterr()
    for name in ("empty", "no_observation", "teleport"):
        assert f"skipped {folder / name}.mcap" in captured.err
    assert "for 1 recordings" in captured.out and "(3 skipped)" in captured.out
    refused(capsys, monkeypatch, box, ["infer", folder, "--out", box.out / "s.parquet", "--strict"], "empty.mcap")


def test_same_named_scenarios_do_not_mix(capsys, monkeypatch, box, good, tiny_scenario):
    """Recordings of two different scenarios both called 'tiny' in one folder are refused, naming both."""
    other = parse_scenario(TINY.replace("p_correct = 0.7", "p_correct = 0.6"))
    folder = box.root / "mixed"
    folder.mkdir()
    (folder / "a.mcap").write_bytes(good.read_bytes())
    record(other, make_agent("planner", other), [0], 1, 3, folder, {})
    refused(capsys, monkeypatch, box, ["infer", folder, "--out", box.out / "r.parquet"], "differs from the scenario",
            "a.mcap")


@FLIPS
@given(where=st.floats(0, 1, exclude_max=True), bit=st.integers(0, 7))
def test_bit_flips_are_detected_or_harmless(capsys, monkeypatch, tmp_path_factory, good, where, bit):
    """A single flipped bit anywhere in a recording: `infer --strict` and `inspect` either refuse it,
    naming the file (a corrupt chunk with its byte offset), or read exactly the original steps."""
    box = _fresh(tmp_path_factory)
    data = bytearray(good.read_bytes())
    position = int(where * len(data))
    data[position] ^= 1 << bit
    path = box.root / "flipped.mcap"
    path.write_bytes(bytes(data))
    original = read(good)
    for args in (["infer", path, "--out", box.out / "r.parquet", "--strict"], ["inspect", path]):
        monkeypatch.chdir(box.root)
        capsys.readouterr()
        rc = main([str(a) for a in args])
        captured = capsys.readouterr()
        err = captured.err
        if rc == 0:
            ep = read(path)  # accepted: the original steps, or (inspect) a prefix with the damage shown
            if ep.damage is None:
                assert np.array_equal(ep.observations, original.observations)
                assert ep.metadata == original.metadata
            else:
                assert args[0] == "inspect" and "file damaged" in captured.out and "byte" in ep.damage
                assert np.array_equal(ep.observations, original.observations[: len(ep.observations)])
        else:
            assert rc == 2 and "Traceback" not in err
            assert str(path) in [line for line in err.splitlines() if ": error: " in line][0]


@CUTS
@given(where=st.floats(0, 1))
def test_truncated_recordings_read_a_prefix_or_say_where_they_are_cut(capsys, monkeypatch, tmp_path_factory, good,
                                                                       where):
    """A recording cut at any byte: infer replays a prefix of the original, or refuses naming the cut."""
    box = _fresh(tmp_path_factory)
    data = good.read_bytes()
    path = box.root / "cut.mcap"
    path.write_bytes(data[: int(where * len(data))])
    monkeypatch.chdir(box.root)
    capsys.readouterr()
    rc = main(["infer", str(path), "--out", str(box.out / "r.parquet")])
    err = capsys.readouterr().err
    if rc == 0:
        ep, original = read(path), read(good)
        assert np.array_equal(ep.observations, original.observations[: len(ep.observations)])
    else:
        line = [line for line in err.splitlines() if ": error: " in line][0]
        assert rc == 2 and str(path) in line and ("cut off" in line or "not an MCAP file" in line), line


# --- banks -------------------------------------------------------------------------------------

def _bank_cases(bank: Path, box: Sandbox):
    """{case: (bank folder, names)}: copies of ``bank`` with one field or tensor broken."""
    import shutil

    import torch
    from safetensors.torch import load_file, save_file

    cases = {}

    def copy(name):
        folder = box.root / name
        shutil.copytree(bank, folder)
        return folder

    def meta_case(name, edit, *names):
        folder = copy(name)
        meta = json.loads((folder / "bank.json").read_text())
        edit(meta)
        (folder / "bank.json").write_text(json.dumps(meta))
        cases[name] = (folder, (folder / "bank.json", *names))

    meta_case("xi_null", lambda m: m.update(xi=None), "'xi'")
    meta_case("eta_string", lambda m: m.update(eta="abc"), "'eta'")
    meta_case("eta_nan", lambda m: m.update(eta=float("nan")), "'eta'")
    meta_case("eta_negative", lambda m: m.update(eta=-10), "'eta'")
    meta_case("format_string", lambda m: m.update(format="1"), "'format'")
    meta_case("hidden_string", lambda m: m["architecture"].update(hidden="x"), "architecture")
    meta_case("seed_negative", lambda m: m.update(seed=-1), "'seed'")
    meta_case("likelihood_unknown", lambda m: m.update(likelihood="magic"), "'likelihood'")
    meta_case("sha_not_hex", lambda m: m.update(weights_sha256="zz"), "'weights_sha256'")
    meta_case("thetas_other", lambda m: m.update(thetas=m["thetas"][::-1]), "'thetas'")
    meta_case("missing_field", lambda m: m.pop("metrics"), "'metrics'")
    folder = copy("not_json")
    (folder / "bank.json").write_bytes(b"\xff\xfe{")
    cases["not_json"] = (folder, (folder / "bank.json", "not valid JSON"))

    def tensor_case(name, edit, *names):
        folder = copy(name)
        weights = folder / "weights.safetensors"
        tensors = load_file(str(weights))
        edit(tensors)
        save_file(tensors, str(weights))
        meta = json.loads((folder / "bank.json").read_text())
        meta["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()  # a matching hash: only the check helps
        (folder / "bank.json").write_text(json.dumps(meta))
        cases[name] = (folder, (weights, *names))

    first = sorted(load_file(str(bank / "weights.safetensors")))[0]

    def nan(t):
        t[first] = t[first].clone()
        t[first].view(-1)[0] = float("nan")

    tensor_case("extra_tensor", lambda t: t.update({"drqn.extra": torch.zeros(3)}), "'drqn.extra'")
    tensor_case("nan_weights", nan, repr(first), "non-finite")
    tensor_case("float64", lambda t: t.update({first: t[first].double()}), repr(first), "dtype")
    tensor_case("missing_tensor", lambda t: t.pop(first), repr(first), "missing")
    tensor_case("wrong_shape", lambda t: t.update({first: t[first].reshape(-1)[:-1].clone()}), repr(first), "shape")
    folder = copy("truncated")
    w = folder / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    cases["truncated"] = (folder, (w, "sha256"))
    return cases


def test_malformed_banks(capsys, monkeypatch, box, tiny_bank, tmp_path_factory, tiny_scenario):
    """Every broken bank is refused by `infer --method learned`, naming the bank file and the field or tensor."""
    rec = record(tiny_scenario, make_agent("planner", tiny_scenario), [2], 1, 4, box.root / "rec", {})[0]
    cases = _bank_cases(Path(tiny_bank), box)
    assert len(cases) == 18
    for name, (folder, names) in cases.items():
        refused(capsys, monkeypatch, box, ["infer", rec, "--method", "learned", "--bank", folder,
                                           "--out", box.out / "r.parquet"], *names)


# --- flags -------------------------------------------------------------------------------------

def _flag_cases(box: Sandbox, good: Path) -> list[tuple[list, tuple[str, ...]]]:
    rec = box.root / "rec.mcap"
    rec.write_bytes(good.read_bytes())
    rec_bin = box.root / "rec.bin"  # a recording under any name is read when named on the command line
    rec_bin.write_bytes(good.read_bytes())
    notes = box.root / "notes.parquet"
    notes.write_text("not parquet")
    prior = box.root / "prior.json"
    prior.write_text("[1, 2,")
    o = box.out
    existing = box.root / "existing"
    return [
        (["record", "--seed", "-1", "--out", o], ("--seed",)),
        (["record", "--eta", "nan", "--out", o], ("--eta",)),
        (["record", "--eta", "inf", "--out", o], ("--eta",)),
        (["record", "--eta", "-5", "--out", o], ("--eta",)),
        (["record", "--episodes", "0", "--out", o], ("--episodes",)),
        (["record", "--out", "/proc/percept-x"], ("--out", "/proc/percept-x")),
        (["record", "--out", rec], ("--out", rec, "not a folder")),
        (["infer", rec, "--eta", "nan", "--out", o / "r.parquet"], ("--eta",)),
        (["infer", rec, "--eta", "-5", "--out", o / "r.parquet"], ("--eta",)),
        (["demo", "--seed", "-1", "--out", o / "demo"], ("--seed",)),
        (["infer", rec, "--address", "auto", "--out", o / "r.parquet"], ("--address", "--executor ray")),
        (["record", "--executor", "dask", "--out", o], ("--executor",)),
        (["infer", rec, "--prior", "0,0,0,0,0,0", "--out", o / "r.parquet"], ("--prior",)),
        (["infer", rec, "--prior", "nan,1,1,1,1,1", "--out", o / "r.parquet"], ("--prior",)),
        (["infer", rec, "--prior", "abc", "--out", o / "r.parquet"], ("--prior",)),
        (["infer", rec, "--prior", prior, "--out", o / "r.parquet"], ("--prior", prior)),
        (["infer", rec, "--prior", "1,1", "--out", o / "r.parquet"], ("--prior", "6 configurations")),
        (["infer", rec, "--out", rec], ("--out", rec, "read as a recording")),
        (["infer", rec_bin, "--out", rec_bin], ("--out", rec_bin, "one of the inputs")),
        (["infer", rec, "--out", box.root / "r.parquet", "--rrd", box.root / "r.parquet"], ("--rrd", "one of the inputs")),
        (["infer", rec, "--out", "/proc/percept-x/r.parquet"], ("--out", "/proc/percept-x")),
        (["infer", rec, "--out", o / "r.parquet", "--rrd", "/proc/percept-x.rrd"], ("--rrd", "/proc/percept-x.rrd")),
        (["infer", rec, "--out", o / "r.parquet", "--rrd", rec], ("--rrd", "one of the inputs")),
        (["infer", box.root / "nothing-here", "--out", o / "r.parquet"], ("nothing-here", "no such file")),
        (["view", rec, "--rrd", rec], ("--rrd", "one of the inputs")),
        (["inspect", box.root / "missing.mcap"], ("missing.mcap", "no such file")),
        (["report", notes, "--out", o], (notes, "not a parquet file")),
        (["report", rec, "--out", o], (rec, "not a parquet file")),
        (["report", box.root / "none.parquet", "--out", o], ("none.parquet",)),
        (["train", "--out", "/proc/percept-x"], ("--out",)),
        (["train", "--seed", "-3", "--out", o], ("--seed",)),
        (["experiment", "paper", "--out", "/proc/percept-x"], ("--out",)),
        (["experiment", "paper", "--seed", "-1", "--out", o], ("--seed",)),
        (["demo", "--out", "/proc/percept-x"], ("--out",)),
        (["demo", "--seed", "-1", "--out", o], ("--seed",)),
        (["play", "--seed", "-1", "--out", o], ("--seed",)),
        (["record", "--seed", "x", "--out", o], ("--seed",)),
        (["record", "--theta", "0", "--episodes", "1", "--out", existing], ("already exists", "--overwrite")),
    ]


def test_malformed_flags(capsys, monkeypatch, box, good):
    """Every bad flag value or unwritable output is a one-line error naming the flag, before any work."""
    cases = _flag_cases(box, good)
    monkeypatch.chdir(box.root)
    assert main(["record", "--theta", "0", "--episodes", "1", "--out", str(box.root / "existing")]) == 0
    for args, names in cases:
        refused(capsys, monkeypatch, box, args, *names)
    # --overwrite replaces, and says nothing is left behind
    assert main(["record", "--theta", "0", "--episodes", "1", "--out", str(box.root / "existing"), "--overwrite"]) == 0
    assert not list((box.root / "existing").glob(".*"))


def test_commands_as_processes_show_no_traceback(box, good, tiny_scenario, tmp_path):
    """A few corpus cases through `python -m percept`: exit 2, one error line, no traceback, in time."""
    cases = _corpus(box, good, tiny_scenario)
    (box.root / "bad.toml").write_bytes("name = \"x\"\n# caf\xe9\n".encode("latin-1"))
    runs = [
        (["infer", cases["state_missing_field"][0], "--out", box.out / "r.parquet"], "'row'"),
        (["inspect", cases["teleport"][0]], "step 1"),
        (["record", "--scenario", box.root / "bad.toml", "--out", box.out], "not UTF-8"),
        (["record", "--seed", "-1", "--out", box.out], "--seed"),
        (["infer", cases["off_grid"][0], "--out", "/proc/percept-x/r.parquet"], "--out"),
    ]
    for args, name in runs:
        t = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "percept", *map(str, args)], capture_output=True, text=True,
                              timeout=TIME_LIMIT_S, cwd=box.root, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert time.monotonic() - t < TIME_LIMIT_S
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        errors = [line for line in proc.stderr.splitlines() if ": error: " in line]
        assert len(errors) == 1 and name in errors[0], proc.stderr
    assert not box.out.exists()


def _chunk_offsets(data: bytes) -> list[int]:
    """Byte offsets of the chunk records (opcode 0x06) of an MCAP file's data section."""
    pos, chunks = 8, []
    while data[pos] != 0x0F:  # data end
        if data[pos] == 0x06:
            chunks.append(pos)
        pos += 9 + int.from_bytes(data[pos + 1: pos + 9], "little")
    return chunks


def test_a_chunk_whose_opcode_is_flipped_is_not_skipped_silently(good):
    """A flipped bit that turns a chunk's opcode into a message index's (0x06 -> 0x07) hides its messages
    from a walk of the data section; the summary's message count exposes it, and the read is refused
    naming the file (found by test_bit_flips_are_detected_or_harmless on one recording's layout)."""
    data = bytearray(good.read_bytes())
    chunks = _chunk_offsets(data)
    assert len(chunks) >= 2
    data[chunks[-1]] ^= 1  # the last chunk: the steps before it read back, but the file is not whole
    flipped = good.parent / "opcode_flipped.mcap"
    flipped.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"opcode_flipped\.mcap: file is corrupt: its summary counts \d+ messages"):
        read(flipped)
    assert read(good).n_steps > 0  # the original still reads


def test_a_chunk_whose_opcode_reads_as_the_footer_is_damage(good):
    """A flipped bit that turns a chunk's opcode into the footer's (0x06 -> 0x02) ended the walk of the
    data section there, before the summary and its message count, and the steps after it were dropped
    silently. A footer anywhere but at the file's end is now damage at that byte: the steps before it
    read back, marked damaged, and `infer --strict` refuses the file."""
    data = bytearray(good.read_bytes())
    chunks = _chunk_offsets(data)
    data[chunks[-1]] ^= 0x04  # the last chunk: the steps before it read back
    flipped = good.parent / "footer_flipped.mcap"
    flipped.write_bytes(bytes(data))
    ep, original = read(flipped), read(good)
    assert ep.damage is not None and f"byte {chunks[-1]} has the footer's opcode" in ep.damage
    assert 0 < ep.n_steps < original.n_steps
    assert np.array_equal(ep.observations, original.observations[: len(ep.observations)])
    assert main(["infer", str(flipped), "--out", str(good.parent / "r.parquet"), "--strict"]) == 2


@pytest.mark.parametrize("where", ["name", "length"])
def test_a_session_record_that_lost_its_crc_key_is_refused(good, where):
    """A flipped bit in the session_crc32 key's name (or its length) renamed the key, so the reader found
    no CRC to check and took the changed metadata (13 of a tiny recording's bytes, bit 0). The CRC is
    written first: a record without it whose first key is one flipped bit from it is refused, naming the
    file. Records without a CRC otherwise still read (the shipped samples predate it; other writers)."""
    data = bytearray(good.read_bytes())
    key = topics.SESSION_CRC.encode()
    at = data.index(key)
    assert data.count(key) == 1 and int.from_bytes(data[at - 4: at], "little") == len(key)
    data[at + 3 if where == "name" else at - 4] ^= 1  # "session" -> "sesrion"; length 13 -> 12
    flipped = good.parent / f"crc_key_{where}.mcap"
    flipped.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"crc_key_{where}\.mcap: metadata percept\.session .*corrupt"):
        read(flipped)
    sample = sorted(Path(__file__).parents[1].glob("recordings/**/*.mcap"))[0]
    assert topics.SESSION_CRC not in read(sample).metadata and read(sample).n_steps > 0
