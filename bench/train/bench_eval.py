"""Batched evaluation against the one-at-a-time loop: episodes per second and agreement, in one run.

Both loops play the same placements (``evaluate``'s, from ``--seed``) with the same per-episode noise. The
one-at-a-time loop (``run_episode``, one simulator step and one single-row ``FlowPolicy.sample`` per
re-plan per episode; the loop ``flowpro-train`` evaluated with before) plays the first
``--sequential-episodes`` of them; the batched loop (``run_episodes``) plays all ``--episodes``. Reported:
episodes per second of each and their ratio, simulated seconds per second (robust to a different mix of
early successes in the two sets) and their ratio, and on the common episodes whether success flags and
completion times agree.

    .venv/bin/python -m bench.train.bench_eval                        # a freshly initialised head
    .venv/bin/python -m bench.train.bench_eval --checkpoint RUN/round-000/checkpoint --noise-scale 0

Without ``--checkpoint`` the head is freshly initialised at ``flowpro-train``'s default size (hidden 256,
depth 3, the 17-dim state): it solves nothing, so every episode runs to the time limit.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from flowpro_data.recipe import load_recipe
from flowpro_data.sim import scene
from flowpro_data.sim.episode import END_AFTER_SUCCESS_S
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.train.checkpoint import load_checkpoint
from flowpro_data.train.loop import sim_recipe
from flowpro_data.train.policy import FlowPolicy, PolicyConfig
from flowpro_data.train.rollout import ChunkPolicy, EpisodeOutcome, episode_noise_seeds, run_episode, run_episodes

OUT = Path(__file__).with_name("eval_results.json")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, help="a flowpro-train checkpoint (default: a fresh head)")
    p.add_argument("--episodes", type=int, default=100, help="episodes of the batched loop (default 100)")
    p.add_argument("--sequential-episodes", type=int, default=10,
                   help="episodes of the one-at-a-time loop, the first of the same placements (default 10)")
    p.add_argument("--noise-scale", type=float, default=1.0, help="initial-noise scale of the sampler (default 1)")
    p.add_argument("--time-limit", type=float, default=25.0, help="episode time limit, s (default 25)")
    p.add_argument("--ood", action="store_true", help="out-of-distribution placements")
    p.add_argument("--seed", type=int, default=10_000, help="placement seed (default 10000, the loop's seed 0)")
    p.add_argument("--out", type=Path, default=OUT, help=f"results JSON (default {OUT.name} next to this script)")
    a = p.parse_args(argv)
    if not 1 <= a.sequential_episodes <= a.episodes:
        p.error("--sequential-episodes must be between 1 and --episodes")
    return a


def duration_s(o: EpisodeOutcome, time_limit_s: float) -> float:
    """Simulated length of an episode: to 1 s after the solve, or to the time limit."""
    return o.completion_s + END_AFTER_SUCCESS_S if o.completion_s is not None else time_limit_s


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    torch.set_num_threads(1)
    recipe = sim_recipe(load_recipe("sim_bimanual"))
    sim = BimanualSim(recipe)
    if a.checkpoint is not None:
        policy, _ = load_checkpoint(a.checkpoint)
    else:
        torch.manual_seed(0)
        policy = FlowPolicy(PolicyConfig(state_dim=17, action_dim=12, horizon=recipe.chunk_horizon, hidden=256,
                                         depth=3, relative_actions=True))
    rng = np.random.default_rng(np.random.SeedSequence([a.seed, int(a.ood)]))
    placements = [scene.sample_placement(rng, a.ood) for _ in range(a.episodes)]
    seeds = episode_noise_seeds(0, a.seed, a.ood, a.episodes)
    chunker = ChunkPolicy(policy, recipe.fps, sim.params.control_hz, noise_scale=a.noise_scale)

    t0 = time.perf_counter()
    single: list[EpisodeOutcome] = []
    for placement, s in zip(placements[:a.sequential_episodes], seeds, strict=False):
        chunker.reseed(s)
        single.append(run_episode(sim, chunker, placement, a.time_limit))
    t_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    batched = run_episodes(sim, chunker, placements, a.time_limit, seeds)
    t_batched = time.perf_counter() - t0

    m = a.sequential_episodes
    common = batched[:m]
    flags_agree = sum(x.success == y.success for x, y in zip(common, single, strict=True))
    dt = [abs(x.completion_s - y.completion_s) for x, y in zip(common, single, strict=True)
          if x.completion_s is not None and y.completion_s is not None]
    sim_single = sum(duration_s(o, a.time_limit) for o in single)
    sim_batched = sum(duration_s(o, a.time_limit) for o in batched)
    res = {
        "checkpoint": str(a.checkpoint) if a.checkpoint else None, "noise_scale": a.noise_scale,
        "split": "ood" if a.ood else "id", "time_limit_s": a.time_limit,
        "one_at_a_time": {"episodes": m, "seconds": t_single, "episodes_per_s": m / t_single,
                          "sim_s_per_s": sim_single / t_single, "successes": sum(o.success for o in single)},
        "batched": {"episodes": a.episodes, "seconds": t_batched, "episodes_per_s": a.episodes / t_batched,
                    "sim_s_per_s": sim_batched / t_batched, "successes": sum(o.success for o in batched)},
        "agreement": {"episodes": m, "same_success": flags_agree,
                      "completion_s_max_abs_diff": max(dt) if dt else None,
                      "same_completion_s": sum(d == 0.0 for d in dt)},
    }
    res["ratio_episodes_per_s"] = res["batched"]["episodes_per_s"] / res["one_at_a_time"]["episodes_per_s"]
    res["ratio_sim_s_per_s"] = res["batched"]["sim_s_per_s"] / res["one_at_a_time"]["sim_s_per_s"]
    a.out.write_text(json.dumps(res, indent=1))
    o, b, g = res["one_at_a_time"], res["batched"], res["agreement"]
    print(f"| loop | episodes | wall s | episodes/s | simulated s/s | successes |\n|---|---|---|---|---|---|\n"
          f"| one at a time | {m} | {o['seconds']:.1f} | {o['episodes_per_s']:.3f} | {o['sim_s_per_s']:.1f} | "
          f"{o['successes']}/{m} |\n"
          f"| batched | {a.episodes} | {b['seconds']:.1f} | {b['episodes_per_s']:.3f} | {b['sim_s_per_s']:.1f} | "
          f"{b['successes']}/{a.episodes} |\n")
    print(f"ratio: {res['ratio_episodes_per_s']:.1f}x episodes/s, {res['ratio_sim_s_per_s']:.1f}x simulated s/s")
    print(f"agreement on the first {m} episodes: {g['same_success']}/{m} same success flag; completion times "
          f"identical in {g['same_completion_s']}/{len(dt)} solved in both"
          + (f", max difference {g['completion_s_max_abs_diff']:.3f} s" if dt else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
