"""Latency of the local parser and the cost of fine-tuning it (``cerlla bench parse``)."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import cast

import numpy as np
import torch

from cerlla.domain.attributes import ATTRIBUTES
from cerlla.domain.tasks import TASKS
from cerlla.parser.llm import LocalModel
from cerlla.parser.parsers import FinetunedParser
from cerlla.parser.store import ExampleStore
from cerlla.timing import median_seconds


def bench_parse(beam: int = 10, repeats: int = 10, run: str | None = None, finetune_repeats: int = 5,
                progress: Callable[[str], None] = print) -> dict:
    """Median and largest seconds of a beam of ``beam`` candidates (constrained sampling) and median
    seconds of a greedy parse, over ``repeats`` paper tasks, with :func:`bench_finetune` of the same
    model (each cost measured ``finetune_repeats`` times): the untouched one, or the fine-tuned
    parser of the ``cerlla learn`` run ``run``, then :func:`bench_run_parse` of that run."""
    llm = LocalModel(progress=progress, path=Path(run) / "parser" if run else None)
    parser = FinetunedParser(llm, ExampleStore())
    instructions = [TASKS[i].instruction for i in range(0, len(TASKS), max(1, len(TASKS) // repeats))][:repeats]
    parser.propose(instructions[0], beam, 1.0)                         # compile the grammar, warm up
    beams, greedy = [], []
    for instruction in instructions:
        start = time.perf_counter()
        parser.propose(instruction, beam, 1.0)
        beams.append(time.perf_counter() - start)
        start = time.perf_counter()
        parser.greedy([instruction])
        greedy.append(time.perf_counter() - start)
    result = {"beam": beam, "beam_median_s": round(float(np.median(beams)), 3),
              "beam_max_s": round(max(beams), 3), "greedy_median_s": round(float(np.median(greedy)), 3),
              "instructions": len(instructions), "threads": torch.get_num_threads()}
    result.update(bench_finetune(llm, repeats=finetune_repeats))
    if run:
        del llm, parser
        result.update(bench_run_parse(run, beam, repeats))
    return result


def bench_run_parse(run: str | Path, beam: int = 10, repeats: int = 10) -> dict:
    """Seconds of ``cerlla parse`` on sentences the run ``run`` never verified (the extended
    family's, spread over it), each with its confidence beam of ``beam`` samples, as the command
    parses them: the run's T=0 parse (its analogy or grounded reading where it has one).  The first
    parse in a process also builds the store's analogies and learns their constituents, a one-time
    cost: ``run_first_parse_s``; then the median and largest of ``repeats`` more.  The model's
    loading is not timed."""
    from cerlla.domain.families import family_tasks
    from cerlla.parser.run import load_run_parser

    parser, wvf = load_run_parser(run)
    unseen = [t.instruction for t in family_tasks("extended") if t.instruction not in parser.store.examples]
    if not unseen:
        raise ValueError(f"{run}: its store holds every sentence of the extended family; none is left unseen to time")
    chosen = unseen[::max(1, len(unseen) // (repeats + 1))][:repeats + 1]

    def seconds(instruction: str) -> float:
        start = time.perf_counter()
        parser.parse([instruction], wvf, beam=beam)
        return time.perf_counter() - start

    first = seconds(chosen[0])
    rest = [seconds(instruction) for instruction in chosen[1:]] or [first]
    return {"run_first_parse_s": round(first, 3), "run_parse_median_s": round(float(np.median(rest)), 3),
            "run_parse_max_s": round(max(rest), 3), "run_parse_sentences": len(chosen)}


def bench_finetune(llm, layers: int = 6, repeats: int = 5) -> dict:
    """Median seconds of one fine-tuning step (batch of 8 task pairs, the top ``layers`` blocks
    trained) the cached way and through transformers' whole model, and of the reproduce check on
    16 pairs as one teacher-forced pass and as greedy decoding.  The weights are restored after."""
    symbol = {a: f"Symbol_{i}" for i, a in enumerate(ATTRIBUTES)}
    pairs = [(t.instruction, re.sub(r"\w+", lambda m: symbol.get(m.group(), m.group()),
                                    cast(str, t.expression)))       # every paper task has its expression
             for t in TASKS[::10]][:16]
    saved = {k: v.clone() for k, v in llm.model.state_dict().items()}
    parser = FinetunedParser(llm, ExampleStore(), layers=layers)
    batch = pairs[:8]

    def timed(step) -> float:                                      # the warm-up fills the trunk cache
        return round(median_seconds(step, repeats), 3)

    def cached_step():
        logits, targets, _ = parser.target_logits(batch)
        loss = torch.nn.functional.cross_entropy(logits, targets)
        loss.backward()
        parser.optimizer.zero_grad(set_to_none=True)

    def whole_model_step():
        ids, mask, labels = parser.padded_batch(batch)
        llm.model(input_ids=ids, attention_mask=mask, labels=labels).loss.backward()
        parser.optimizer.zero_grad(set_to_none=True)

    result = {"finetune_layers": layers, "finetune_step_cached_s": timed(cached_step),
              "finetune_step_whole_model_s": timed(whole_model_step),
              "check_16_teacher_forced_s": timed(lambda: parser.reproduces(pairs)),
              "check_16_greedy_decoding_s": timed(lambda: parser.greedy([i for i, _ in pairs]))}
    llm.model.load_state_dict(saved)
    for weight in llm.model.parameters():
        weight.requires_grad_(True)
    return result
