"""Benchmark single-target IK (the simulator's per-step call) against the implementations in git history.

    .venv/bin/python -m bench.kinematics.bench_ik            # about a minute on a shared 2-core machine

Three versions of ``flowpro_data/kinematics.py`` run side by side, the older two loaded from git into
temporary modules (so this needs the git checkout):

- ``scalar``: commit c7f564a^, the per-target Pinocchio solver that issue 13 removed;
- ``before``: commit c7f564a, ``solve_ik`` running the batch solver one target at a time;
- ``now``: the working tree (the same batch solver with the per-call overhead removed).

It records the tracking targets of a 3-episode simulated session (seed 3, no cameras), then reports
single-target ``solve_ik`` calls per second on them and the CPU time of recording the whole session with
each version's IK, as ratios against ``before``. It also checks that ``now`` equals ``before`` bit for bit:
every field of every IkResult (the session's targets, random reachable targets on the SO-101, a UR5 and
a Panda chain with held and prismatic joints, in both modes, single targets, a 40-target path and a
100-target batch) and the recorded session file itself (its bytes). CPU times are process times; the
machine may be shared.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from flowpro_data import kinematics
from flowpro_data.recipe import ArmSpec, load_recipe
from flowpro_data.sim import motion
from flowpro_data.sim.cli import session_seed
from flowpro_data.sim.session import SimConfig, record_session

REPO = Path(__file__).resolve().parents[2]
OUT = Path(__file__).with_name("results.json")
VERSIONS = {"scalar": "c7f564a^", "before": "c7f564a"}
"""The older implementations, by git revision of flowpro_data/kinematics.py."""
UR5 = ArmSpec(name="ur5", robot="ur5", ee_frame="tool0", base_xyz=(0.1, -0.2, 0.3), base_rpy=(0.1, -0.2, 0.7),
              joints=("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                      "wrist_2_joint", "wrist_3_joint"))
PANDA = ArmSpec(name="panda", robot="panda", ee_frame="panda_leftfinger",
                joints=("panda_joint1", "panda_joint3", "panda_finger_joint1", "panda_joint2"))


def load_revision(rev: str, tmp: Path) -> ModuleType:
    """flowpro_data/kinematics.py at git revision ``rev`` as a module of its own."""
    text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:flowpro_data/kinematics.py"],
                          check=True, capture_output=True, text=True).stdout
    name = "kinematics_" + "".join(c if c.isalnum() else "_" for c in rev)
    path = tmp / f"{name}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


Call = tuple[str, np.ndarray, np.ndarray, np.ndarray, str]
"""One tracking call: arm name, p (1, 3), R (1, 3, 3), q_seed (n,), mode."""


@contextmanager
def tracking_ik(module: ModuleType, log: list[Call] | None = None) -> Iterator[None]:
    """The simulator's ``motion.solve_ik`` replaced by ``module``'s (arms rebuilt from their specs)."""
    arms: dict[str, Any] = {}
    original = motion.solve_ik

    def solve(arm: kinematics.ArmModel, p: np.ndarray, R: np.ndarray, q: np.ndarray, **kw: Any) -> Any:
        if log is not None:
            log.append((arm.name, np.array(p), np.array(R), np.array(q), kw["mode"]))
        model = arms.setdefault(arm.name, module.ArmModel(arm.spec))
        return module.solve_ik(model, p, R, q, **kw)

    motion.solve_ik = solve  # type: ignore[assignment]
    try:
        yield
    finally:
        motion.solve_ik = original


def session_config() -> SimConfig:
    """What ``flowpro-sim-record --sessions 1 --episodes 3 --seed 3 --cameras none`` records."""
    return SimConfig(seed=session_seed(3, 0), episodes=3, cameras=())


def record(module: ModuleType, path: Path, log: list[Call] | None = None) -> tuple[float, str]:
    """(CPU s, sha256 of the file) of one recorded session with ``module``'s IK."""
    with tracking_ik(module, log):
        t0 = time.process_time()
        record_session(path, session_config())
        cpu = time.process_time() - t0
    return cpu, hashlib.sha256(path.read_bytes()).hexdigest()


def results_equal(a: Any, b: Any) -> bool:
    """Every field of two IkResults equal byte for byte (dtype, shape and bits, signs of zero included)."""
    return all(np.asarray(getattr(a, f.name)).dtype == np.asarray(getattr(b, f.name)).dtype
               and np.asarray(getattr(a, f.name)).shape == np.asarray(getattr(b, f.name)).shape
               and np.asarray(getattr(a, f.name)).tobytes() == np.asarray(getattr(b, f.name)).tobytes()
               for f in fields(a))


