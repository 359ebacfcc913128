"""Fixtures of the training tests (the pipeline itself is built in train_fixtures.py)."""

from __future__ import annotations

import pytest
from train_fixtures import MiniPipeline, build_mini_pipeline


@pytest.fixture(scope="session")
def mini(tmp_path_factory: pytest.TempPathFactory) -> MiniPipeline:
    return build_mini_pipeline(tmp_path_factory.mktemp("mini"))
