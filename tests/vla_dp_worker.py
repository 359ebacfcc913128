"""One process of the VLA data-parallel test (tests/train/test_vla_train.py): ``vla_offline_round`` on a tiny
pi0 under ``accelerate launch`` (or alone). Arguments: DATASET INIT OUT."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tiny_pi, as conftest.py does for the tests

import tiny_pi

from flowpro_data.train.distributed import setup
from flowpro_data.train.loop import LoopConfig
from flowpro_data.train.trainer import TrainConfig
from flowpro_data.train.vla_train import vla_offline_round

TRAIN = TrainConfig(method="rpro", steps=3, batch_size=4, k_draws=2, warmup_steps=1, seed=5)


def main(dataset: str, init: str, out: str) -> None:
    cfg = LoopConfig(out=Path(out), dataset=Path(dataset), pairs_round=1, init=Path(init), policy="lerobot:pi0",
                     train=TRAIN)
    vla_offline_round(cfg, dist=setup(), echo=lambda _m: None, policy_class=tiny_pi.TinyPI0Policy)


if __name__ == "__main__":
    main(*sys.argv[1:4])
