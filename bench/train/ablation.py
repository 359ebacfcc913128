"""The paper's comparison in our simulator: SFT, DAgger, DPO, DPO+SFT, PRO (no SFT) and RPRO.

Protocol (every method gets the same data budget):
1. per seed, one round 0 shared by all methods: expert demonstrations -> SFT checkpoint (evaluated);
2. beta sweep on a validation seed that is not a reported seed: every preference method, every beta in
   --betas, --sweep-rounds rounds; the beta with the best final success (ID + OOD, ties -> smaller beta)
   is kept per method;
3. per reported seed and method: --rounds rounds of roll out (same placements for every method) ->
   ingest -> pairs -> train -> evaluate (same evaluation placements for every method);
4. a table of final success (mean and std over seeds), a one-sided Cochran-Mantel-Haenszel test of RPRO
   against each baseline (strata = seeds; Bonferroni over the baselines, per split), the sweep table,
   training throughput per method, and a plot.

    .venv/bin/python -m bench.train.ablation                 # the defaults below (about an hour on 2 cores)
    .venv/bin/python -m bench.train.ablation --help

Runs are independent processes (--jobs at a time, one torch thread each); every run resumes, so an
interrupted ablation continues where it stopped. Results: <out>/results.json, results.md, ablation.png.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from flowpro_data.cli_config import ConfigParser, comma_separated, option
from flowpro_data.train.loop import LoopConfig, round_dir
from flowpro_data.train.objective import METHODS, PREFERENCE_METHODS, LossWeights
from flowpro_data.train.stats import cmh_one_sided
from flowpro_data.train.trainer import TrainConfig

ROOT = Path(__file__).resolve().parents[2]
"""The repository root (where bench/_work/ and the results live)."""


def _ints(default: tuple[int, ...]) -> Any:
    return option(default, parse=comma_separated(int), metavar="N,N,...")


@dataclass(frozen=True)
class AblationArgs:
    """Scale of the ablation (defaults sized for 2 CPU cores; the paper's is far larger)."""

    out: Path = ROOT / "bench" / "_work" / "ablation"
    """Where the runs, results.json and the tables go."""
    seeds: tuple[int, ...] = _ints((0, 1, 2))
    """Reported seeds (default 0,1,2)."""
    validation_seed: int = 100
    """The seed of the beta sweep (not a reported seed)."""
    methods: tuple[str, ...] = option(METHODS, parse=comma_separated(str), metavar="M,M,...")
    """Methods to compare (default: every method of objective.METHOD_TABLE)."""
    betas: tuple[float, ...] = option((1.0, 10.0, 100.0, 360.0, 3600.0, 36000.0), parse=comma_separated(float),
                                      metavar="B,B,...")
    """betas of the sweep. Our beta is the paper's divided by H x A = 360 (a mean over the chunk's entries
    against its sum): the default grid is the old 1, 10, 100 and the same values in the paper's units
    (x 360)."""
    sweep_rounds: int = 1
    """Rounds of each sweep run."""
    rounds: int = 3
    """Rounds of each reported run."""
    expert_episodes: int = 40
    """Demonstrations for round 0."""
    rollout_episodes: int = 10
    """Policy rollouts per round."""
    eval_episodes: int = 20
    """Evaluation episodes per split after every round."""
    sft_steps: int = 4000
    """Steps of round 0 (SFT)."""
    round_steps: int = 600
    """Steps of every later round."""
    batch_size: int = 64
    """Global batch."""
    stride: int = 2
    """Pair every stride-th state."""
    jobs: int = 2
    """Runs at a time (one process and one torch thread each)."""


def parse_args(argv: list[str] | None = None) -> AblationArgs:
    return ConfigParser(AblationArgs, prog="python -m bench.train.ablation", description=__doc__).parse(argv)[0]


def _run(cfg: LoopConfig) -> dict[str, Any]:
    """One run in its own process: one torch thread, output to <out>/log.txt."""
    import torch

    from flowpro_data.train.loop import SimLoop

    torch.set_num_threads(1)
    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(cfg.out / "log.txt", "a") as log:
        records = SimLoop(cfg, echo=lambda m: print(m, file=log, flush=True)).run()
    return {"out": str(cfg.out), "seconds": time.perf_counter() - t0, "records": [asdict(r) for r in records]}


def _parallel(cfgs: list[LoopConfig], jobs: int) -> list[dict[str, Any]]:
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        return list(pool.map(_run, cfgs))


def _score(record: dict[str, Any]) -> tuple[int, int]:
    by = {e["split"]: e for e in record["evals"]}
    return by["id"]["successes"], by["ood"]["successes"]


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    t0 = time.perf_counter()
    common = {"expert_episodes": a.expert_episodes, "rollout_episodes": a.rollout_episodes,
              "eval_episodes": a.eval_episodes, "sft_steps": a.sft_steps, "stride": a.stride, "workers": 1}

    def training(method: str, beta: float | None = None) -> TrainConfig:
        weights = LossWeights() if beta is None else LossWeights(beta=beta)
        return TrainConfig(method=method, steps=a.round_steps, batch_size=a.batch_size, weights=weights)

    seeds = (a.validation_seed, *a.seeds)
    print(f"[1/3] round 0 (SFT) for seeds {', '.join(map(str, seeds))}")
    bases = _parallel([LoopConfig(out=a.out / f"seed-{s}" / "base", train=training("sft"), rounds=0, seed=s, **common)
                       for s in seeds], a.jobs)
    base_of = {s: a.out / f"seed-{s}" / "base" for s in seeds}

    def from_base(s: int, **kw: Any) -> LoopConfig:
        b = round_dir(base_of[s], 0)
        return LoopConfig(seed=s, init=b / "checkpoint", sft_dataset=b / "dataset", **common, **kw)

    sweep_methods = [m for m in a.methods if m in PREFERENCE_METHODS]
    print(f"[2/3] beta sweep on validation seed {a.validation_seed}: {', '.join(sweep_methods)} x "
          f"beta {', '.join(map(str, a.betas))}")
    sweep_cfgs = [from_base(a.validation_seed, out=a.out / "sweep" / f"{m}-beta{b:g}", train=training(m, b),
                            rounds=a.sweep_rounds) for m in sweep_methods for b in a.betas]
    sweep = _parallel(sweep_cfgs, a.jobs)
    sweep_table: dict[str, dict[str, tuple[int, int]]] = {}
    for cfg, res in zip(sweep_cfgs, sweep, strict=True):
        sweep_table.setdefault(cfg.method, {})[f"{cfg.train.weights.beta:g}"] = _score(res["records"][-1])
    chosen = {m: float(max(sorted(t, key=float), key=lambda b, t=t: sum(t[b]))) for m, t in sweep_table.items()}
    print("      chosen beta: " + ", ".join(f"{m} {b:g}" for m, b in chosen.items()))
    print(f"[3/3] {len(a.methods)} methods x seeds {', '.join(map(str, a.seeds))} x {a.rounds} rounds")
    main_cfgs = [from_base(s, out=a.out / f"seed-{s}" / m, train=training(m, chosen.get(m)), rounds=a.rounds)
                 for s in a.seeds for m in a.methods]
    runs = _parallel(main_cfgs, a.jobs)
    results = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(a).items()},
               "sweep": sweep_table, "chosen_beta": chosen,
               "base": {str(s): r["records"][0]["evals"] for s, r in zip(seeds, bases, strict=True)},
               "runs": [{"seed": c.seed, "method": c.method, "beta": c.train.weights.beta, **r}
                        for c, r in zip(main_cfgs, runs, strict=True)],
               "seconds": time.perf_counter() - t0}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "results.json").write_text(json.dumps(results, indent=1))
    report = render(results, a)
    (a.out / "results.md").write_text(report)
    plot(results, a, a.out / "ablation.png")
    print(report)
    return 0


