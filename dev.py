#!/usr/bin/env python3
"""Set-up and task runner for a fresh machine: only Python 3.11+ and pip are assumed.

`python3 dev.py demo` creates .venv when missing, installs the project and runs the daemon on
the simulated field; `python3 dev.py test` installs the dev extras and runs ruff and the tests.
Installation is skipped when pyproject.toml has not changed since the last one.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")


def ensure_env(extras: str) -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 - dev.py must run on any python3 to say so
        sys.exit(f"dev.py: Python 3.11 or newer is needed, this is {sys.version.split()[0]}")
    if not PY.exists():
        print(f"dev.py: creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:16]
    stamp = VENV / f".installed-{extras or 'base'}-{digest}"
    if stamp.exists():
        return
    target = f"{ROOT}[{extras}]" if extras else str(ROOT)
    print(f"dev.py: installing {target} into {VENV}", flush=True)
    subprocess.run([str(PY), "-m", "pip", "install", "-q", "-e", target], check=True)
    stamp.touch()


def run(*argv: str) -> int:
    return subprocess.run(list(argv), cwd=ROOT).returncode


def main(argv: list[str]) -> int:
    task = argv[0] if argv else "help"
    rest = argv[1:]
    if task == "demo":
        ensure_env("")
        # The main job: the daemon on the embedded default (the simulated field), printing
        # a live status line; extra arguments go to `vision-server run`.
        return run(str(BIN / "vision-server"), "run", *rest)
    if task == "test":
        ensure_env("dev")
        code = run(str(BIN / "ruff"), "check", ".")
        if code:
            return code
        return run(str(PY), "-m", "pytest", *rest)
    if task == "install":
        ensure_env("dev")
        return 0
    print("usage: python3 dev.py demo|test|install [args...]")
    return 0 if task == "help" else 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
