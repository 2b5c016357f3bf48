"""`./fleet test`: the test suite (pytest), default suite = everything not marked slow."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

ACCEPTS_EXTRA = True


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slow", action="store_true", help="also run tests marked slow (training, soak, long end-to-end)")
    p.add_argument("pytest_args", nargs="*", help="extra arguments passed to pytest (after --)")


def run(args: argparse.Namespace) -> int:
    cmd = [sys.executable, "-m", "pytest", *args.pytest_args, *args.extra]
    if args.slow:
        cmd += ["-m", "slow or not slow"]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    return subprocess.call(cmd, env=env)
