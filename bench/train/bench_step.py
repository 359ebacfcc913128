"""Cost of one optimisation step per method, in one run: RPRO against an SFT step of as many action chunks.

The issue's target: with the observation encoder run once per tuple, identical tuples taking one chunk
pass and the reference's losses cached, an RPRO step costs at most 1.2x an SFT step that processes the
same number of action chunks. Measured here with the compact head at the simulator's shapes (state 17 =
12 joints + 5 cube values, chunk 30 x 12, hidden 256, K = 4 draws), on random tensors of those shapes
(the cost does not depend on the values):

- "RPRO, B preference tuples" processes 2B chunks (chosen + rejected);
- "SFT, 2B tuples" processes 2B chunks;
- and, for throughput, every method on the same batch of B tuples with the round-1 mix
  (80 % current tuples, of which ``--pref-share`` are preferences, 20 % SFT).

Steps alternate between the settings (round robin) so machine load drifts hit all of them alike.

    .venv/bin/python -m bench.train.bench_step [--batch 64] [--steps 200]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from flowpro_data.train.objective import METHODS, LossWeights, TupleBatch, method_loss
from flowpro_data.train.policy import FlowPolicy, PolicyConfig

ROOT = Path(__file__).resolve().parents[2]
"""The repository root (where bench/_work/ and the results live)."""

S, H, A, K = 17, 30, 12, 4


def make_batch(n: int, n_pref: int, g: torch.Generator) -> TupleBatch:
    identical = torch.ones(n, dtype=torch.bool)
    identical[:n_pref] = False
    chosen = torch.randn(n, H, A, generator=g)
    rejected = torch.where(identical[:, None, None], chosen, torch.randn(n, H, A, generator=g))
    return TupleBatch(torch.randn(n, S, generator=g), chosen, rejected, identical, torch.rand(n, K, generator=g),
                      torch.randn(n, K, H, A, generator=g), torch.rand(n, generator=g), torch.rand(n, generator=g))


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
            out = method_loss(policy, batch, method, weights)
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            opt.step()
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
          f"(target <= 1.2)")
    print(f"throughput on a mixed batch of {B} ({n_pref_mixed} preference tuples), tuples/s: "
          + ", ".join(f"{m} {v:.0f}" for m, v in result["tuples_per_s_mixed"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
