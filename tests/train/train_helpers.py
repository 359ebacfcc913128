"""Small helpers shared by the training tests: toy policies and tuples, and a simulated kill mid-round."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import torch

from flowpro_data.train import trainer
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.trainer import TupleSet

TOY_CFG = PolicyConfig(state_dim=2, action_dim=2, horizon=4, hidden=32, depth=2, time_features=8, n_execute=2)
"""The policy of the trainer tests (toy_tuples' shapes: 2-D state, 4 x 2 chunks)."""
LOSS_CFG = PolicyConfig(state_dim=3, action_dim=2, horizon=4, hidden=16, depth=2, time_features=8, n_execute=2)
"""The tiny policy of the loss and mask tests (float64)."""


def toy_tuples(n: int, seed: int, identical: bool) -> TupleSet:
    """Good chunks follow the state; bad ones are offset by +1 (a tiny stand-in for pairs)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g)
    good = s[:, None, :].expand(n, 4, 2) * torch.linspace(1, 2, 4)[None, :, None]
    bad = good + (0.0 if identical else 1.0)
    return TupleSet(s, good.clone(), bad.clone(), torch.full((n,), identical))


def flat_params(m: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in m.parameters()])


def resume_setup() -> tuple[dict[str, TupleSet], FlowPolicy, FlowPolicy, FlowPolicy]:
    """An RPRO round's buffers, its frozen reference, and two copies of one policy: one to train straight
    through, one to kill and resume (the same seeds in every resume test)."""
    buffers = {"current": toy_tuples(64, 5, False), "sft": toy_tuples(64, 6, True)}
    torch.manual_seed(1)
    ref = FlowPolicy(TOY_CFG).requires_grad_(False)
    torch.manual_seed(2)
    straight = FlowPolicy(TOY_CFG)
    return buffers, ref, straight, copy.deepcopy(straight)


@contextmanager
def killed_at_step(step: int) -> Iterator[None]:
    """Inside the block, the training step ``step`` (counted from 0: the method loss's call ``step + 1``) raises
    KeyboardInterrupt, as a kill would stop the process there; the block must end with it. The trainer's
    loss is restored on leaving."""
    real_loss = trainer.method_loss
    calls = 0

    def crash(*args: Any, **kwargs: Any) -> Any:
        nonlocal calls
        calls += 1
        if calls == step + 1:
            raise KeyboardInterrupt("simulated kill")
        return real_loss(*args, **kwargs)

    trainer.method_loss = crash  # type: ignore[assignment]
    try:
        with pytest.raises(KeyboardInterrupt):
            yield
    finally:
        trainer.method_loss = real_loss  # type: ignore[assignment]
