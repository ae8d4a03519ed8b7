"""The benchmark scripts of ``benchmarks/`` as modules, for the tests of their helpers."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def bench(name: str):
    """Import ``benchmarks/<name>.py``."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
