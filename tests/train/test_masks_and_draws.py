"""Valid-length masks (padded steps carry no loss) and fresh (t, eps) draws at every step."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from train_helpers import LOSS_CFG

from flowpro_data.train.data import PolicyFrames, demonstration_tuples, table_tuples
from flowpro_data.train.losses import contrastive_term, flow_matching_loss
from flowpro_data.train.mixing import BatchMixSampler, MixSchedule
from flowpro_data.train.objective import LossWeights, TupleBatch, chunk_pair_losses, method_loss, reference_losses
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.trainer import TrainConfig, TupleSet, concat_tuples, step_draws, train_round

pytestmark = pytest.mark.usefixtures("float64")  # the math is checked in float64 (tests/train/conftest.py)


# ------------------------------------------------------------------------------------------ the masked loss
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(1, 5), st.integers(1, 6), st.integers(1, 3), st.integers(0, 10_000))
def test_masked_loss_equals_the_mean_on_full_chunks_and_padded_steps_carry_zero_gradient(
        B: int, K: int, H: int, A: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(B, K, H, A, generator=g, requires_grad=True)
    a, eps = torch.randn(B, K, H, A, generator=g), torch.randn(B, K, H, A, generator=g)
    full = torch.ones(B, 1, H, dtype=torch.bool)
    assert torch.allclose(flow_matching_loss(v, a, eps, full), flow_matching_loss(v, a, eps), rtol=1e-13, atol=0)
    valid = torch.randint(1, H + 1, (B,), generator=g)
    mask = (torch.arange(H) < valid[:, None])[:, None]
    loss = flow_matching_loss(v, a, eps, mask)
    # by hand: the mean over the valid steps x A entries only
    for b in range(B):
        n = int(valid[b])
        expected = (v[b, :, :n] - (a[b, :, :n] - eps[b, :, :n])).pow(2).mean(dim=(-2, -1))
        assert torch.allclose(loss[b], expected, rtol=1e-13, atol=0)
    loss.sum().backward()
    assert v.grad is not None
    padded = ~mask.expand(B, K, H)
    assert torch.count_nonzero(v.grad[padded]) == 0
    # whatever the padded steps hold (even inf), the loss is the same
    v2 = v.detach().clone()
    v2[padded] = float("inf")
    assert torch.equal(flow_matching_loss(v2, a, eps, mask), loss.detach())


def tiny(seed: int) -> FlowPolicy:
    torch.manual_seed(seed)
    return FlowPolicy(LOSS_CFG).double()


def batch_of(seed: int, identical: bool, B: int = 6, K: int = 3) -> TupleBatch:
    g = torch.Generator().manual_seed(seed)
    chosen = torch.randn(B, 4, 2, generator=g)
    rejected = chosen.clone() if identical else torch.randn(B, 4, 2, generator=g)
    valid = torch.randint(1, 4, (B,), generator=g)  # every chunk has padded steps
    return TupleBatch(torch.randn(B, 3, generator=g), chosen, rejected, torch.full((B,), identical),
                      torch.rand(B, K, generator=g), torch.randn(B, K, 4, 2, generator=g), torch.zeros(B),
                      torch.zeros(B), None, valid, torch.randint(1, 5, (B,), generator=g))


def test_identical_tuples_with_padded_steps_give_exactly_zero_contrastive_gradient() -> None:
    policy, ref = tiny(0), tiny(1)
    batch = batch_of(2, identical=True)
    ref_w, ref_l = reference_losses(ref, batch)
    assert torch.equal(ref_w, ref_l)
    out = method_loss(policy, TupleBatch(**{**batch.__dict__, "ref_w": ref_w, "ref_l": ref_l}), "dpo",
                      LossWeights(beta=10.0))
    assert out.r_w is not None and out.r_l is not None and not torch.equal(out.r_w, torch.zeros_like(out.r_w))
    contrastive_term(out.r_w, out.r_l).backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.count_nonzero(gr) == 0 for gr in grads)


def test_padded_steps_of_chosen_and_rejected_chunks_do_not_move_the_loss() -> None:
    """The chunk values past valid still enter the network as input (as lerobot's padded actions do), but
    the velocity predicted there is not trained: an output-layer change that only touches padded steps'
    outputs leaves l_w and l_l unchanged."""
    policy = tiny(3)
    batch = batch_of(4, identical=False)
    batch = TupleBatch(**{**batch.__dict__, "chosen_valid": torch.full((6,), 2), "rejected_valid": torch.full((6,), 2)})
    before = chunk_pair_losses(policy, batch, rejected=True)
    out = policy.velocity_net[-1]
    with torch.no_grad():  # output rows (h, a) flattened h-major: rows 4.. are steps 2 and 3
        out.bias[4:] += 5.0
        out.weight[4:] *= -3.0
    after = chunk_pair_losses(policy, batch, rejected=True)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])


# ------------------------------------------------------------------------------------------ valid lengths in tuples
def frames_of(lengths: list[int], A: int = 2) -> PolicyFrames:
    n = sum(lengths)
    starts = np.cumsum([0, *lengths[:-1]])
    return PolicyFrames(root=Path("mem"), fps=30, state_names=("q0", "q1", "x"), action_names=("a0", "a1"),
                        state=np.arange(3 * n, dtype=np.float32).reshape(n, 3),
                        action=np.arange(A * n, dtype=np.float32).reshape(n, A),
                        episode_start={i: int(s) for i, s in enumerate(starts)},
                        episode_length=dict(enumerate(lengths)))


def test_demonstration_tuples_count_the_real_steps_before_the_episode_ends() -> None:
    tuples = demonstration_tuples(frames_of([6, 2]), horizon=4)
    assert tuples.chosen_valid is not None and tuples.rejected_valid is not None
    assert tuples.chosen_valid.tolist() == [4, 4, 4, 3, 2, 1, 2, 1]
    assert torch.equal(tuples.chosen_valid, tuples.rejected_valid)
    # the held tail: past the valid steps the chunk repeats the episode's last action
    assert torch.equal(tuples.chosen[4, 2:], tuples.chosen[4, 1:2].expand(2, 2))


def _pairs_table(valid: bool) -> pa.Table:
    chunk = [[0.0, 0.0]] * 4
    cols = {"episode_index": pa.array([0, 0], pa.int64()), "frame_index": pa.array([1, 3], pa.int64()),
            "chosen": [chunk, chunk], "rejected": [chunk, chunk], "kind": ["preference", "identical"]}
    if valid:
        cols |= {"chosen_valid": pa.array([4, 2], pa.int32()), "rejected_valid": pa.array([3, 2], pa.int32())}
    return pa.table(cols)


def test_table_tuples_read_valid_lengths_and_default_to_the_full_horizon() -> None:
    frames = frames_of([6])
    with_valid = table_tuples(_pairs_table(True), frames, "t")
    assert with_valid.valid_lengths()[0].tolist() == [4, 2] and with_valid.valid_lengths()[1].tolist() == [3, 2]
    without = table_tuples(_pairs_table(False), frames, "t")
    assert without.chosen_valid is None
    assert [v.tolist() for v in without.valid_lengths()] == [[4, 4], [4, 4]]
    both = concat_tuples([with_valid, without])
    assert both.valid_lengths()[1].tolist() == [3, 2, 4, 4]


def test_tuple_sets_refuse_lengths_outside_1_to_h() -> None:
    s = torch.zeros(2, 3)
    c = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match=r"chosen_valid must hold 2 lengths in 1..4"):
        TupleSet(s, c, c, torch.ones(2, dtype=torch.bool), chosen_valid=torch.tensor([0, 4]))


# ------------------------------------------------------------------------------------------ fresh draws
def test_draws_are_fresh_each_step_and_reproducible() -> None:
    t0, e0 = step_draws(7, 0, 5, 2, 4, 2)
    t1, e1 = step_draws(7, 1, 5, 2, 4, 2)
    assert not torch.equal(t0, t1) and not torch.equal(e0, e1)
    assert all(torch.equal(x, y) for x, y in zip((t0, e0), step_draws(7, 0, 5, 2, 4, 2), strict=True))
    assert not torch.equal(t0, step_draws(8, 0, 5, 2, 4, 2)[0])


def test_a_small_policy_cannot_memorise_its_draws() -> None:
    """4 demonstrations, 400 steps: the trained policy's loss on the very draws of its last 100 steps is
    within 10 % of its loss on fresh draws. With draws stored once per round it memorised them (the old
    trainer with these settings: loss 0.0002 on its stored draws against 1.14 on fresh ones)."""
    torch.set_default_dtype(torch.float32)
    torch.manual_seed(0)
    H, A, K, steps = 4, 2, 4, 400
    policy = FlowPolicy(PolicyConfig(state_dim=3, action_dim=A, horizon=H, hidden=64, depth=2, time_features=8,
                                     n_execute=2))
    g = torch.Generator().manual_seed(5)
    chunks = torch.randn(4, H, A, generator=g)
    data = TupleSet(torch.randn(4, 3, generator=g), chunks, chunks.clone(), torch.ones(4, dtype=torch.bool))
    cfg = TrainConfig(method="sft", steps=steps, batch_size=4, k_draws=K, lr=3e-3, lr_final=3e-3, warmup_steps=10)
    schedule = MixSchedule(first_round={"sft": 1.0})
    train_round(policy, None, {"sft": data}, 0, cfg, schedule=schedule)
    sampler = BatchMixSampler({"sft": 4}, 4, 1, steps, schedule=schedule, seed=cfg.seed)  # the trainer's batches
    with torch.no_grad():
        cond = policy.encode(data.state)
        target = policy.normalize_actions(data.chosen, data.state)
        seen = []
        for step, idx in enumerate(sampler):
            if step >= steps - 100:
                t, eps = step_draws(cfg.seed, step, 4, K, H, A)
                seen.append(policy.chunk_losses(cond[idx], target[idx], t, eps).mean())
        t, eps = step_draws(12345, 0, 4, 4096, H, A)
        fresh = float(policy.chunk_losses(cond, target, t, eps).mean())
    on_training_draws = float(torch.stack(seen).mean())
    print(f"loss on the last 100 steps' draws {on_training_draws:.4f}, on fresh draws {fresh:.4f}")
    assert abs(on_training_draws - fresh) <= 0.1 * fresh, (on_training_draws, fresh)


def test_policy_and_reference_share_each_steps_draw() -> None:
    """A policy equal to its reference has r_w = r_l = 0 exactly at the first step: same draws, same
    masks, computed the same way."""
    torch.set_default_dtype(torch.float32)
    ref = FlowPolicy(PolicyConfig(state_dim=3, action_dim=2, horizon=4, hidden=16, depth=2, time_features=8,
                                  n_execute=2))
    policy = copy.deepcopy(ref)
    ref.requires_grad_(False)
    g = torch.Generator().manual_seed(6)
    s, c, r = torch.randn(8, 3, generator=g), torch.randn(8, 4, 2, generator=g), torch.randn(8, 4, 2, generator=g)
    data = TupleSet(s, c, r, torch.zeros(8, dtype=torch.bool), chosen_valid=torch.randint(1, 5, (8,), generator=g),
                    rejected_valid=torch.randint(1, 5, (8,), generator=g))
    res = train_round(policy, ref, {"current": data}, 1, TrainConfig(method="rpro", steps=1, batch_size=8),
                      schedule=MixSchedule(first_round={"current": 1.0}))
    assert res.r_w == [0.0] and res.r_l == [0.0]


# ------------------------------------------------------------------------------------------ shared rows
def test_shared_rows_compute_the_same_losses_and_gradients_as_one_row_per_chunk() -> None:
    """FlowPolicy's ``rows`` path (the first layer and the skip path split by linearity, the chosen and
    rejected chunk of a tuple on one row of draws) is the same function as indexing the rows out."""
    policy = tiny(7)
    g = torch.Generator().manual_seed(8)
    D, K = 5, 3
    state = torch.randn(D, 3, generator=g)
    t, eps = torch.rand(D, K, generator=g), torch.randn(D, K, 4, 2, generator=g)
    rows = torch.tensor([0, 1, 2, 3, 4, 1, 3])
    chunks = torch.randn(len(rows), 4, 2, generator=g)
    valid = torch.randint(1, 5, (len(rows),), generator=g)
    shared = policy.chunk_losses(policy.encode(state), chunks, t, eps, valid, rows=rows)
    grads_shared = torch.autograd.grad(shared.sum(), list(policy.parameters()))
    direct = policy.chunk_losses(policy.encode(state)[rows], chunks, t[rows], eps[rows], valid)
    grads_direct = torch.autograd.grad(direct.sum(), list(policy.parameters()))
    assert torch.allclose(shared, direct, rtol=1e-12, atol=1e-12)
    assert all(torch.allclose(a, b, rtol=1e-10, atol=1e-12) for a, b in zip(grads_shared, grads_direct, strict=True))
