"""Model banks: the trained DRQN and predictor ensembles of one scenario, as a folder.

A bank folder holds ``weights.safetensors`` (every tensor of the three ensembles, prefixed ``drqn.``,
``predictor.`` and ``blind.``: the behaviour model, the prediction model trained on π_θ, and the
behaviour-blind prediction model of the ``trajectory`` baseline) and ``bank.json`` (scenario name and sha256, θ order, η, ξ, default likelihood,
architecture, the resolved training config, seed, package version, final metrics, and the sha256 of
the weights file). Loading checks all of it and fails with a :class:`BankError` that names the file
and the field; nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from recorder import Scenario
from recorder._version import __version__
from recorder.storage import is_file, join, location, read_bytes

from .models import DRQN, Predictor

WEIGHTS_FILE = "weights.safetensors"
META_FILE = "bank.json"
BANK_FORMAT = 2  # 2: the behaviour-blind predictor (``blind.``) joined the bank
LIKELIHOODS = ("categorical", "paper")
_REQUIRED = ("format", "scenario_name", "scenario_sha256", "thetas", "eta", "xi", "likelihood", "architecture",
             "train_config", "seed", "version", "metrics", "weights_sha256")
_ARCH = ("n_theta", "n_cells", "hidden", "head_hidden", "predictor_hidden")


class BankError(ValueError):
    """A model bank is missing, malformed, corrupted or made for another scenario."""


@dataclass(frozen=True)
class Bank:
    """A loaded model bank: the three ensembles (in eval mode) and the metadata of ``bank.json``.
    ``predictor`` learned from trajectories of π_θ; ``blind`` from the θ-blind ``explorer``'s."""

    path: Path | str  # a str for a URL
    meta: dict[str, Any]
    drqn: DRQN
    predictor: Predictor
    blind: Predictor

    @property
    def eta(self) -> float:
        return float(self.meta["eta"])

    @property
    def xi(self) -> float:
        return float(self.meta["xi"])

    @property
    def likelihood(self) -> str:
        return str(self.meta["likelihood"])


def theta_order(scenario: Scenario) -> list[dict[str, str]]:
    """{label: option} of every configuration, in θ index order."""
    return [scenario.theta_cells(t) for t in range(scenario.n_theta)]


def build_models(architecture: dict[str, int], seed: int = 0,
                 members: Sequence[int] | None = None) -> tuple[DRQN, Predictor, Predictor]:
    """Fresh ensembles of the given architecture (``n_theta``, ``n_cells``, ``hidden`` of the DRQN,
    ``predictor_hidden``, ``head_hidden``): the DRQN, the predictor and the blind predictor; of the
    θ ``members`` only (default: all), each initialised as in the whole bank."""
    a = architecture
    members = range(a["n_theta"]) if members is None else members
    n = len(members)
    return (DRQN(n, a["n_cells"], a["hidden"], a["head_hidden"], seed=seed, members=members,
                 observation_skip=a.get("drqn_observation_skip", False),
                 observation_readout=a.get("drqn_observation_readout", False)),
            Predictor(n, a["n_cells"], a["predictor_hidden"], a["head_hidden"], seed=seed, members=members,
                      observation_skip=a.get("predictor_observation_skip", False)),
            Predictor(n, a["n_cells"], a["predictor_hidden"], a["head_hidden"], seed=seed, members=members, stream=2,
                      observation_skip=a.get("predictor_observation_skip", False)))


