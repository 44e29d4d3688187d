"""The learners ``mad train --algo`` knows: their config class, trainer class and preset folder."""

from __future__ import annotations

from dataclasses import dataclass

from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.algos.mad_on_policy import MADPPOTrainConfig, MADPPOTrainer, MADSHACTrainConfig, MADSHACTrainer
from mad.algos.ppo_trainer import PPOTrainConfig, PPOTrainer
from mad.algos.shac_trainer import SHACTrainConfig, SHACTrainer


@dataclass(frozen=True)
class Algorithm:
    config: type
    trainer: type
    presets: str  # folder of mad/configs holding this algorithm's tiny / cpu / paper presets


ALGORITHMS = {
    "mad-dreamer": Algorithm(DreamerTrainConfig, DreamerTrainer, "mad-dreamer"),
    "dreamer": Algorithm(DreamerTrainConfig, DreamerTrainer, "dreamer"),
    "ppo": Algorithm(PPOTrainConfig, PPOTrainer, "ppo"),
    "shac": Algorithm(SHACTrainConfig, SHACTrainer, "shac"),
    "mad-ppo": Algorithm(MADPPOTrainConfig, MADPPOTrainer, "mad-ppo"),
    "mad-shac": Algorithm(MADSHACTrainConfig, MADSHACTrainer, "mad-shac"),
}
