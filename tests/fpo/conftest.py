"""One torch thread for these tests: the networks are tiny, and on a shared 2-core machine a second
thread mostly waits (the same runs took 4-10x longer with two threads under load)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
