"""The registry of posterior methods: ``exact`` here; ``learned`` and the baselines ``trajectory`` and
``supervised`` register themselves from their own modules (imported on first use: they need torch)."""

from __future__ import annotations

from collections.abc import Callable

from recorder import Scenario

from .engine import Method
from .exact import ExactMethod

MethodFactory = Callable[..., Method]
_METHODS: dict[str, MethodFactory] = {"exact": lambda scenario, eta=None, **_: ExactMethod(scenario, eta)}


def register_method(name: str, factory: MethodFactory) -> None:
    """Make ``factory(scenario, eta=None, **options)`` available as method ``name``."""
    _METHODS[name] = factory


def method_names() -> list[str]:
    _load_plugins()
    return sorted(_METHODS)


def method_provenance(method: Method) -> dict:
    """Where a built method's models come from: ``bank`` (folder), ``bank_sha256`` (its weights'
    sha256) and ``likelihood``, None where the method has none (the exact filter), plus whatever
    else the method reports in its ``provenance`` attribute (ξ, the bank's η)."""
    return {"bank": None, "bank_sha256": None, "likelihood": None, **getattr(method, "provenance", {})}


def make_method(name: str, scenario: Scenario, eta: float | None = None, **options) -> Method:
    """Build method ``name`` for ``scenario`` (``eta``: the behaviour model's Boltzmann parameter)."""
    _load_plugins()
    if name not in _METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(sorted(_METHODS))}")
    return _METHODS[name](scenario, eta=eta, **options)


def _load_plugins() -> None:
    """Import the modules that register further methods (they may need torch)."""
    import importlib

    for module in _PLUGINS:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise


_PLUGINS: list[str] = ["inference.learned", "inference.trajectory", "inference.supervised"]
