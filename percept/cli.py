"""The ``percept`` command: one subcommand per module in :mod:`percept.commands`."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import warnings

from recorder._version import __version__

from . import heap, threads
from ._args import add_config_args, config_from_args

COMMANDS = ("demo", "record", "inspect", "infer", "play", "view", "report", "experiment", "train", "export")


_LIBRARY_ERRORS = (("inference.bank", "BankError"), ("inference.replay", "ReplayError"),
                   ("cluster.executors", "ExecutorError"), ("analysis.timeline", "StreamError"))


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def _interrupt(signum, frame):
    raise KeyboardInterrupt


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``percept CMD: error: … (see percept CMD --help)``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="percept",
        description="Learn what a person perceives from how they move: record maze sessions, infer the "
                    "posterior over layouts, review it in rerun.",
    )
    parser.add_argument("--version", action="version", version=f"percept {__version__}")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch/OpenMP threads (default: the CPUs this process may use, from its affinity "
                             "and cgroup quota, less those the load average shows busy; or OMP_NUM_THREADS "
                             "when set)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"percept.commands.{name}")
        p = sub.add_parser(name, help=module.HELP, description=module.__doc__)
        add_config_args(p, module.Config)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    module = ns._module
    try:
        config = config_from_args(module.Config, ns)
        if getattr(config, "address", None) is not None and getattr(config, "executor", "ray") == "local":
            raise ValueError("--address needs --executor ray")
        threads.configure(ns.threads)  # before any command loads torch
        heap.keep_freed_memory()
    except ValueError as e:
        print(f"percept {ns.command}: error: {e}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGHUP, _interrupt)  # a closed terminal: finish files as interrupted, like Ctrl-C
    from recorder import RecordingError, ScenarioError, ScenarioWarning

    def one_line_warning(message, category, filename, lineno, file=None, line=None):
        print(f"percept {ns.command}: warning: {message}", file=sys.stderr)

    previous = warnings.showwarning
    warnings.showwarning = one_line_warning
    warnings.simplefilter("default", ScenarioWarning)
    try:
        return int(module.run(config) or 0)
    except KeyboardInterrupt:
        hint = getattr(module, "INTERRUPTED", "")  # what the command kept, and how to go on
        print(f"percept {ns.command}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr)
        return 130
    except (CommandError, RecordingError, ScenarioError) as e:
        print(f"percept {ns.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError) as e:
        # the library's own errors (a bad bank, a replay that cannot run, a shard failed for good), whose
        # modules only the commands that use them load
        known = tuple(getattr(sys.modules[m], name) for m, name in _LIBRARY_ERRORS if m in sys.modules)
        if not isinstance(e, known):
            raise
        print(f"percept {ns.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the disk filled up, a folder vanished: name the file, no traceback
        where = f"{e.filename}: " if e.filename else ""
        print(f"percept {ns.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":
    sys.exit(main())
