"""The ``tiltup`` command line: a thin layer over the public Python API.

Each sub-command lives in its own module ``verification/cmd_<name>.py`` exposing
``add_parser(subparsers)`` and ``run(args) -> int``.  Bad input anywhere
(:class:`plants.checks.InputError`, a ValueError subclass) becomes one line on
stderr and exit code 2, with no traceback.
"""
from __future__ import annotations

import os

# The suite's linear algebra is on small matrices (6-12 states, batched over trials): OpenBLAS's
# threads only add contention there (measured 6-7x slower schedule design on 2 cores), so the
# command line runs it single-threaded unless the user says otherwise.  Must precede numpy's import.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import importlib
import sys

from plants.checks import InputError

COMMANDS = ("analyse", "simulate", "design", "optimise", "run", "verify", "export", "bench")


def _parser(available):
    p = argparse.ArgumentParser(prog="tiltup", description="Design and verify flywheel self-tilt-up pendulums.")
    sub = p.add_subparsers(dest="command", required=True)
    for mod in available:
        mod.add_parser(sub)
    return p


def _modules():
    mods = []
    for name in COMMANDS:
        try:
            mods.append(importlib.import_module(f"verification.cmd_{name}"))
        except ModuleNotFoundError as exc:
            if exc.name != f"verification.cmd_{name}":
                raise
    return mods


def main(argv=None) -> int:
    parser = _parser(_modules())
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed one usage line; bad usage is exit 2
        return int(exc.code or 0)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"tiltup {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
