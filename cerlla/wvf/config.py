"""The WVF pretrainer's settings (``cerlla pretrain``), apart from the torch modules: the command
line reads and checks them before any model loads."""

from __future__ import annotations

from dataclasses import dataclass

from cerlla.config import LoopConfig, arg
from cerlla.env.layout import WRONG_REWARD


@dataclass
class PretrainConfig(LoopConfig):
    """Pretrain the min and max task world value functions (DQN, all-goal targets)."""

    steps: int = arg(50_000, "environment steps of experience")
    seed: int = arg(0, "random seed (also draws the hidden symbol-to-attribute map)")
    out: str = arg("runs/wvf", "run directory: checkpoints, log.csv, curve.png")
    num_envs: int = arg(64, "rooms stepped together")
    steps_per_update: int = arg(8, "environment steps per gradient update")
    batch_size: int = arg(256, "transitions per gradient update")
    lr: float = arg(5e-4, "Adam learning rate")
    gamma: float = arg(0.9, "discount")
    penalty: float = arg(-2.0, "r-bar_MIN: reward for ending at a goal other than the intended one; "
                               "safe below the never-ending return -0.1/(1-gamma) (-1 at gamma 0.9)")
    min_reward: float = arg(WRONG_REWARD, "r_MIN: the min task's reward for a pickup (0: the environment's for a "
                                          "wrong object; -1: no composed task prefers a near wrong object to a far right one)")
    buffer_size: int = arg(200_000, "replay capacity, transitions")
    pickup_fraction: float = arg(0.25, "share of each batch drawn from pickup transitions")
    hit_weight: float = arg(8.0, "loss weight of the picked goal's entries, against the 17 penalty entries beside them")
    identity_weight: float = arg(1.0, "weight of the object-identity loss on the cells a step changed")
    lookahead: int = arg(8, "k of the k-step lower bound on every goal's target (0: off)")
    augment: bool = arg(True, "show each sampled transition under a random one of the room's 8 symmetries")
    channels: int = arg(32, "convolution channels")
    hidden: int = arg(256, "hidden units of the value MLPs")
    epsilon_decay_steps: int = arg(50_000, "environment steps over which epsilon decays linearly")
    eval_episodes: int = arg(1000, "episodes per basis task at each evaluation (1,000: the target's measure, ~5 s)")
    checkpoint_every: int = arg(12_500, "environment steps between checkpoints")
