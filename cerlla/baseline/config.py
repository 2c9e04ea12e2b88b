"""The baseline trainer's settings (``cerlla train-baseline``), apart from the torch modules: the
command line reads and checks them before any model loads."""

from __future__ import annotations

from dataclasses import dataclass

from cerlla.baseline import ENCODERS, VIEWS
from cerlla.config import LoopConfig, arg
from cerlla.domain.families import SPLITS


@dataclass
class BaselineConfig(LoopConfig):
    """Train a baseline agent (BabyAI network, DQN) on the tasks from the task reward alone."""

    encoder: str = arg("gru", "instruction encoder: 'gru' (Baseline) or 'mpnet' (LM Baseline, frozen)",
                       choices=ENCODERS)
    family: str = arg("paper", "task family: 'paper', 'extended' or a JSON/JSONL task file (as `cerlla learn`)")
    loop_guard: bool = arg(True, "act through the loop guard at evaluation (as the WVF agents; "
                                 "--no-loop-guard: plain greedy)")
    tasks: str = arg("all", "train on every task of the family, on a seeded half (evaluated on both halves), or on "
                            "the train half of an extended-family split (forms, words, random)",
                     choices=SPLITS)
    task_ids: str | None = arg(None, "comma-separated task numbers (`cerlla tasks`) to train and evaluate on "
                                        "instead (e.g. a sanity check on a few tasks)")
    steps: int = arg(200_000, "environment steps of experience")
    seed: int = arg(0, "random seed (also the half split, as in `cerlla learn`)")
    out: str = arg("runs/baseline", "run directory: checkpoints, log.csv, curve.png")
    view: str = arg("room", "what the network sees: 'room' (the paper's frame, from above) or 'egocentric' "
                            "(the same tiles moved so the agent stands in the centre facing up, as BabyAI's agent "
                            "sees the world)", choices=VIEWS)
    channels: int = arg(128, "channels of every convolution (BabyAI: 128; 32 makes an update ~10x cheaper on a CPU)")
    num_envs: int = arg(16, "rooms stepped together")
    steps_per_update: int = arg(4, "environment steps per gradient update")
    batch_size: int = arg(64, "transitions per gradient update")
    lr: float = arg(2.5e-4, "Adam learning rate")
    gamma: float = arg(0.9, "discount (as the WVFs)")
    buffer_size: int = arg(100_000, "replay capacity, transitions")
