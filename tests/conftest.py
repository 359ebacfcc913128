"""Shared fixtures: tests/ is importable so test modules can use the log factories."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("FLOWPRO_NO_PROGRESS", "1")
os.environ.setdefault("CI", "1")