def _final(run: dict[str, Any], split: str) -> tuple[int, int]:
    e = {x["split"]: x for x in run["records"][-1]["evals"]}[split]
    return int(e["successes"]), int(e["n"])


def render(results: dict[str, Any], a: AblationArgs) -> str:
    """Markdown: final success per method, CMH tests, the sweep, throughput."""
    runs = results["runs"]
    lines = [f"Final success after {a.rounds} rounds ({a.eval_episodes} evaluation episodes per split and seed, "
             f"seeds {', '.join(map(str, a.seeds))}; mean ± std over seeds, %)", "",
             "| method | beta | ID | OOD | train tuples/s |", "|---|---|---|---|---|"]
    base_id = [_base(results, s, "id") for s in a.seeds]
    base_ood = [_base(results, s, "ood") for s in a.seeds]
    lines.append(f"| SFT round 0 (shared) | - | {_mean_std(base_id)} | {_mean_std(base_ood)} | - |")
    for m in a.methods:
        mine = [r for r in runs if r["method"] == m]
        rates = {sp: [100 * _final(r, sp)[0] / _final(r, sp)[1] for r in mine] for sp in ("id", "ood")}
        tps = [rec["tuples_per_s"] for r in mine for rec in r["records"] if rec["tuples_per_s"]]
        beta = f"{mine[0]['beta']:g}" if m in PREFERENCE_METHODS else "-"
        lines.append(f"| {m} | {beta} | {_mean_std(rates['id'])} | {_mean_std(rates['ood'])} | "
                     f"{statistics.mean(tps) if tps else 0:.0f} |")
    if "rpro" in a.methods:
        baselines = [m for m in a.methods if m != "rpro"]
        lines += ["", f"One-sided CMH test, RPRO > baseline (strata = seeds; Bonferroni x{len(baselines)} per split)",
                  "", "| baseline | split | Z | p | p (Bonferroni) |", "|---|---|---|---|---|"]
        for m in baselines:
            for split in ("id", "ood"):
                ours = [_final(r, split) for s in a.seeds for r in runs if r["method"] == "rpro" and r["seed"] == s]
                theirs = [_final(r, split) for s in a.seeds for r in runs if r["method"] == m and r["seed"] == s]
                z, p = cmh_one_sided([x[0] for x in ours], [x[1] for x in ours], [x[0] for x in theirs],
                                     [x[1] for x in theirs])
                lines.append(f"| {m} | {split} | {z:.2f} | {p:.3f} | {min(1.0, p * len(baselines)):.3f} |")
    lines += ["", f"beta sweep on validation seed {a.validation_seed} ({a.sweep_rounds} round(s); final successes "
              f"ID / OOD out of {a.eval_episodes} each)", "",
              "| method | " + " | ".join(f"beta {b:g}" for b in a.betas) + " | chosen |",
              "|---|" + "---|" * (len(a.betas) + 1)]
    for m, t in results["sweep"].items():
        lines.append(f"| {m} | " + " | ".join(f"{t[f'{b:g}'][0]} / {t[f'{b:g}'][1]}" for b in a.betas)
                     + f" | {results['chosen_beta'][m]:g} |")
    lines += ["", f"wall time {results['seconds'] / 60:.0f} min"]
    return "\n".join(lines) + "\n"


def _base(results: dict[str, Any], seed: int, split: str) -> float:
    e = {x["split"]: x for x in results["base"][str(seed)]}[split]
    return 100 * e["successes"] / e["n"]


def _mean_std(xs: list[float]) -> str:
    if not xs:
        return "-"
    return f"{statistics.mean(xs):.1f} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:.1f}"


def plot(results: dict[str, Any], a: AblationArgs, png: Path) -> None:
    """Success per round (mean over seeds) for every method, in- and out-of-distribution."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, split in zip(axes, ("id", "ood"), strict=True):
        for m in a.methods:
            mine = [r for r in results["runs"] if r["method"] == m]
            curve = [statistics.mean(_base(results, r["seed"], split) for r in mine)]
            for k in range(a.rounds):
                vals = []
                for r in mine:
                    e = {x["split"]: x for x in r["records"][k]["evals"]}[split]
                    vals.append(100 * e["successes"] / e["n"])
                curve.append(statistics.mean(vals))
            ax.plot(range(a.rounds + 1), curve, marker="o", label=m)
        ax.set(title=f"{'in' if split == 'id' else 'out-of'}-distribution", xlabel="round", ylabel="success %")
        ax.set_xticks(range(a.rounds + 1))
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