def _umask() -> int | None:
    """This process's umask, read without setting it (os.umask would change it for every thread meanwhile);
    None where the system does not show it (no /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return None


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_model_files(folder: Path, weights_name: str, meta_name: str, tensors: dict[str, torch.Tensor],
                      meta: dict[str, Any], weights_metadata: dict[str, str] | None = None) -> Path:
    """Write ``tensors`` as safetensors, then ``meta`` (with the package version and the weights'
    sha256 added) as JSON, last and atomically, so a half-written folder fails to load. The one
    writer of model files: banks and the supervised classifier. Returns the metadata's path."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    weights, part = folder / weights_name, folder / (weights_name + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(part), metadata=weights_metadata)
    mask = _umask()
    if mask is not None:  # safetensors creates its file 0600; the bank's other files follow the umask
        os.chmod(part, 0o666 & ~mask)
    meta = {**meta, "version": __version__, "weights_sha256": file_sha256(part)}
    part.replace(weights)  # a crash before the metadata's rename leaves a sha mismatch, caught on load
    tmp = folder / (meta_name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(folder / meta_name)
    return folder / meta_name


def read_model_files(folder: Path | str, weights_name: str, meta_name: str, scenario: Scenario,
                     required: tuple[str, ...], missing_hint: str) -> tuple[dict[str, Any], dict[str, torch.Tensor], Any, Any]:
    """The one reader of model files: (metadata, tensors, metadata path, weights path) of a folder
    written by :func:`write_model_files`, checked to be JSON with the ``required`` fields, made for
    ``scenario`` (field ``scenario_sha256``), and with intact weights (field ``weights_sha256``);
    a :class:`BankError` naming the file and the field. Nothing is unpickled. ``folder`` may be an
    fsspec URL (:mod:`recorder.storage`); the weights are read once, and the bytes checked are the
    bytes loaded."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    meta_path, weights = join(folder, meta_name), join(folder, weights_name)
    try:
        if not is_file(meta_path):
            raise BankError(f"{meta_path}: not found ({missing_hint})")
        meta = json.loads(read_bytes(meta_path).decode())
    except OSError as e:
        raise BankError(f"{meta_path}: cannot read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BankError(f"{meta_path}: not valid JSON ({e}); the file is truncated or corrupted") from None
    if not isinstance(meta, dict):
        raise BankError(f"{meta_path}: expected a JSON object")
    for key in (*required, "scenario_sha256", "weights_sha256"):
        if key not in meta:
            raise BankError(f"{meta_path}: field {key!r} is missing")
    for key in ("scenario_sha256", "weights_sha256"):
        if not isinstance(meta[key], str) or not re.fullmatch(r"[0-9a-f]{64}", meta[key]):
            raise BankError(f"{meta_path}: field {key!r} is not a sha256 (64 lowercase hex digits)")
    if meta["scenario_sha256"] != scenario.sha256:
        same_name = meta.get("scenario_name") == scenario.name
        raise BankError(f"{meta_path}: field 'scenario_sha256' is {meta['scenario_sha256'][:12]}… (scenario "
                        f"{meta.get('scenario_name')!r}), but the scenario it is asked to serve, {scenario.name!r} "
                        f"from {scenario.origin}, is {scenario.sha256[:12]}…: trained for another scenario"
                        + (" of the same name (the file was edited after training, or another file has that name)" if same_name else "")
                        + "; retrain with `percept train`")
    try:
        data = read_bytes(weights)
    except FileNotFoundError:
        raise BankError(f"{weights}: not found") from None
    except OSError as e:
        raise BankError(f"{weights}: cannot read ({e.strerror or e})") from None
    if hashlib.sha256(data).hexdigest() != meta["weights_sha256"]:
        raise BankError(f"{weights}: sha256 differs from field 'weights_sha256' of {meta_path}: the weights file is "
                        f"truncated or corrupted")
    try:
        tensors = load(data)
    except (SafetensorError, OSError, ValueError) as e:
        raise BankError(f"{weights}: cannot read safetensors ({e})") from None
    return meta, tensors, meta_path, weights


def save_bank(folder: Path, scenario: Scenario, drqn: DRQN, predictor: Predictor, blind: Predictor, *, eta: float,
              xi: float, likelihood: str, architecture: dict[str, int], train_config: dict, seed: int,
              metrics: dict) -> Path:
    """Write a bank folder (weights, then metadata last, so a half-written bank fails to load)."""
    tensors = {f"{prefix}{k}": v for prefix, module in ensembles(drqn, predictor, blind)
               for k, v in module.state_dict().items()}
    meta = {"format": BANK_FORMAT, "scenario_name": scenario.name, "scenario_sha256": scenario.sha256,
            "thetas": theta_order(scenario), "eta": float(eta), "xi": float(xi), "likelihood": likelihood,
            "architecture": architecture, "train_config": train_config, "seed": int(seed), "metrics": metrics}
    write_model_files(folder, WEIGHTS_FILE, META_FILE, tensors, meta, {"scenario_sha256": scenario.sha256})
    return Path(folder)


def ensembles(drqn: DRQN, predictor: Predictor, blind: Predictor) -> tuple[tuple[str, Any], ...]:
    """(tensor-name prefix, module) of each ensemble in the weights file."""
    return (("drqn.", drqn), ("predictor.", predictor), ("blind.", blind))


def shipped_bank(scenario_name: str) -> Path:
    """Folder of the bank shipped for scenario ``scenario_name``; a :class:`BankError` if there is none."""
    ref = resources.files("inference.banks") / scenario_name
    if not (ref / META_FILE).is_file():
        raise BankError(f"no model bank ships for scenario {scenario_name!r}; train one with "
                        f"`percept train --scenario <file> --out <folder>` and pass it with --bank <folder>")
    return Path(str(ref))


def load_bank(folder: Path | str | None, scenario: Scenario, as_trained: bool = False) -> Bank:
    """Load the bank in ``folder`` (a path or an fsspec URL; None: the one shipped for ``scenario``),
    checking that it was trained for exactly ``scenario`` and that its files are intact. A network shared
    by every θ is served as the per-θ ensemble it equals, unless ``as_trained``: then it stays the shared
    network (the same function, rounded as it was in training)."""
    folder = shipped_bank(scenario.name) if folder is None else location(folder)
    meta, tensors, meta_path, weights = read_model_files(folder, WEIGHTS_FILE, META_FILE, scenario, _REQUIRED,
                                                         f"{folder} is not a model bank folder")
    _check_meta(meta, meta_path)
    if meta["format"] != BANK_FORMAT:
        raise BankError(f"{meta_path}: field 'format' is {meta['format']!r}, this percept reads {BANK_FORMAT} "
                        f"(retrain with `percept train`)")
    if meta["thetas"] != theta_order(scenario):
        raise BankError(f"{meta_path}: field 'thetas' does not match the configuration order of {scenario.name!r}")
    if meta["likelihood"] not in LIKELIHOODS:
        raise BankError(f"{meta_path}: field 'likelihood' is {meta['likelihood']!r}, expected one of {LIKELIHOODS}")
    arch = meta["architecture"]
    if arch["n_theta"] != scenario.n_theta or arch["n_cells"] != scenario.world.n_free:
        raise BankError(f"{meta_path}: field 'architecture' has {arch['n_theta']} members over {arch['n_cells']} "
                        f"cells; scenario {scenario.name!r} has {scenario.n_theta} and {scenario.world.n_free}")
    for key in ("drqn_observation_skip", "predictor_observation_skip", "drqn_observation_readout"):
        if key in arch and arch[key] is not True:
            raise BankError(f"{meta_path}: field 'architecture.{key}' is {arch[key]!r}, expected true (absent: none)")
    drqn, predictor, blind = build_models(arch)
    if "drqn_model" in arch or "predictor_model" in arch:  # a network shared by every θ (inference.shared)
        from .shared import build_bank_models, check_architecture

        check_architecture(arch, scenario, meta_path, BankError)
        drqn, predictor, blind = build_bank_models(arch, scenario)
    check_tensors(tensors, weights, dict(ensembles(drqn, predictor, blind)))
    for prefix, module in ensembles(drqn, predictor, blind):  # names, shapes, dtypes, values checked above
        module.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True)
        module.eval()
        module.requires_grad_(False)
    if ("drqn_model" in arch or "predictor_model" in arch) and not as_trained:  # served as the ensembles they equal
        from .shared import as_members

        drqn, predictor, blind = as_members(drqn), as_members(predictor), as_members(blind)
    return Bank(folder, meta, drqn, predictor, blind)


def _number(meta: dict, key: str, meta_path: Path, low: float, high: float) -> None:
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or not low <= value <= high:
        raise BankError(f"{meta_path}: field {key!r} is {value!r}, expected a finite number in [{low:g}, {high:g}]")


def _check_meta(meta: dict, meta_path: Path) -> None:
    """Every ``bank.json`` field has its type and range; a :class:`BankError` naming the field."""
    kinds = {"format": int, "scenario_name": str, "scenario_sha256": str, "thetas": list, "likelihood": str,
             "architecture": dict, "train_config": dict, "seed": int, "version": str, "metrics": dict,
             "weights_sha256": str}
    for key, kind in kinds.items():
        if key in meta and (isinstance(meta[key], bool) or not isinstance(meta[key], kind)):
            raise BankError(f"{meta_path}: field {key!r} is {str(meta[key])[:40]!r}, expected a {kind.__name__}")
    _number(meta, "eta", meta_path, 0.0, 1e4)
    _number(meta, "xi", meta_path, 0.0, 1e6)
    if meta["seed"] < 0:
        raise BankError(f"{meta_path}: field 'seed' is {meta['seed']}, expected a non-negative integer")
    arch = meta["architecture"]
    for key in _ARCH:
        value = arch.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1 << 16:
            raise BankError(f"{meta_path}: field 'architecture.{key}' is {value!r}, expected an integer in [1, 65536]")


def check_tensors(tensors: dict[str, torch.Tensor], weights: Path, modules: dict[str, torch.nn.Module]) -> None:
    """Every tensor of a weights file belongs to one of ``modules`` (keyed by name prefix) with that
    parameter's shape and dtype and only finite values, and every parameter is present; a
    :class:`BankError` naming the file and the tensor."""
    expected = {prefix + name: ref for prefix, module in modules.items() for name, ref in module.state_dict().items()}
    for name, tensor in tensors.items():
        ref = expected.get(name)
        if ref is None:
            raise BankError(f"{weights}: tensor {name!r} is not part of the model ({', '.join(modules)} ensembles)")
        if tensor.dtype != ref.dtype:
            raise BankError(f"{weights}: tensor {name!r} has dtype {tensor.dtype}, the model needs {ref.dtype}")
        if tuple(tensor.shape) != tuple(ref.shape):
            raise BankError(f"{weights}: tensor {name!r} has shape {tuple(tensor.shape)}, the architecture "
                            f"needs {tuple(ref.shape)}")
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise BankError(f"{weights}: tensor {name!r} holds non-finite values (NaN or inf)")
    missing = [name for name in expected if name not in tensors]
    if missing:
        raise BankError(f"{weights}: tensor {missing[0]!r} is missing")


def read_torch_checkpoint(path: Path) -> dict:
    """Load a training checkpoint without unpickling arbitrary objects."""
    try:
        return torch.load(path, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure here means an unusable file
        raise BankError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from None