def identity_cases(spec: ArmSpec, count: int, seed: int) -> Iterator[tuple[str, Callable[[ModuleType], Any]]]:
    """(label, run) pairs: run(module) solves one problem with that module's solver on ``spec``."""
    rng = np.random.default_rng(seed)
    probe = kinematics.ArmModel(spec)
    lo, hi = np.maximum(probe.lower_rad, -3.0), np.minimum(probe.upper_rad, 3.0)
    q_goal = rng.uniform(lo, hi, (count, probe.n_joints))
    q_seed = np.clip(q_goal + rng.normal(0.0, 0.3, q_goal.shape), lo, hi)
    p, R = kinematics.fk(probe, q_goal)
    arms: dict[str, Any] = {}

    def arm(module: ModuleType) -> Any:
        return arms.setdefault(module.__name__, module.ArmModel(spec))

    for mode in ("position", "pose"):
        for t in range(count):
            yield (f"{spec.name} {mode} single", lambda m, t=t, mode=mode: m.solve_ik(
                arm(m), p[t:t + 1], R[t:t + 1], q_seed[t], mode=mode))
        yield (f"{spec.name} {mode} path", lambda m, mode=mode: m.solve_ik(
            arm(m), p[:40], R[:40], q_seed[0], mode=mode))
        yield (f"{spec.name} {mode} batch", lambda m, mode=mode: m.solve_ik_batch(
            arm(m), p, R, q_seed, mode=mode))
    yield (f"{spec.name} position-only single", lambda m: m.solve_ik(arm(m), p[:1], None, q_seed[0],
                                                                      mode="position"))


def time_calls(module: ModuleType, calls: list[Call]) -> float:
    """CPU seconds per single-target solve_ik call over the session's calls (one pass)."""
    arms = {a.name: module.ArmModel(a) for a in load_recipe("sim_bimanual").arms}
    t0 = time.process_time()
    for name, p, R, q, mode in calls:
        module.solve_ik(arms[name], p, R, q, mode=mode, params=motion.TRACKING_IK)
    return (time.process_time() - t0) / len(calls)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats (the best counts)")
    ap.add_argument("--targets", type=int, default=100, help="random targets per arm and mode for the check")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        versions = {label: load_revision(rev, tmp) for label, rev in VERSIONS.items()} | {"now": kinematics}
        calls: list[Call] = []
        cpu: dict[str, list[float]] = {label: [] for label in versions}
        sha: dict[str, str] = {}
        per_call_runs: dict[str, list[float]] = {label: [] for label in versions}
        for k in range(args.repeat):  # the versions take turns, so a change in the machine's load hits all
            for label, module in versions.items():
                c, sha[label] = record(module, tmp / f"{label}.mcap", calls if label == "now" and k == 0 else None)
                cpu[label].append(c)
        for _ in range(args.repeat):
            for label, module in versions.items():
                per_call_runs[label].append(time_calls(module, calls))
        session = {label: {"cpu_s": min(cpu[label]), "sha256": sha[label]} for label in versions}
        per_call = {label: min(v) for label, v in per_call_runs.items()}

        mismatched: list[str] = []
        checked = 0
        sim_specs = {a.name: a for a in load_recipe("sim_bimanual").arms}
        before_arms = {n: versions["before"].ArmModel(a) for n, a in sim_specs.items()}
        now_arms = {n: kinematics.ArmModel(a) for n, a in sim_specs.items()}
        for name, p, R, q, mode in calls:
            checked += 1
            if not results_equal(
                    versions["before"].solve_ik(before_arms[name], p, R, q, mode=mode, params=motion.TRACKING_IK),
                    kinematics.solve_ik(now_arms[name], p, R, q, mode=mode, params=motion.TRACKING_IK)):
                mismatched.append(f"session call {checked}")
        for spec, seed in ((sim_specs["right"] if "right" in sim_specs else next(iter(sim_specs.values())), 1),
                           (UR5, 2), (PANDA, 3)):
            for case, run in identity_cases(spec, args.targets, seed):
                checked += 1
                if not results_equal(run(versions["before"]), run(kinematics)):
                    mismatched.append(case)

    base = per_call["before"]
    result = {
        "command": "python -m bench.kinematics.bench_ik " + " ".join(argv if argv is not None else sys.argv[1:]),
        "targets": len(calls), "repeat": args.repeat, "revisions": VERSIONS,
        "single_target_ms": {k: v * 1e3 for k, v in per_call.items()},
        "single_target_calls_per_s": {k: 1.0 / v for k, v in per_call.items()},
        "speedup_vs_before": {k: base / v for k, v in per_call.items()},
        "session_cpu_s": {k: v["cpu_s"] for k, v in session.items()},
        "session_cpu_vs_before": {k: v["cpu_s"] / session["before"]["cpu_s"] for k, v in session.items()},
        "session_file_identical_to_before": session["now"]["sha256"] == session["before"]["sha256"],
        "ik_problems_checked": checked, "ik_results_not_bitwise_equal": mismatched,
    }
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{len(calls)} tracking targets of a 3-episode session; best of {args.repeat} (CPU), interleaved:")
    for k in versions:
        print(f"  {k:7s} {per_call[k] * 1e3:6.3f} ms/call  {1.0 / per_call[k]:7.0f} calls/s  "
              f"x{base / per_call[k]:.2f} vs before   session {session[k]['cpu_s']:.2f} s CPU "
              f"({session[k]['cpu_s'] / session['before']['cpu_s']:.2f} of before)")
    print(f"session file identical to before: {result['session_file_identical_to_before']}; "
          f"IK problems checked bit for bit: {checked}, differing: {len(mismatched)} {mismatched[:5]}")
    return 0 if not mismatched and result["session_file_identical_to_before"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
