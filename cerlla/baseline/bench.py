"""Cost of the baseline agent's learner update and acting step (``cerlla bench baseline``)."""

from __future__ import annotations

import tempfile

import torch

from cerlla.baseline.train import BaselineConfig, BaselineTrainer
from cerlla.timing import median_seconds


def bench_updates(encoder: str = "gru", channels: int = 32, updates: int = 30, seed: int = 0,
                  view: str = "room") -> dict:
    """Median milliseconds of one learner update (:meth:`BaselineTrainer.update`, batch 64) and of
    one acting step of the 16 rooms (:meth:`BaselineTrainer.collect`; its 64 timed steps fill the
    replay); nothing is written."""
    with tempfile.TemporaryDirectory() as out:
        trainer = BaselineTrainer(BaselineConfig(encoder=encoder, channels=channels, seed=seed, out=out, view=view))
        collect_ms = round(1000 * median_seconds(trainer.collect, 64, warm_up=False), 2)
        return {"encoder": encoder, "channels": channels, "view": view, "batch": trainer.cfg.batch_size,
                "update_ms": round(1000 * median_seconds(trainer.update, updates), 2), "collect_ms": collect_ms,
                "num_envs": trainer.cfg.num_envs, "threads": torch.get_num_threads()}
