"""Data-parallel training under ``accelerate launch`` (or torchrun), with no change to the command.

Every process builds the same global batch from the same seeded sampler and takes its own equal slice of
it; after backward the gradients are averaged across processes. Because every loss is a mean over the
batch, the averaged gradient equals the one-process gradient of the whole batch, so N processes follow
the same trajectory as one (up to float summation order; tests/train checks 2 gloo processes). The
gradients are averaged explicitly rather than through a DistributedDataParallel wrapper because the losses
call the policy's ``encode``/``chunk_losses`` methods, which DDP's forward hooks would not see.

Launch: ``accelerate launch --multi_gpu --num_processes N -m flowpro_data.train.cli ...`` (on a machine
without GPUs this is accelerate's torchrun path and the processes join with gloo; ``--cpu`` alone makes
accelerate start a single process), or ``torchrun --nproc_per_node N``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class Dist:
    """This process's place in the job: rank in [0, world)."""

    rank: int = 0
    world: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, batch: list[int]) -> list[int]:
        """This rank's contiguous equal slice of a global batch."""
        if len(batch) % self.world:
            raise ValueError(f"the global batch ({len(batch)}) must divide evenly over {self.world} processes")
        n = len(batch) // self.world
        return batch[self.rank * n:(self.rank + 1) * n]

    def average_gradients(self, params: Iterable[nn.Parameter]) -> None:
        """Mean of every parameter's gradient over the processes (one flat all-reduce)."""
        if self.world == 1:
            return
        grads = [p.grad for p in params if p.grad is not None]
        flat = torch.cat([g.flatten() for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset:offset + g.numel()].view_as(g))
            offset += g.numel()

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def setup() -> Dist:
    """One process: Dist(). Under a launcher (WORLD_SIZE > 1): join the process group through accelerate
    (gloo on CPU, nccl on GPUs) and return this rank."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return Dist()
    from accelerate import PartialState

    state = PartialState(cpu=not torch.cuda.is_available())
    if state.num_processes != int(os.environ["WORLD_SIZE"]):
        raise RuntimeError(f"WORLD_SIZE is {os.environ['WORLD_SIZE']} but accelerate joined {state.num_processes} "
                           "process(es)")
    return Dist(rank=state.process_index, world=state.num_processes)
