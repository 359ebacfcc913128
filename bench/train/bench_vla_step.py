"""One real-size pi0 step on a GPU: RPRO through ``train.vla.LerobotFlowAdapter`` against an SFT step of lerobot's
own ``PI0Policy.forward``, step time and peak memory per tuple (issue 14).

pi0 at its released size (PaliGemma gemma_2b + SigLIP so400m, action expert gemma_300m: 3.3 B parameters), random
weights in bfloat16 (lerobot keeps the vision tower and the norms in float32), three 224 x 224 cameras, a
48-token prompt (random token ids: the PaliGemma tokenizer is a download; the cost does not depend on the
ids), chunk 50 x 14 padded to 32. AdamW over every trainable parameter, as lerobot's trainer.

- "sft (lerobot)": ``policy.forward(batch)`` on 2B tuples (one draw each, lerobot's sampler), backward, AdamW;
- "rpro (adapter)": B preference tuples = 2B chunks with K draws each: one prefix pass per tuple, the chosen and
  rejected suffix passes against its cache, the frozen reference (a second copy, same dtype and device) under
  inference mode on the same draws, backward, AdamW — what ``vla_train.vla_offline_round`` does per step.

The target of issue 14: the RPRO step within 1.3x the SFT step of as many chunks (K = 1). Needs a GPU.

    python -m bench.train.bench_vla_step [--batch 4] [--k 1] [--steps 5]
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

ROOT = Path(__file__).resolve().parents[2]
CAMERAS = ("observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist")
S, A, H = 14, 14, 50


def build(device: str):  # type: ignore[no-untyped-def]
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for k in CAMERAS}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(S,))
    cfg = PI0Config(input_features=inputs, output_features={"action": PolicyFeature(type=FeatureType.ACTION,
                                                                                   shape=(A,))},
                    dtype=torch.bfloat16, device=device, chunk_size=H, n_action_steps=H)
    with torch.device(device):
        policy = PI0Policy(cfg)
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4, help="preference tuples per RPRO step (SFT: twice as many)")
    p.add_argument("--k", type=int, default=1, help="(t, eps) draws per tuple in the RPRO step")
    p.add_argument("--steps", type=int, default=5, help="timed steps per setting (after 2 warm-up steps)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "train" / "vla_step_results.json")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench_vla_step needs a GPU (a real-size pi0 step)", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    result = run(build("cuda"), "cuda", args.batch, args.k, args.steps)
    print(json.dumps(result, indent=1))
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


def run(policy, dev: str, B: int, k: int, steps: int) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Time the two steps on ``policy`` (any PI0Policy; its config gives the shapes)."""
    from flowpro_data.train.objective import TupleBatch, method_loss, reference_losses
    from flowpro_data.train.vla import LerobotFlowAdapter, VlaObservation

    cfg = policy.config
    cams = list(cfg.image_features)
    S, A, H, L = cfg.input_features["observation.state"].shape[0], cfg.output_features["action"].shape[0], \
        cfg.chunk_size, cfg.tokenizer_max_length
    vocab = policy.model.paligemma_with_expert.paligemma.config.text_config.vocab_size
    side = cfg.image_resolution[0]
    cuda = dev == "cuda"
    policy.train()
    n_params = sum(p.numel() for p in policy.parameters())
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)

    def images(n: int) -> dict[str, torch.Tensor]:
        return {c: torch.rand(n, 3, side, side, device=dev) for c in cams}

    def tokens(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.randint(0, vocab, (n, L), device=dev), torch.ones(n, L, dtype=torch.bool, device=dev)

    def timed(step, tuples: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
        for _ in range(2):  # warm-up (and AdamW's moments allocated)
            step()
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated() if cuda else 0
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            step()
            if cuda:
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        peak = torch.cuda.max_memory_allocated() if cuda else 0
        return {"step_s": statistics.median(times), "peak_gib": peak / 2**30, "resident_gib": base / 2**30,
                "activation_gib_per_tuple": (peak - base) / 2**30 / tuples}

    tok, mask = tokens(2 * B)
    sft_batch = {**images(2 * B), "observation.state": torch.randn(2 * B, S, device=dev),
                 "action": torch.randn(2 * B, H, A, device=dev), "observation.language.tokens": tok,
                 "observation.language.attention_mask": mask}

    def sft_step() -> None:
        loss, _ = policy.forward(sft_batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    sft = timed(sft_step, 2 * B)
    adapter = LerobotFlowAdapter(policy)
    reference = copy.deepcopy(adapter).requires_grad_(False).eval()
    ref_gib = sum(p.numel() * p.element_size() for p in reference.parameters()) / 2**30
    tok, mask = tokens(B)
    zero = torch.zeros(B, device=dev)
    batch = TupleBatch(torch.randn(B, S, device=dev), torch.randn(B, H, A, device=dev),
                       torch.randn(B, H, A, device=dev), torch.zeros(B, dtype=torch.bool, device=dev),
                       torch.rand(B, k, device=dev), adapter.draw_noise(B, k).to(dev), zero, zero,
                       VlaObservation(images(B), tok, mask))  # type: ignore[arg-type]

    def rpro_step() -> None:
        ref_w, ref_l = reference_losses(reference, batch)
        out = method_loss(adapter, dataclasses.replace(batch, ref_w=ref_w, ref_l=ref_l), "rpro", _weights())
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()

    rpro = timed(rpro_step, B)
    return {"device": torch.cuda.get_device_name() if cuda else "cpu", "parameters": n_params,
            "reference_copy_gib": ref_gib, "chunks_per_step": 2 * B, "k_draws_rpro": k,
            "sft_lerobot": sft, "rpro_adapter": rpro, "rpro_over_sft_step": rpro["step_s"] / sft["step_s"]}


def _weights():  # type: ignore[no-untyped-def]
    from flowpro_data.train.objective import LossWeights

    return LossWeights(beta=10.0)


if __name__ == "__main__":
    sys.exit(main())
