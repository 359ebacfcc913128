"""flowpro-fpo: online refinement of a flow-matching policy with FPO, or a Gaussian PPO baseline.

Every setting is a field of ``HarnessArgs``, ``FpoArgs`` or ``PpoArgs`` (the help text is the field's
docstring); ``PRESETS`` holds the per-environment defaults, and options given on the command line win.
``run(RunConfig)`` is the same thing as a function (the benchmark calls it).
"""

from __future__ import annotations

import argparse
import ast
import inspect
import itertools
import json
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from flowpro_data.console import get_logger, progress, setup_logging
from flowpro_data.errors import DatasetError, FlowproError, UsageError
from flowpro_data.fpo.fpo import RATIOS, FpoArgs
from flowpro_data.fpo.harness import HarnessArgs, Trainer, evaluate, make_vector_env
from flowpro_data.fpo.ppo import PpoArgs

log = get_logger("fpo")

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # The GridWorld reference settings are the dataclasses' defaults (FPO's code; docs/method.md); both
    # algorithms reach 100 % success well inside 40k steps (bench/fpo).
    "gridworld": {"harness": {"total_steps": 40_960}, "fpo": {}, "ppo": {}},
    # Pendulum-v1 and other gymnasium control tasks. Not from a paper, chosen here on Pendulum (seed 0, 60k
    # steps): clip 0.2 learned much faster than FPO++'s 0.05 for both algorithms; N = 16 draws, averaged;
    # a learned std for PPO; rewards scaled to about [-1.6, 0] per step; gamma 0.95.
    "gym": {"harness": {"total_steps": 61_440, "num_envs": 8, "rollout_steps": 256, "gamma": 0.95,
                        "gae_lambda": 0.95, "minibatches": 8, "lr": 1e-3, "clip": 0.2, "reward_scale": 0.1},
            "fpo": {"ratio": "mean", "n_samples": 16},
            "ppo": {"learn_std": True, "init_std": 0.5}},
    # The bimanual simulator from a flowpro-train checkpoint: small, FPO++-style steps around the imitation
    # policy (per-draw ratios, clip 0.05), a few epochs per batch, and 5 critic-only iterations first. A first
    # try without the warm-up and with lr 1e-4 made an SFT policy worse (bench/RESULTS.md).
    "sim": {"harness": {"total_steps": 10_240, "num_envs": 4, "rollout_steps": 64, "gamma": 0.99,
                        "gae_lambda": 0.95, "epochs": 4, "minibatches": 4, "lr": 3e-5, "clip": 0.05,
                        "critic_warmup": 5},
            "fpo": {"ratio": "per_sample", "n_samples": 8}, "ppo": {}},
}

DESCRIPTION = """\
Refine a flow-matching policy online with Flow Policy Optimization (FPO: the PPO clipped objective with
the ratio exp(L_cfm_old - L_cfm_new) on N (t, eps) draws stored per action), or train the Gaussian PPO
baseline in the same harness (same rollout, GAE and optimiser).

Environments: gridworld (the FPO GridWorld, two goal walls), sim (the built-in bimanual simulator; use
--init with a flowpro-train checkpoint), gym:ID (a gymnasium task, e.g. gym:Pendulum-v1).

Writes OUT/metrics.jsonl, OUT/checkpoints/step-N/, OUT/final/ and OUT/returns.png.
"""


@dataclass(frozen=True)
class RunConfig:
    """One flowpro-fpo run."""

    env: str
    algo: str = "fpo"
    init: Path | None = None
    out: Path = Path("out/fpo")
    harness: HarnessArgs = field(default_factory=HarnessArgs)
    fpo: FpoArgs = field(default_factory=FpoArgs)
    ppo: PpoArgs = field(default_factory=PpoArgs)
    eval_every: int = 10
    """Evaluate every this many iterations (and after the last); 0 evaluates only at the end."""
    eval_episodes: int = 50
    eval_deterministic: bool = False
    """Evaluate the policy's mean / zero-noise action instead of sampling it."""
    save_every: int = 0
    """Checkpoint every this many iterations (0: only the final one)."""
    overwrite: bool = False
    threads: int = 1
    quiet: bool = False


