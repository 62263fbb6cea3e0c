"""The project's ``scripts/*.py`` as modules for the tests (``scripts/`` is not a package).

One rule for every test that calls a benchmark's or tool's functions directly:
the script is imported by path once, under ``cng_scripts_<name>``, and kept in
``sys.modules`` (dataclasses resolve their annotations through it).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str) -> ModuleType:
    """``scripts/<name>.py`` imported (once per process) and returned.

    :param name: the script's file name without ``.py``.
    """
    key = f"cng_scripts_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, SCRIPTS / f"{name}.py")
        assert spec is not None and spec.loader is not None, name
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[key]
            raise
    return sys.modules[key]
