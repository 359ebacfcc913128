"""Fixtures for the simulator tests: small recorded sessions, cached for the whole run.

Recordings are tiny (one top camera at 48x64 unless a test needs more), so the whole tests/sim
suite stays well under a minute on two cores.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from sim_log_reader import Log, read_log

from flowpro_data.sim import SessionSummary, SimConfig, record_session

SMALL = {"cameras": ("top",), "resolution": (48, 64)}
ROLLOUT_SEEDS = (2, 4, 5)
"""Seeds whose in-distribution rollouts (2 episodes each) hold interventions, one episode two of them."""


@pytest.fixture(scope="session")
def record(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., tuple[Path, SessionSummary]]:
    """record(name, **SimConfig fields) -> (path, summary), cached by name for the whole test session."""
    cache: dict[str, tuple[Path, SessionSummary]] = {}
    root = tmp_path_factory.mktemp("sim")

    def _record(name: str, **kwargs: Any) -> tuple[Path, SessionSummary]:
        if name not in cache:
            path = root / f"{name}.mcap"
            cache[name] = (path, record_session(path, SimConfig(**{**SMALL, **kwargs})))
        return cache[name]

    return _record


@pytest.fixture(scope="session")
def rollouts(record: Callable[..., tuple[Path, SessionSummary]]) -> list[tuple[Path, SessionSummary, Log]]:
    """In-distribution rollout sessions (2 episodes each) over a few seeds, read back."""
    out = []
    for seed in ROLLOUT_SEEDS:
        path, summary = record(f"rollout-{seed}", seed=seed, episodes=2, mode="rollout")
        out.append((path, summary, read_log(path)))
    return out
