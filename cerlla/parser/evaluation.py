"""Temperature-0 evaluation of a parser on sets of tasks, with the oracle on the same layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cerlla.domain.families import split_tasks
from cerlla.domain.tasks import Task
from cerlla.parser.run import load_run_parser, run_config
from cerlla.parser.search import parse_or_none
from cerlla.steps import StepCounter

EVAL_SEED = 50_000
"""The evaluations' layouts come from ``EVAL_SEED + seed``: apart from every validation's."""


def evaluate_parser(parser, wvf, sets: dict[str, list[Task]], episodes: int, seed: int, counter: StepCounter,
                    loop_guard: bool = True, rates: dict[str, float] | None = None) -> dict:
    """``{set: {"eval_mean", "oracle_mean", "parses", "success"}}``: ``parser``'s T=0 parse of every
    task of each (non-empty) set, composed through ``wvf``, ``episodes`` episodes each, and the
    oracle on the same layouts (steps counted as ``eval`` and ``eval_oracle``).

    ``rates``: success rates already measured with these ``episodes``, ``seed``, ``loop_guard``
    and ``wvf``, by instruction and :func:`~cerlla.wvf.compose.composition_key` (filled in here).
    A task's episodes do not depend on the rest of the batch, so a parse that composes as one
    measured before (the same parse as at the last evaluation, or the oracle's own) costs no step.
    """
    from cerlla.wvf.compose import composition_key
    from cerlla.wvf.evaluate import rollout_success

    rates = {} if rates is None else rates

    def measure(tasks: list[Task], trees: list, purpose: str) -> np.ndarray:
        keys = [None if tree is None else f"{task.instruction}\t{composition_key(tree, wvf.basis)}"
                for task, tree in zip(tasks, trees)]
        first: dict[str, int] = {}
        for i, key in enumerate(keys):
            if key is not None and key not in rates:
                first.setdefault(key, i)
        new = list(first.values())
        measured = rollout_success(wvf.q_values, [tasks[i] for i in new], [trees[i] for i in new], episodes,
                                   seed, counter, purpose, wvf.basis, loop_guard)
        rates.update({key: float(r) for key, r in zip((keys[i] for i in new), measured) if key is not None})
        return np.array([0.0 if key is None else rates[key] for key in keys])

    result = {}
    for name, tasks in sets.items():
        if not tasks:
            continue
        parses = parser.greedy([t.instruction for t in tasks])
        oracle = measure(tasks, [t.tree for t in tasks], "eval_oracle")
        success = measure(tasks, [parse_or_none(p) for p in parses], "eval")
        result[name] = {"eval_mean": float(success.mean()), "oracle_mean": float(oracle.mean()),
                        "parses": dict(zip([t.instruction for t in tasks], parses)),
                        "success": dict(zip([t.instruction for t in tasks], success.tolist()))}
    return result


def evaluate_run(run_dir: str | Path, episodes: int, seed: int, loop_guard: bool = True,
                 family: str | None = None, t0_parse: str = "run") -> dict:
    """A learning run's parser (:func:`load_run_parser`, its ``t0_parse``) evaluated as :func:`evaluate_parser` on its
    training and held-out tasks, or on every task of ``family``."""
    cfg = run_config(run_dir)
    run_parser, wvf = load_run_parser(run_dir, t0_parse)
    if family is not None:
        from cerlla.domain.families import family_tasks

        sets = {"tasks": family_tasks(family)}
    else:
        train, held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed, cfg.task_ids)
        sets = {"train": train, "held_out": held_out}
    return evaluate_parser(run_parser.parser, wvf, sets, episodes, seed, StepCounter(), loop_guard)
