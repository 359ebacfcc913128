"""Where the shipped JSON Schemas and recipes live (wheel or source checkout)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

_PKG = Path(__file__).resolve().parent


def _data_dir(name: str) -> Path:
    for candidate in (_PKG / "_data" / name, _PKG.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"flowpro-data installation is missing its {name}/ directory")


def schemas_dir() -> Path:
    """The directory of the contract JSON Schemas."""
    return _data_dir("schemas")


def pipelines_dir() -> Path:
    """The directory of the shipped recipes."""
    return _data_dir("pipelines")


@cache
def load_schema(name: str) -> dict[str, Any]:
    """A JSON Schema by file name, e.g. ``events.schema.json``."""
    return json.loads((schemas_dir() / name).read_text())
