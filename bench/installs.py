"""Another install of the project, for the benchmarks that compare with it in one run.

``--compare-install DIR`` (DIR = a checkout's ``install/``) runs a command with that
checkout's own environment (its scripts/env.sh: venv, PYTHONPATH of its install), not this
one's, which would import this install's packages.  ``None`` stands for this install.
"""

from __future__ import annotations

import pathlib
import sys


def command(install: str | None, argv: list[str]) -> list[str]:
    """argv (an executable and its arguments) run with ``install``'s environment."""
    if install is None:
        return list(argv)
    root = pathlib.Path(install).resolve().parent
    return ["env", "-u", "PYTHONPATH", "-u", "AMENT_PREFIX_PATH", "bash", "-c",
            f'source "{root}/scripts/env.sh" >/dev/null && exec "$0" "$@"', *map(str, argv)]


def python(install: str | None, script, *args) -> list[str]:
    """A Python script run with ``install``'s packages (this interpreter for this one)."""
    return command(install, [sys.executable if install is None else "python", script, *args])


def executable(install: str | None, pkg: str, name: str, this_root=None) -> list[str]:
    """An installed executable (install/<pkg>/lib/<pkg>/<name>) of ``install``."""
    base = (pathlib.Path(this_root) / "install" if install is None
            else pathlib.Path(install).resolve())
    return command(install, [str(base / pkg / "lib" / pkg / name)])
