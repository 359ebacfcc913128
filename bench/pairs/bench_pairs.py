"""Benchmark pair building: vectorised alignment against a straightforward double loop, and the whole
flowpro-build-pairs on a simulated dataset with at least 100 interventions (ingest excluded).

    .venv/bin/python -m bench.pairs.bench_pairs            # about 5 minutes on 2 cores (most of it simulating)
    .venv/bin/python -m bench.pairs.bench_pairs --build-only --repeat 2   # the build alone, twice (cached data)

The simulated data is cached under --work. The build's wall time is reported with the CPU time of the
parent and of its worker processes and the load average around it: the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np
import psutil

from flowpro_data.dataset import read_frames, read_interventions
from flowpro_data.pairs.align import ArmPoses, nearest_on
from flowpro_data.pairs.build import BuildConfig, build_pairs
from flowpro_data.pairs.robot import RobotKinematics
from flowpro_data.recipe import load_recipe

# The simulator and ingest are imported where the data is made, not here: build_pairs' worker processes
# are spawned, and each re-imports this script's top-level imports (as flowpro-build-pairs' own workers
# import only its small CLI module).

RECIPE = load_recipe("sim_bimanual")


def loop_nearest(a: ArmPoses, b: ArmPoses, rows: int) -> tuple[float, list[int]]:
    """The straightforward version: a Python double loop over states, numpy per pair.

    Returns seconds per row of ``a`` and the nearest index of each timed row (checked against the
    vectorised result)."""
    w = RECIPE.alignment
    t0 = time.perf_counter()
    found = []
    for i in range(rows):
        best, best_j = np.inf, -1
        for j in range(len(b)):
            d = 0.0
            for arm in range(a.p_world_ee.shape[1]):
                d += w.w_p * float(np.linalg.norm(a.p_world_ee[i, arm] - b.p_world_ee[j, arm]))
                rel = a.R_world_ee[i, arm].T @ b.R_world_ee[j, arm]
                d += w.w_q * float(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
                d += w.w_g * abs(float(a.g[i, arm] - b.g[j, arm]))
            if d < best:
                best, best_j = d, j
        found.append(best_j)
    return (time.perf_counter() - t0) / rows, found


def trajectories(n: int, work: Path) -> tuple[ArmPoses, ArmPoses]:
    """Two n-state trajectories of real bimanual SO-101 poses (FK of simulated joint states)."""
    from flowpro_data.ingest.run import IngestConfig, run_ingest
    from flowpro_data.sim.session import SimConfig, record_session

    log = work / "align.mcap"
    if not log.exists():
        record_session(log, SimConfig(seed=3, episodes=12, cameras=()))
    ds = work / "align_ds"
    if not ds.exists():
        run_ingest(IngestConfig(inputs=(str(log),), out=ds))
    frames = read_frames(ds, require_interventions=False)
    robot = RobotKinematics.from_recipe(RECIPE, frames.state_names, str(ds))
    q = frames.state
    reps = int(np.ceil(2 * n / len(q)))
    q = np.concatenate([q] * reps)[: 2 * n]
    q = q + np.random.default_rng(0).normal(0, 0.01, q.shape)
    return robot.poses(q[:n]), robot.poses(q[n:])


def simulated_dataset(n_interventions: int, work: Path) -> Path:
    """An ingested simulated dataset with at least n interventions (cached under ``work``)."""
    ds = work / f"ds_{n_interventions}"
    if ds.exists():
        return ds
    from flowpro_data.ingest.run import IngestConfig, run_ingest
    from flowpro_data.sim.session import SimConfig, record_session

    logs, total, seed = [], 0, 100
    while total < n_interventions:
        log = work / f"rollout-{seed}.mcap"
        summary = record_session(log, SimConfig(seed=seed, episodes=20, cameras=()))
        total += summary.interventions
        logs.append(str(log))
        seed += 1
    run_ingest(IngestConfig(inputs=tuple(logs), out=ds, workers=2))
    return ds


def timed_build(ds: Path, workers: int) -> dict:
    """One build_pairs run: wall and CPU seconds (parent, workers), load average before/after, the summary."""
    load_before = os.getloadavg()
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = build_pairs(BuildConfig(dataset=ds, round=1, recipe=RECIPE, overwrite=True, workers=workers))
    build_s, parent_cpu = time.perf_counter() - t0, time.process_time() - c0
    children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    workers_cpu = (children1.ru_utime + children1.ru_stime) - (children0.ru_utime + children0.ru_stime)
    n = sum(summary.tuples.values())
    return {"workers": workers, "tuples": n,
            "by_kind": {f"{k}/{s}": v for (k, s), v in summary.tuples.items()},
            "gate_failures": dict(summary.failures), "seconds": round(build_s, 2),
            "tuples_per_s": round(n / build_s, 1), "cpu_s_parent": round(parent_cpu, 2),
            "cpu_s_workers": round(workers_cpu, 2), "load_avg_1min_before_after": [round(load_before[0], 2),
                                                                                   round(os.getloadavg()[0], 2)]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=5000)
    ap.add_argument("--loop-rows", type=int, default=40, help="rows of the double loop actually timed")
    ap.add_argument("--interventions", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2, help="build_pairs worker processes")
    ap.add_argument("--repeat", type=int, default=1, help="times the build is run (the machine may be shared)")
    ap.add_argument("--build-only", action="store_true", help="skip the alignment benchmark")
    ap.add_argument("--work", type=Path, default=Path("bench/_work/pairs"))
    ap.add_argument("--out", type=Path, default=Path("bench/pairs/results.json"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    res: dict = {"command": " ".join(["python -m bench.pairs.bench_pairs", *sys.argv[1:]]),
                 "machine": f"{platform.machine()}, {psutil.cpu_count()} cores", "date": time.strftime("%Y-%m-%d")}
    if not args.build_only:
        a, b = trajectories(args.states, args.work)
        t0 = time.perf_counter()
        idx, _ = nearest_on(a, b, RECIPE.alignment)
        vec_s = time.perf_counter() - t0
        per_row, found = loop_nearest(a, b, args.loop_rows)
        assert found == idx[: args.loop_rows].tolist(), "vectorised and loop alignments disagree"
        loop_s = per_row * args.states
        res["alignment"] = {"states": args.states, "vectorised_s": round(vec_s, 3), "double_loop_s_extrapolated":
                            round(loop_s, 1), "double_loop_rows_timed": args.loop_rows,
                            "speedup": round(loop_s / vec_s, 1)}
        print("alignment", res["alignment"], flush=True)

    ds = simulated_dataset(args.interventions, args.work)
    n_iv = read_interventions(ds).num_rows
    runs = []
    for _ in range(args.repeat):
        runs.append(timed_build(ds, args.workers))
        print("build", runs[-1], flush=True)
    res["build"] = {"interventions": n_iv, **runs[0], "runs": runs}
    args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
