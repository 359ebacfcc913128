"""Cost of one optimisation step per method, in one run: RPRO against an SFT step of as many action chunks.

The target (issue 10): with (t, eps) drawn anew at every step and the frozen reference's losses computed
on the fly under no_grad on the same draws, an RPRO step costs at most 1.3x an SFT step that processes the
same number of action chunks. A step here is what ``trainer.train_round`` does per step: draw (t, eps),
the reference's pass (preference methods), the policy's loss, backward, AdamW. Measured with the compact
head at the simulator's shapes (state 17 = 12 joints + 5 cube values, chunk 30 x 12, hidden 256, K = 4
draws), on random tensors of those shapes (the cost does not depend on the values):

- "RPRO, B preference tuples" processes 2B chunks (chosen + rejected) in the policy and in the reference;
- "SFT, 2B tuples" processes 2B chunks;
- and, for throughput, every method on the same batch of B tuples with the round-1 mix
  (80 % current tuples, of which ``--pref-share`` are preferences, 20 % SFT).

Steps alternate between the settings (round robin) so machine load drifts hit all of them alike.

    .venv/bin/python -m bench.train.bench_step [--batch 64] [--steps 200]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from flowpro_data.train.objective import METHODS, LossWeights, TupleBatch, method_loss, method_spec, reference_losses
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.trainer import step_draws

ROOT = Path(__file__).resolve().parents[2]
"""The repository root (where bench/_work/ and the results live)."""

S, H, A, K = 17, 30, 12, 4


def make_batch(n: int, n_pref: int, g: torch.Generator) -> TupleBatch:
    """n tuples, the first n_pref of them preferences; the draws and reference losses are filled per step."""
    identical = torch.ones(n, dtype=torch.bool)
    identical[:n_pref] = False
    chosen = torch.randn(n, H, A, generator=g)
    rejected = torch.where(identical[:, None, None], chosen, torch.randn(n, H, A, generator=g))
    full = torch.full((n,), H)
    return TupleBatch(torch.randn(n, S, generator=g), chosen, rejected, identical, torch.empty(n, K),
                      torch.empty(n, K, H, A), torch.zeros(n), torch.zeros(n), None, full, full)


def train_step(policy: FlowPolicy, reference: FlowPolicy, opt: torch.optim.Optimizer, batch: TupleBatch,
               method: str, weights: LossWeights, step: int) -> None:
    """One step as the trainer takes it (see module docstring)."""
    spec = method_spec(method)
    t, eps = step_draws(0, step, len(batch.state), K, H, A)
    batch = dataclasses.replace(batch, t=t, eps=eps)
    if spec.needs_reference:
        ref_w, ref_l = reference_losses(reference, batch, spec.uses_rejected)
        batch = dataclasses.replace(batch, ref_w=ref_w, ref_l=ref_l)
    out = method_loss(policy, batch, method, weights)
    opt.zero_grad(set_to_none=True)
    out.loss.backward()
    opt.step()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=64, help="B (default 64)")
    p.add_argument("--steps", type=int, default=200, help="timed steps per setting (default 200)")
    p.add_argument("--pref-share", type=float, default=0.5,
                   help="share of preference tuples among the current tuples of the mixed batch (default 0.5)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "train" / "step_results.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(state_dim=S, action_dim=A, horizon=H, relative_actions=True))
    reference = copy.deepcopy(policy).requires_grad_(False).eval()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    B = args.batch
    n_pref_mixed = round(0.8 * B * args.pref_share)
    settings = {"rpro_B_preference": ("rpro", make_batch(B, B, g)),
                "sft_2B_tuples": ("sft", make_batch(2 * B, 0, g))}
    for m in METHODS:
        settings[f"{m}_mixed_B"] = (m, make_batch(B, n_pref_mixed, g))
    weights = LossWeights()
    times: dict[str, list[float]] = {k: [] for k in settings}
    for step in range(args.steps + 10):
        for name, (method, batch) in settings.items():
            t0 = time.perf_counter()
            train_step(policy, reference, opt, batch, method, weights, step)
            if step >= 10:  # warm-up excluded
                times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = med["rpro_B_preference"] / med["sft_2B_tuples"]
    result = {"batch": B, "steps": args.steps, "threads": args.threads, "pref_share": args.pref_share,
              "median_step_ms": {k: round(1e3 * v, 3) for k, v in med.items()},
              "rpro_over_sft_same_chunks": round(ratio, 3),
              "tuples_per_s_mixed": {m: round(B / med[f"{m}_mixed_B"], 1) for m in METHODS}}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"RPRO step ({B} preference tuples = {2 * B} chunks): {1e3 * med['rpro_B_preference']:.2f} ms; "
          f"SFT step ({2 * B} tuples = {2 * B} chunks): {1e3 * med['sft_2B_tuples']:.2f} ms; ratio {ratio:.2f} "
          f"(target <= 1.3)")
    print(f"throughput on a mixed batch of {B} ({n_pref_mixed} preference tuples), tuples/s: "
          + ", ".join(f"{m} {v:.0f}" for m, v in result["tuples_per_s_mixed"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
