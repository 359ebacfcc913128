"""Benchmark FPO against Gaussian PPO in the same harness (flowpro_data.fpo), 3 seeds each.

    .venv/bin/python -m bench.fpo.bench_fpo                       # gridworld, pendulum, speed (~20 min, 2 cores)
    .venv/bin/python -m bench.fpo.bench_fpo --only sim --sft CKPT --rpro CKPT   # the simulator part

Sections (each writes its part of bench/fpo/results.json; plots beside it):
- gridworld: the FPO GridWorld with the reference settings (FPO's code; docs/method.md), 40,960 steps per run. Success
  rate and episode length from uniform starts; from every cell of the saddle row y = 12 (20 episodes each)
  the share of episodes that end in each goal row, and per start cell whether both rows are reached
  (each in at least 10 % of that cell's episodes). The claim under test: FPO keeps both modes, PPO
  collapses to one.
- pendulum: Pendulum-v1, the gym preset, 61,440 steps per run; evaluation return (16 episodes) every 5
  iterations for FPO (N = 16, averaged ratio), FPO++ (N = 16, per-draw ratios) and PPO.
- speed: environment steps per second of FPO and PPO, measured in one process with their iterations
  interleaved (so that load from other processes hits both alike), on the GridWorld and on Pendulum.
- sim: success rate of flowpro-train's SFT and RPRO checkpoints before and after FPO fine-tuning in
  the bimanual simulator (flowpro_data.train.rollout.evaluate, the same placements for every policy).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections import Counter
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import torch

from flowpro_data.fpo.cli import PRESETS, RunConfig, run
from flowpro_data.fpo.envs import build_agent, load_init_policy
from flowpro_data.fpo.fpo import FlowAgent, FpoArgs
from flowpro_data.fpo.gridworld import GRID_SIZE, HIGH_GOAL_ROWS, LOW_GOAL_ROWS, SADDLE_ROW, TwoWallsGridWorld
from flowpro_data.fpo.harness import Agent, HarnessArgs, Trainer, make_vector_env
from flowpro_data.fpo.ppo import GaussianActor, GaussianAgent, PpoArgs
from flowpro_data.fpo.runio import read_metrics

HERE = Path(__file__).resolve().parent
WORK = HERE.parent / "_work" / "fpo"
RESULTS = HERE / "results.json"
SEEDS = (0, 1, 2)


def preset(kind: str) -> tuple[HarnessArgs, FpoArgs, PpoArgs]:
    p = PRESETS[kind]
    return HarnessArgs(**p["harness"]), FpoArgs(**p["fpo"]), PpoArgs(**p["ppo"])


def load_agent(run_dir: Path, algo: str, env: Any, seed: int) -> Agent:
    """The final policy of a run, as an agent (sampling with its own generator)."""
    g = torch.Generator().manual_seed(1000 + seed)
    if algo == "fpo":
        return FlowAgent(load_init_policy(run_dir / "final"), FpoArgs(), tuple(env.action_space.shape), g)
    from safetensors.torch import load_file

    from flowpro_data.fpo.networks import box_affine

    cfg = json.loads((run_dir / "final" / "policy" / "config.json").read_text())
    actor = GaussianActor(*box_affine(env.observation_space), *box_affine(env.action_space), PpoArgs(**cfg["ppo"]))
    actor.load_state_dict(load_file(str(run_dir / "final" / "policy" / "model.safetensors")))
    return GaussianAgent(actor, tuple(env.action_space.shape), g)


# ---------------------------------------------------------------------------------------------- gridworld
def optimal_mean_length() -> float:
    """Mean shortest episode length from uniform non-goal starts (one row per step towards the nearer goal)."""
    ys = [y for y in range(GRID_SIZE) if y not in LOW_GOAL_ROWS + HIGH_GOAL_ROWS]
    return float(np.mean([min(y - LOW_GOAL_ROWS[-1], HIGH_GOAL_ROWS[0] - y) for y in ys]))


def saddle_modes(agent: Agent, episodes_per_cell: int = 20, seed: int = 0) -> dict[str, Any]:
    """Stochastic episodes from every saddle-row cell: goal-row shares overall and per start cell."""
    envs = [TwoWallsGridWorld() for _ in range(GRID_SIZE * episodes_per_cell)]
    obs = np.stack([e.reset(seed=seed * 100_000 + i, options={"start": (i // episodes_per_cell, SADDLE_ROW)})[0]
                    for i, e in enumerate(envs)])
    goal: list[str | None] = [None] * len(envs)
    live = np.ones(len(envs), dtype=bool)
    first_move_y: np.ndarray | None = None
    while live.any():
        idx = np.flatnonzero(live)
        with torch.no_grad():
            actions = agent.act(torch.from_numpy(obs[idx]))[1].numpy()
        if first_move_y is None:  # the policy's own action distribution at the saddle, before any feedback
            first_move_y = np.round(np.clip(actions[:, 1], -1, 1))
        for k, i in enumerate(idx):
            o, _, terminated, truncated, info = envs[i].step(actions[k])
            obs[i] = o
            if terminated or truncated:
                live[i] = False
                goal[i] = info["goal"]
    counts = Counter(goal)
    per_cell = [Counter(goal[x * episodes_per_cell:(x + 1) * episodes_per_cell]) for x in range(GRID_SIZE)]
    both = [min(c["low"], c["high"]) >= 0.1 * episodes_per_cell for c in per_cell]
    n = len(goal)
    assert first_move_y is not None
    return {"episodes": n, "low": counts["low"] / n, "high": counts["high"] / n, "none": counts[None] / n,
            "cells_reaching_both": float(np.mean(both)),
            "first_move": {"down": float(np.mean(first_move_y < 0)), "stay": float(np.mean(first_move_y == 0)),
                           "up": float(np.mean(first_move_y > 0))},
            "per_cell_high_share": [c["high"] / episodes_per_cell for c in per_cell]}


def reanalyse_gridworld(res: dict[str, Any]) -> dict[str, Any]:
    """Recompute the saddle statistics of the runs in ``res`` from their saved final policies."""
    for row in res["runs"]:
        run_dir = WORK / "gridworld" / f"{row['algo']}-seed{row['seed']}"
        row["saddle"] = saddle_modes(load_agent(run_dir, row["algo"], TwoWallsGridWorld(), row["seed"]),
                                     seed=row["seed"])
        print(f"gridworld {row['algo']} seed {row['seed']}: saddle {row['saddle']}"[:200], flush=True)
    return res


def bench_gridworld(quick: bool) -> dict[str, Any]:
    h, fpo, ppo = preset("gridworld")
    if quick:
        h = replace(h, total_steps=4096)
    out: dict[str, Any] = {"total_steps": h.total_steps, "optimal_mean_length": optimal_mean_length(), "runs": []}
    for seed in SEEDS:
        for algo in ("fpo", "ppo"):
            run_dir = WORK / "gridworld" / f"{algo}-seed{seed}"
            cfg = RunConfig(env="gridworld", algo=algo, out=run_dir, harness=replace(h, seed=seed), fpo=fpo, ppo=ppo,
                            eval_every=0, eval_episodes=200, overwrite=True, quiet=True)
            t0 = time.perf_counter()
            summary = run(cfg)
            agent = load_agent(run_dir, algo, TwoWallsGridWorld(), seed)
            lengths = [r["length_mean"] for r in read_metrics(run_dir / "metrics.jsonl") if r["kind"] == "train"]
            row = {"algo": algo, "seed": seed, "success_rate": summary.final_eval["eval_success_rate"],
                   "final_train_length": lengths[-1], "steps_per_s": summary.steps_per_s,
                   "wall_s": time.perf_counter() - t0, "saddle": saddle_modes(agent, seed=seed)}
            out["runs"].append(row)
            print(f"gridworld {algo} seed {seed}: success {row['success_rate']:.3f}, length {lengths[-1]:.1f}, saddle "
                  f"low {row['saddle']['low']:.2f} high {row['saddle']['high']:.2f}, cells with both "
                  f"{row['saddle']['cells_reaching_both']:.2f} ({row['wall_s']:.0f} s)", flush=True)
    return out


# ---------------------------------------------------------------------------------------------- pendulum
PENDULUM_VARIANTS = {"fpo": {"algo": "fpo"}, "fpo++": {"algo": "fpo", "ratio": "per_sample"}, "ppo": {"algo": "ppo"}}


def bench_pendulum(quick: bool) -> dict[str, Any]:
    h, fpo, ppo = preset("gym")
    if quick:
        h = replace(h, total_steps=4096)
    out: dict[str, Any] = {"env": "Pendulum-v1", "total_steps": h.total_steps, "eval_every_iterations": 5,
                           "eval_episodes": 16, "curves": {}}
    for name, v in PENDULUM_VARIANTS.items():
        curves = []
        for seed in SEEDS:
            run_dir = WORK / "pendulum" / f"{name}-seed{seed}"
            f = replace(fpo, ratio=v.get("ratio", fpo.ratio))
            cfg = RunConfig(env="gym:Pendulum-v1", algo=v["algo"], out=run_dir, harness=replace(h, seed=seed), fpo=f,
                            ppo=ppo, eval_every=5, eval_episodes=16, overwrite=True, quiet=True)
            t0 = time.perf_counter()
            summary = run(cfg)
            evals = [(r["env_steps"], r["eval_return"]) for r in read_metrics(run_dir / "metrics.jsonl")
                     if r["kind"] == "eval"]
            curves.append({"seed": seed, "steps": [s for s, _ in evals], "eval_return": [r for _, r in evals],
                           "steps_per_s": summary.steps_per_s, "wall_s": time.perf_counter() - t0})
            print(f"pendulum {name} seed {seed}: " + " ".join(f"{s // 1000}k:{r:.0f}" for s, r in evals)
                  + f" ({curves[-1]['wall_s']:.0f} s)", flush=True)
        out["curves"][name] = curves
    plot_pendulum(out, HERE / "pendulum.png")
    return out


def plot_pendulum(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    for name, curves in res["curves"].items():
        steps = np.array(curves[0]["steps"])
        r = np.array([c["eval_return"] for c in curves])
        ax.plot(steps, r.mean(0), "o-", ms=3, label=f"{name} (mean of {len(curves)} seeds)")
        ax.fill_between(steps, r.min(0), r.max(0), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (16 episodes)")
    ax.set_title("Pendulum-v1: FPO vs PPO, same harness (band: min-max over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- speed
def interleaved_speed(kind: str, env_fn: Any, fpo: FpoArgs, h: HarnessArgs, iterations: int) -> dict[str, Any]:
    """FPO and PPO iterations alternated in one process; steps/s per algorithm (warm-up iteration dropped)."""
    trainers = {}
    for algo in ("fpo", "ppo"):
        g = torch.Generator().manual_seed(0)
        torch.manual_seed(0)
        agent, critic = build_agent(algo, env_fn(), fpo, preset(kind)[2], g)
        trainers[algo] = Trainer(agent, critic, make_vector_env(env_fn, h.num_envs), h, g)
    times: dict[str, list[dict[str, float]]] = {"fpo": [], "ppo": []}
    for _ in range(iterations + 1):
        for algo, tr in trainers.items():
            r = tr.iterate()
            times[algo].append({"steps_per_s": r["steps_per_s"], "rollout_s": r["rollout_s"],
                                "update_s": r["update_s"]})
    out: dict[str, Any] = {"batch": h.batch_size, "iterations": iterations, "n_samples": fpo.n_samples}
    for algo, ts in times.items():
        ts = ts[1:]
        out[algo] = {k: statistics.median(t[k] for t in ts) for k in ts[0]}
    out["fpo_over_ppo"] = out["fpo"]["steps_per_s"] / out["ppo"]["steps_per_s"]
    return out


def bench_speed(quick: bool) -> dict[str, Any]:
    import gymnasium as gym

    n = 2 if quick else 6
    hg, fg, _ = preset("gridworld")
    hp, fp, _ = preset("gym")
    out = {"gridworld (N=50, reference)": interleaved_speed("gridworld", TwoWallsGridWorld, fg, hg, n),
           "gridworld (N=8)": interleaved_speed("gridworld", TwoWallsGridWorld, replace(fg, n_samples=8), hg, n),
           "pendulum (N=16, preset)": interleaved_speed("gym", lambda: gym.make("Pendulum-v1"), fp, hp, n),
           "pendulum (N=4)": interleaved_speed("gym", lambda: gym.make("Pendulum-v1"), replace(fp, n_samples=4),
                                               hp, n)}
    for name, r in out.items():
        print(f"speed {name}: FPO {r['fpo']['steps_per_s']:.0f} steps/s (rollout {r['fpo']['rollout_s']:.2f} s, "
              f"update {r['fpo']['update_s']:.2f} s), PPO {r['ppo']['steps_per_s']:.0f} steps/s (rollout "
              f"{r['ppo']['rollout_s']:.2f} s, update {r['ppo']['update_s']:.2f} s): {r['fpo_over_ppo']:.2f}x",
              flush=True)
    return out


# ---------------------------------------------------------------------------------------------- sim
def sim_success(policy_path: Path, episodes: int, seed: int) -> dict[str, Any]:
    from flowpro_data.recipe import load_recipe
    from flowpro_data.sim.physics import BimanualSim
    from flowpro_data.train.rollout import ChunkPolicy
    from flowpro_data.train.rollout import evaluate as sim_evaluate

    policy = load_init_policy(policy_path)
    recipe = load_recipe("sim_bimanual")
    sim = BimanualSim(recipe)
    res = sim_evaluate(sim, ChunkPolicy(policy, recipe.fps, sim.params.control_hz, seed=seed), episodes, ood=False,
                       seed=seed)
    return res.as_dict()


def bench_sim(checkpoints: dict[str, Path], episodes: int, quick: bool, label: str = "") -> dict[str, Any]:
    h, fpo, _ = preset("sim")
    if quick:
        h = replace(h, total_steps=256, rollout_steps=32, num_envs=2)
    out: dict[str, Any] = {"total_steps": h.total_steps, "eval_episodes": episodes, "checkpoints": {}}
    for name, ckpt in checkpoints.items():
        before = sim_success(ckpt, episodes, seed=7)
        rows = []
        for seed in SEEDS:
            run_dir = WORK / "sim" / f"{name}-seed{seed}"
            cfg = RunConfig(env="sim", algo="fpo", init=ckpt, out=run_dir, harness=replace(h, seed=seed), fpo=fpo,
                            eval_every=0, eval_episodes=0, overwrite=True, quiet=True)
            t0 = time.perf_counter()
            summary = run(cfg)
            after = sim_success(run_dir / "final", episodes, seed=7)
            rows.append({"seed": seed, "after": after, "steps_per_s": summary.steps_per_s,
                         "wall_s": time.perf_counter() - t0})
            print(f"sim {name} seed {seed}: success {before['success_rate']:.2f} -> {after['success_rate']:.2f}",
                  flush=True)
        out["checkpoints"][name + label] = {"path": str(ckpt), "before": before, "fpo": rows,
                                            "harness": asdict(h), "fpo_args": asdict(fpo)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", default="gridworld,pendulum,speed", help="comma-separated sections")
    p.add_argument("--sft", type=Path, help="flowpro-train SFT checkpoint (sim section)")
    p.add_argument("--rpro", type=Path, help="flowpro-train RPRO checkpoint (sim section)")
    p.add_argument("--sim-episodes", type=int, default=50)
    p.add_argument("--sim-label", default="", help="suffix of the checkpoint names in results.json")
    p.add_argument("--quick", action="store_true", help="tiny budgets, to check the script runs")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() and not args.quick else {}
    results["machine"] = {"cpus": psutil.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
                          "torch_threads": 1, "platform": platform.platform()}
    t0 = time.perf_counter()
    for section in args.only.split(","):
        ts = time.perf_counter()
        if section == "gridworld":
            results["gridworld"] = bench_gridworld(args.quick)
        elif section == "gridworld-analysis":
            results["gridworld"] = reanalyse_gridworld(results["gridworld"])
        elif section == "pendulum":
            results["pendulum"] = bench_pendulum(args.quick)
        elif section == "speed":
            results["speed"] = bench_speed(args.quick)
        elif section == "sim":
            ckpts = {k: v for k, v in (("sft", args.sft), ("rpro", args.rpro)) if v is not None}
            if not ckpts:
                print("sim: no --sft/--rpro checkpoints given; skipped", file=sys.stderr)
                continue
            new = bench_sim(ckpts, args.sim_episodes, args.quick, args.sim_label)
            merged = {**results.get("sim", {}).get("checkpoints", {}), **new["checkpoints"]}
            results["sim"] = {**new, "checkpoints": merged}
        else:
            p.error(f"unknown section {section!r} (valid: gridworld, gridworld-analysis, pendulum, speed, sim)")
        results.setdefault("section_wall_s", {})[section] = time.perf_counter() - ts
    print(f"total {time.perf_counter() - t0:.0f} s")
    target = RESULTS if not args.quick else WORK / "results-quick.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
