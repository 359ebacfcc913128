"""How good are a pairs table's chunks as behaviour-cloning targets? Distance to what the expert commands.

For a sample of a simulator dataset's tuples, the simulator is put back into the tuple's state M (as the
replay audit does, ``flowpro_data.sim.replay.state_at``), the scripted expert (true aim, nominal timing)
acts from M for one chunk's time, and its commands are read at the chunk's frame times. Each chunk's
distance is the mean absolute joint difference (rad) from those commands over its valid steps, over the
arm joints (grippers left out). Reported per kind of tuple (medians): the chosen and the rejected chunk,
and with ``--checkpoint`` the policy's own chunk from M at zero noise (its mode) and sampled at noise 1.
Synthetic tuples are also split at the median align distance (near / far).

The expert starts from rest at M (the dataset has no velocities), so every distance includes its
start-up; compare them with each other, not with zero.

    .venv/bin/python -m bench.pairs.chunk_distance DATASET --round 1 [--checkpoint CKPT] [--n 120] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from flowpro_data.dataset import pairs_path
from flowpro_data.sim.physics import BimanualSim
from flowpro_data.sim.policy import ScriptedAgent
from flowpro_data.sim.replay import _frames, state_at


def expert_commands(sim: BimanualSim, q_rad: np.ndarray, env: np.ndarray, horizon: int, fps: int) -> np.ndarray:
    """(horizon, 12) joint commands of the expert from the recorded state, at the chunk's frame times."""
    s = state_at(sim, q_rad, env)
    sim.reset_to_state(s.q_rad, s.cube_xyz_m, s.cube_yaw_rad, s.held_by)
    expert = ScriptedAgent(sim)
    steps = round(sim.params.control_hz * horizon / fps)
    cmds = []
    for _ in range(steps):
        q = expert.act(sim.observation())
        sim.step(q)
        cmds.append(q)
    at = np.minimum(np.round(np.arange(horizon) / fps * sim.params.control_hz).astype(int), steps - 1)
    return np.asarray(cmds)[at]


def joint_distance(chunk: np.ndarray, expert: np.ndarray, valid: int, joints: list[int]) -> float:
    """Mean absolute difference (rad) over the first ``valid`` steps and the given joints."""
    return float(np.abs(chunk[:valid][:, joints] - expert[:valid][:, joints]).mean())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="an ingested simulator dataset with pairs/round-KKK.parquet")
    ap.add_argument("--round", type=int, required=True)
    ap.add_argument("--checkpoint", type=Path, default=None, help="also measure this policy's chunks from M")
    ap.add_argument("--n", type=int, default=120, help="tuples sampled per kind")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sim = BimanualSim()
    fps, index, state, env = _frames(args.dataset)
    table = pq.read_table(pairs_path(args.dataset, args.round))
    table = table.filter(np.array(table["source"].to_pylist()) != "sft")  # the round's own tuples
    arm = [j for j in range(sim.n_joints) if j not in set(sim.gripper_index)]
    policy = None
    if args.checkpoint is not None:
        import torch

        from flowpro_data.train.checkpoint import load_checkpoint

        policy, _ = load_checkpoint(args.checkpoint)
        policy.eval()
    rng = np.random.default_rng(args.seed)
    report: dict[str, object] = {}
    kinds = np.array(table["kind"].to_pylist())
    for kind in ("preference", "identical"):
        rows = np.flatnonzero(kinds == kind)
        rows = np.sort(rng.choice(rows, min(args.n, len(rows)), replace=False))
        dist: dict[str, list[float]] = {"chosen": [], "rejected": [], "policy_mode": [], "policy_sample": []}
        align: list[float] = []
        for r in rows.tolist():
            row = table.slice(r, 1).to_pylist()[0]
            i = index[(row["episode_index"], row["frame_index"])]
            chosen, rejected = np.asarray(row["chosen"]), np.asarray(row["rejected"])
            expert = expert_commands(sim, state[i], env[i], len(chosen), fps)

            dist["chosen"].append(joint_distance(chosen, expert, row["chosen_valid"], arm))
            dist["rejected"].append(joint_distance(rejected, expert, row["rejected_valid"], arm))
            align.append(np.nan if row["align_distance"] is None else float(row["align_distance"]))
            if policy is not None:
                x = torch.from_numpy(np.concatenate([state[i], env[i]]).astype(np.float32))[None]
                with torch.no_grad():
                    for name, scale in (("policy_mode", 0.0), ("policy_sample", 1.0)):
                        own = policy.sample(x, noise_scale=scale)[0].numpy()
                        dist[name].append(joint_distance(own, expert, row["chosen_valid"], arm))
        entry = {k: float(np.median(v)) for k, v in dist.items() if v}
        entry["tuples"] = len(rows)
        a = np.asarray(align)
        if kind == "preference" and np.isfinite(a).any():
            med = float(np.nanmedian(a))
            for side, mask in (("near", a <= med), ("far", a > med)):
                entry[f"{side}_chosen"] = float(np.median(np.asarray(dist["chosen"])[mask]))
                entry[f"{side}_rejected"] = float(np.median(np.asarray(dist["rejected"])[mask]))
            entry["median_align_distance"] = med
        report[kind] = entry
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