@dataclass(frozen=True)
class RunSummary:
    out: Path
    env_steps: int
    iterations: int
    train_time_s: float
    steps_per_s: float
    final_eval: dict[str, Any]

    def text(self) -> str:
        ev = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in self.final_eval.items())
        ev = ev or "none (--eval-episodes 0)"
        return (f"flowpro-fpo: {self.iterations} iterations, {self.env_steps} environment steps in "
                f"{self.train_time_s:.1f} s ({self.steps_per_s:.0f} steps/s)\n  final evaluation: {ev}\n"
                f"  metrics {self.out / 'metrics.jsonl'}, policy {self.out / 'final' / 'policy'}, "
                f"plot {self.out / 'returns.png'}")


def field_docs(cls: type) -> dict[str, str]:
    """The docstrings under a dataclass's fields (the string literal that follows each annotation)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


SECTIONS = (("harness", HarnessArgs), ("fpo", FpoArgs), ("ppo", PpoArgs))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flowpro-fpo", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help="gridworld | sim | gym:ID (e.g. gym:Pendulum-v1)")
    p.add_argument("--algo", default="fpo", choices=("fpo", "ppo"), help="FPO (flow policy) or Gaussian PPO")
    p.add_argument("--init", type=Path, metavar="CKPT", help="start FPO from a flowpro checkpoint (flowpro-train)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output directory (default out/fpo/ENV-ALGO-seedS)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    p.add_argument("--eval-every", type=int, default=10, metavar="K",
                   help="evaluate every K iterations (0: at the end only)")
    p.add_argument("--eval-episodes", type=int, default=50, metavar="N", help="episodes per evaluation (default 50)")
    p.add_argument("--eval-deterministic", action="store_true",
                   help="evaluate the mean (PPO) / zero-noise (FPO) action instead of sampling")
    p.add_argument("--save-every", type=int, default=0, metavar="K", help="checkpoint every K iterations")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the networks are tiny)")
    p.add_argument("--sim-time-limit-s", type=float, metavar="S", help="sim: episode time limit (default 25 s)")
    p.add_argument("-q", "--quiet", action="store_true")
    seen: set[str] = set()
    shared = {f.name for f in fields(FpoArgs)} & {f.name for f in fields(PpoArgs)}
    for title, cls in SECTIONS:
        group = p.add_argument_group(f"{title} settings (defaults: the preset of --env, then {cls.__name__})")
        docs = field_docs(cls)
        for f in fields(cls):
            if f.name in seen:
                continue
            seen.add(f.name)
            flag = "--" + f.name.replace("_", "-")
            default = f.default
            doc = docs.get(f.name, "") + (" (Sets the PPO network's too.)" if f.name in shared else "")
            if isinstance(default, bool):
                group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=doc)
            elif f.name == "ratio":
                group.add_argument(flag, dest=f.name, choices=RATIOS, default=None, help=doc)
            else:
                group.add_argument(flag, dest=f.name, type=type(default), default=None, help=doc)
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """Dataclass defaults, then the --env preset, then the command line."""
    from flowpro_data.fpo.envs import parse_env

    spec = parse_env(args.env)
    preset = PRESETS[spec.kind]
    given = {k: v for k, v in vars(args).items() if v is not None}
    sections = {}
    try:
        for title, cls in SECTIONS:
            names = {f.name for f in fields(cls)}
            values = {**preset[title], **{k: v for k, v in given.items() if k in names}}
            sections[title] = cls(**values)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    harness = sections["harness"]
    out = args.out or Path("out/fpo") / f"{spec.label}-{args.algo}-seed{harness.seed}"
    return RunConfig(env=args.env, algo=args.algo, init=args.init, out=out, harness=harness, fpo=sections["fpo"],
                     ppo=sections["ppo"], eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                     eval_deterministic=args.eval_deterministic, save_every=args.save_every,
                     overwrite=args.overwrite, threads=args.threads, quiet=args.quiet)


def _prepare_out(cfg: RunConfig) -> None:
    metrics = cfg.out / "metrics.jsonl"
    if metrics.exists() and not cfg.overwrite:
        raise DatasetError(f"{cfg.out} already holds a run (metrics.jsonl); pass --overwrite to replace it")
    cfg.out.mkdir(parents=True, exist_ok=True)
    metrics.unlink(missing_ok=True)


def run(cfg: RunConfig, env_options: dict[str, Any] | None = None) -> RunSummary:
    """Train, evaluate, checkpoint and plot one run (see the module docstring of runio for the files)."""
    import torch

    from flowpro_data.fpo.envs import build_agent, parse_env
    from flowpro_data.fpo.runio import MetricsWriter, plot_returns, read_metrics, save_run_checkpoint

    torch.set_num_threads(cfg.threads)
    h = cfg.harness
    spec = parse_env(cfg.env)
    if spec.kind == "sim":
        from flowpro_data.fpo.envs import load_init_policy
        from flowpro_data.fpo.sim_env import sim_env_options

        if cfg.init is None or cfg.algo != "fpo":
            raise UsageError("--env sim fine-tunes a flowpro-train checkpoint: use --algo fpo --init CKPT")
        spec = spec.with_options(**sim_env_options(load_init_policy(cfg.init)), gamma=h.gamma)
    if env_options:
        spec = spec.with_options(**env_options)
    env_fn = spec.factory()
    torch.manual_seed(h.seed)
    generator = torch.Generator().manual_seed(h.seed)
    probe = env_fn()
    try:
        agent, critic = build_agent(cfg.algo, probe, cfg.fpo, cfg.ppo, generator, cfg.init, h.critic_hidden)
    finally:
        probe.close()
    _prepare_out(cfg)
    settings = {"env": cfg.env, "algo": cfg.algo, "init": str(cfg.init) if cfg.init else None,
                "env_options": env_options or {}, "harness": asdict(h),
                "fpo" if cfg.algo == "fpo" else "ppo": asdict(cfg.fpo if cfg.algo == "fpo" else cfg.ppo)}
    (cfg.out / "config.json").write_text(json.dumps(settings, indent=1, default=str))
    writer = MetricsWriter(cfg.out / "metrics.jsonl")
    envs = make_vector_env(env_fn, h.num_envs)
    trainer = Trainer(agent, critic, envs, h, generator)
    final_eval: dict[str, Any] = {}
    eval_seed = 10_000 + h.seed

    def do_eval() -> dict[str, Any]:
        if cfg.eval_episodes < 1:
            return {}
        t0 = time.perf_counter()
        res = evaluate(agent, env_fn, cfg.eval_episodes, eval_seed, deterministic=cfg.eval_deterministic)
        rec = {"kind": "eval", "iteration": trainer.iteration, "env_steps": trainer.env_steps, **res.summary(),
               "eval_s": time.perf_counter() - t0}
        writer.write(rec)
        return rec

    try:
        if cfg.eval_every > 0:
            do_eval()
        last: dict[str, Any] = {}
        for it in progress(range(h.iterations), desc=f"{cfg.algo} {spec.label}", unit="iter",
                           disable=True if cfg.quiet else None):
            last = {"kind": "train", **trainer.iterate()}
            writer.write(last)
            log.debug("iteration %d: %s", it + 1, last)
            is_last = it + 1 == h.iterations
            if is_last or (cfg.eval_every > 0 and (it + 1) % cfg.eval_every == 0):
                final_eval = do_eval()
            state = {"env_steps": trainer.env_steps, "iteration": trainer.iteration, **settings,
                     "last_metrics": last}
            if cfg.save_every > 0 and (it + 1) % cfg.save_every == 0 and not is_last:
                save_run_checkpoint(cfg.out / "checkpoints" / f"step-{trainer.env_steps:09d}", agent, critic, state)
        save_run_checkpoint(cfg.out / "final", agent, critic,
                            {"env_steps": trainer.env_steps, "iteration": trainer.iteration, **settings,
                             "last_metrics": last, "final_eval": final_eval})
    finally:
        writer.close()
        envs.close()
    plot_returns(read_metrics(cfg.out / "metrics.jsonl"), cfg.out / "returns.png",
                 f"{cfg.algo.upper()} on {spec.label} (seed {h.seed})")
    sps = trainer.env_steps / trainer.train_time_s if trainer.train_time_s > 0 else float("nan")
    final = {k: v for k, v in final_eval.items() if k.startswith("eval_") and k != "eval_s"}
    return RunSummary(cfg.out, trainer.env_steps, trainer.iteration, trainer.train_time_s, sps, final)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(quiet=args.quiet)
    try:
        cfg = config_from_args(args)
        env_options = {"time_limit_s": args.sim_time_limit_s} if args.sim_time_limit_s is not None else None
        if env_options and args.env != "sim":
            raise UsageError("--sim-time-limit-s applies to --env sim only")
        summary = run(cfg, env_options)
    except FlowproError as exc:
        print(f"flowpro-fpo: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
