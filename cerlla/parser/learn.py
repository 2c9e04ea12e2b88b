"""The CERLLA learning loop: a parser that learns to write WVF expressions from rollouts alone.

Each learning episode draws a task from the training set, asks the parser for
a beam of candidate expressions at temperature 1, composes each into a WVF
and runs it; a candidate that succeeds in at least 92 of 100 episodes (48 of
50 in the ``cerlla`` protocol) becomes a verified example (the shorter expression wins for an instruction).  Every
environment step counts (``validate`` in the step counter); the periodic
temperature-0 evaluation on all tasks of the set is counted apart (``eval``).

Protocols:

- ``paper``: Table 3's prompt with BM25-retrieved examples, every candidate
  rolled out 100 times.
- ``cerlla`` (the default, local model): the model is fine-tuned on the
  verified examples, decoding is grammar-constrained, and no step is wasted:
  candidates whose goal set equals one already tried for the task are dropped
  (the goal set is read off the composed WVF's values over its 18 goals, with
  no colour or type name attached), candidates no shorter than the stored example are skipped,
  candidates run shortest first until one passes, and each stops as soon as
  its verdict is decided.  On top of those: a curriculum (unsolved tasks with
  the fewest words and attempts first), the model's temperature-0 parse as
  the first candidate, each symbol that no verified example uses yet among an
  unsolved task's candidates (the grammar's shortest expressions: they find
  what a symbol means far sooner than samples from a model that does not know
  yet), and the two symbols the verified examples tie to the instruction's
  words (``ExampleStore.associated_symbols``: "red" and "key" for "a key that
  is not red") joined by & and | with and without ~, before the model has
  learnt to say so; for a task with exactly one word that no verified
  instruction holds (or one stuck for a few episodes), each unused symbol
  joined with those (``atom_pairs``: "key" in "a red key" is learnt there).
  Each addition has its own ``--no-...`` switch.

Verification (``verify``): by default (``goals``, since 2026-12-18) an instruction's goal set is
settled goal by goal: rewards are deterministic, so each episode's picked goal (a WVF goal output,
by index) and reward rule candidates in or out for good, episodes are sent to the goals still
disputed among the possible candidates, and the one left (shortest) is kept once it also wins its
own episodes (:meth:`Learner.verified_by_goals`).  ``rollouts`` is the success-rate test above,
with the additions below that act on it (``dedupe``, ``sequential``, ``challenge``).

Shortest first favours expressions that mostly work ("a key" for "a key or a
green object" wins 95 of 100, the right one 99).  So the candidate that passes
is challenged (``--challenge``): the beam's untried candidates play its very
episodes (those it lost first), and one that loses fewer of them replaces it.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import asdict, replace
from functools import partial
from itertools import islice
from pathlib import Path

import numpy as np
import torch

from cerlla.config import use_bf16
from cerlla.domain.expression import SYMBOLS, Expr, length, parse
from cerlla.domain.families import split_tasks
from cerlla.domain.tasks import Task
from cerlla.io import check_run_dir, failpoint, file_digest, moved_with_run, start_run_dir
from cerlla.parser.evaluation import EVAL_SEED, evaluate_parser
from cerlla.parser.goals import GoalLabels, destinations, disputed, own_episodes_needed
from cerlla.parser.grounding import GroundedParser, named_symbols
from cerlla.parser.parsers import FinetunedParser, InContextParser
from cerlla.parser.protocol import (
    CHALLENGERS,
    GOAL_CONFIRM,
    LEGACY_SETTINGS,
    PATH_SETTINGS,
    RESUME_KEYS,
    STUCK_ATTEMPTS,
    LearnConfig,
    absolute_paths,
)
from cerlla.parser.run import (
    LOG_FIELDS,
    LOG_FILE,
    PARSER_DIR,
    PARSER_WEIGHTS,
    RUN_FILES,
    STATE_FILE,
    STORE_FILE,
    parser_dir,
    plot_learning,
    read_state,
)
from cerlla.parser.search import MAX_LEAVES, SEARCH_POOL, SEARCH_WIDTH, grammar_search, parse_or_none
from cerlla.parser.spelling import in_sentence_order, spellings
from cerlla.parser.store import Example, ExampleStore
from cerlla.parser.vouching import WordRecord
from cerlla.progress import Heartbeat
from cerlla.steps import StepCounter

REFIT_CHECKS = 15
"""Stored pairs, besides the newest, whose greedy parse must come back right after a fine-tune."""
CONSOLIDATE_ROUNDS = 8
"""Most fine-tunes on the stored pairs the greedy parse misses before an evaluation (:meth:`Learner.consolidate`)."""
PROGRESS_EVERY = 15.0
"""Most seconds between two progress lines (the heartbeat fills the gaps)."""
STALLED_EPISODES = 50
"""Learning episodes in a row without a valid candidate (no step taken) that end a run."""


class Learner:
    """The loop, its parser, its store and its evaluation (see the module docstring)."""

    def __init__(self, cfg: LearnConfig, progress=print, llm=None):
        """``llm``: an already loaded language model to use instead of loading ``cfg.llm``."""
        from cerlla.parser.llm import LocalModel, make_model
        from cerlla.wvf.checkpoint import load_wvf

        cfg.refuse_conflicts()
        self.cfg = cfg.effective()
        assert self.cfg.threshold is not None and self.cfg.rollouts is not None   # effective() sets both
        self.threshold: float = self.cfg.threshold
        self.rollouts: int = self.cfg.rollouts
        self.out = Path(cfg.out)
        self.beat = Heartbeat(progress, self.status, PROGRESS_EVERY)
        self.progress = self.beat.line
        self.activity = "starting"
        """What the loop is doing now (the heartbeat's status says it)."""
        self.started = (time.perf_counter(), 0, 0)
        """``(perf_counter, validation steps, tasks solved)`` when this process's :meth:`run` began (steps/s, ETA)."""
        check_run_dir(self.out, RUN_FILES, cfg.resume, cfg.overwrite)   # every check before any file is touched
        state = read_state(self.out / STATE_FILE) if cfg.resume and (self.out / STATE_FILE).exists() else None
        if state is not None:                              # and before the model loads
            saved = moved_with_run({**asdict(LearnConfig().effective()), **LEGACY_SETTINGS, **state["config"]},
                                   PATH_SETTINGS, self.out)
            saved.update(absolute_paths(saved))
            differ = [k for k in RESUME_KEYS if saved.get(k) != getattr(self.cfg, k)]
            if differ:
                raise ValueError(f"--resume: {self.out} was started with other settings: " + ", ".join(
                    f"--{k.replace('_', '-')} {saved.get(k)} (now {getattr(self.cfg, k)})" for k in differ))
        if cfg.start_from and state is None:
            if Path(cfg.start_from).resolve() == self.out.resolve():
                raise ValueError(f"--start-from {cfg.start_from} is this run's own --out: a run begins from another "
                                 "(give a new --out), or continues itself (--resume)")
            if not (Path(cfg.start_from) / STORE_FILE).is_file():
                raise ValueError(f"--start-from {cfg.start_from}: not a learning run with verified examples (no "
                                 f"{STORE_FILE}); give a learning run's --out")
        self.train_tasks, self.held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed, cfg.task_ids)
        self.progress(f"cerlla learn: {len(self.train_tasks)} training tasks ({cfg.family}, --tasks {cfg.tasks}), "
                      f"{len(self.held_out)} held out, {cfg.steps:,} steps at most, seed {cfg.seed}; "
                      f"loading the WVFs and the language model ({cfg.llm})")
        self.wvf = load_wvf(cfg.wvf)
        if cfg.start_from and state is None:
            self.check_same_wvf(Path(cfg.start_from))
        self.llm = llm or make_model(cfg.llm, cfg.base_url, progress, cfg.timeout)
        if self.cfg.finetune and not isinstance(self.llm, LocalModel):
            raise ValueError("the cerlla protocol fine-tunes the local model; use --protocol paper with "
                             "openai:MODEL (or --no-finetune)")
        self.lock = start_run_dir(self.out, RUN_FILES, cfg.resume, cfg.overwrite)   # held until the process ends
        self.store = ExampleStore(self.out / STORE_FILE, report=self.progress)
        self.parser: FinetunedParser | InContextParser
        if self.cfg.finetune and isinstance(self.llm, LocalModel):     # (finetune without it was refused above)
            self.parser = FinetunedParser(self.llm, self.store, steps=self.cfg.finetune_steps,
                                          constrained=self.cfg.constrained, prefixes=self.cfg.prefixes,
                                          seed=cfg.seed, layers=self.cfg.finetune_layers, augment=self.cfg.augment,
                                          bf16=use_bf16(self.cfg.precision))
        else:
            self.parser = InContextParser(self.llm, self.store, constrained=self.cfg.constrained)
        self.rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)                         # the language model's sampling
        self.counter = StepCounter()
        self.episodes, self.wall_s = 0, 0.0
        self.tried: dict[str, set[int]] = {}
        """Goal signatures already rolled out per instruction (dedupe)."""
        self.signatures: dict[str, int] = {}
        """Goal signature of each expression text met (:meth:`signature`)."""
        self.attempts: dict[str, int] = {}
        """Learning episodes spent on each instruction (curriculum)."""
        self._stored_goal_sets: tuple[int, dict[int, set[str]]] = (-1, {})
        """``(store version, {goal signature: instructions})`` of the store's examples (:meth:`held_for_another`)."""
        self.labels: dict[str, GoalLabels] = {}
        """What goal verification's episodes settled of each instruction's goal set (``verify="goals"``)."""
        self.readings: dict[str, int] = {}
        """With ``vouch``: the goal signature of each instruction's T=0 parse when the loop first met it."""
        self.record = WordRecord()
        """With ``vouch``: how often those readings were what goal verification kept (``cerlla.parser.vouching``)."""
        self.t0_parser = GroundedParser(self.parser, self.wvf.goal_signature, analogy=True)
        """The analogy T=0 parse: the readings of ``vouch`` and, with ``analogy``, the evaluations (one
        cache of the store's analogies for both)."""
        self.seconds = {"sampling": 0.0, "rollouts": 0.0, "fine-tuning": 0.0}
        """Wall time of the loop's three parts (evaluation apart)."""
        self.challenges = {"steps": 0, "replaced": 0}
        """Validation steps spent by challengers, and how many passing candidates they replaced."""
        self.last_eval: dict = {}
        self.evaluated_at = -1
        """Validation steps at the last evaluation (the run's end skips a second one there)."""
        self.eval_row: dict = {}
        """The last evaluation's row of the log."""
        self.unfitted: list[tuple[str, str]] = []
        """Examples verified since the last fine-tune (``finetune_every``)."""
        self.refit_on_start = False
        """Restored weights owe a refit on the whole store before the first learning episode (:meth:`restore_parser`)."""
        self.eval_rates: dict[str, float] = {}
        """Success rates measured at the evaluations so far (see :func:`evaluate_parser`): every
        evaluation plays the same layouts (``EVAL_SEED + seed``), so a parse measured once is not
        played again."""
        if state is not None:
            self.counter = StepCounter(state["counter"])
            self.episodes, self.wall_s = state["episodes"], state["wall_s"]
            self.rng.bit_generator.state = state["rng"]
            self.tried = {k: set(v) for k, v in state["tried"].items()}
            self.attempts, self.seconds = state["attempts"], state["seconds"]
            self.challenges = state["challenges"]
            self.last_eval, self.evaluated_at = state["last_eval"], state["evaluated_at"]
            self.eval_row, self.eval_rates = state["eval_row"], state["eval_rates"]
            self.unfitted = [tuple(p) for p in state["unfitted"]]
            self.labels = {k: GoalLabels(*v) for k, v in state["labels"].items()}
            self.readings = state["readings"]
            self.record = WordRecord(*state["word_record"])
            verified_at = max((e.env_steps for e in self.store.examples.values()), default=0)
            if verified_at > self.counter["validate"]:      # killed between an example's append and the save after it
                self.counter.add("validate", verified_at - self.counter["validate"])
            if self.cfg.finetune:
                self.restore_parser()
            progress(f"resumed {self.out}: {self.counter['validate']:,} steps, {len(self.store)} examples")
        elif cfg.start_from:
            self.begin_from(Path(cfg.start_from))

    def check_same_wvf(self, run: Path) -> None:
        """A ValueError if the learning run in ``run`` (``start_from``) learnt on other WVFs than
        this run's (each pretraining draws its own symbols, so its expressions would mean other
        goals here), by the checkpoint's SHA-256 its state records; a run from before that record
        is checked by the checkpoint its config names, where it names one still found, and
        otherwise said to be unchecked."""
        from cerlla.wvf.checkpoint import wvf_file

        source = read_state(run / STATE_FILE) if (run / STATE_FILE).exists() else None
        recorded, named = (source["wvf_sha256"], source["config"].get("wvf")) if source else ("", None)
        if not recorded and named and wvf_file(named).is_file():
            recorded = file_digest(wvf_file(named))
        if not recorded:
            self.progress(f"--start-from {run}: no checksum of the WVFs it learnt on (no {STATE_FILE}, or a run from "
                          "before 2026-12-25); its expressions are taken to mean here what they meant there")
        elif recorded != self.wvf.sha256:
            raise ValueError(f"--start-from {run} learnt on other WVFs than --wvf {self.cfg.wvf or '(the shipped)'}"
                             f" (SHA-256 {recorded[:12]}..., these {self.wvf.sha256[:12]}...): its symbols name "
                             "other attributes here; give the --wvf it learnt on")

    def begin_from(self, run: Path) -> None:
        """A fresh run's start from the learning run in ``run`` (``start_from``): its verified
        examples join this run's store (they count as solved tasks only where they are this run's
        tasks) and, fine-tuning, its parser's weights are loaded."""
        source = ExampleStore(run / STORE_FILE, read_only=True, report=self.progress)
        for example in source.examples.values():
            self.store.add(replace(example, env_steps=0))     # verified before this run's first step
        if self.cfg.finetune:
            self.restore_parser(run)
        self.progress(f"began from {run}: {len(source)} examples, {self.solved} of them this run's tasks")

    @property
    def solved(self) -> int:
        """Training tasks with a verified example."""
        return sum(task.instruction in self.store for task in self.train_tasks)

    @property
    def finetuned(self) -> FinetunedParser:
        """The parser, in a run that fine-tunes it (``finetune``)."""
        assert isinstance(self.parser, FinetunedParser), "only a --finetune run fine-tunes its parser"
        return self.parser

    def save_parser(self) -> None:
        """The fine-tuned weights to ``out/parser/`` with the SHA-256 of ``model.safetensors``
        beside it, swapped in whole: a kill leaves the old copy or the new (``parser.old``
        between the two renames, which :func:`parser_dir` takes back)."""
        final, tmp, old = (self.out / PARSER_DIR, self.out / f"{PARSER_DIR}.tmp", self.out / f"{PARSER_DIR}.old")
        shutil.rmtree(tmp, ignore_errors=True)
        self.finetuned.llm.model.save_pretrained(tmp)
        self.finetuned.llm.tokenizer.save_pretrained(tmp)
        weights = tmp / PARSER_WEIGHTS
        weights.with_name(f"{PARSER_WEIGHTS}.sha256").write_text(f"{file_digest(weights)}  {PARSER_WEIGHTS}\n")
        if final.exists():
            final.rename(old)
        failpoint("parser-save")
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def restore_parser(self, run: Path | None = None) -> None:
        """On resume: the last saved fine-tuned weights of this run (or of ``run``; the optimizer's
        moments restart); :meth:`run` then begins by fine-tuning until the greedy parse reproduces
        the store, which may have grown since (inside the heartbeat, so minutes of it show)."""
        from transformers import AutoModelForCausalLM

        saved = parser_dir(run or self.out)
        if saved is not None:
            weights = AutoModelForCausalLM.from_pretrained(saved, dtype=torch.float32).state_dict()
            self.finetuned.llm.model.load_state_dict(weights)
        if len(self.store):
            self.unfitted = self.store.pairs()               # the saved weights may predate any of them
            self.refit_on_start = True

    @contextmanager
    def doing(self, activity: str):
        """Say ``activity`` is what the loop does now (the heartbeat's status names it)."""
        before, self.activity = self.activity, activity
        try:
            yield
        finally:
            self.activity = before

    @contextmanager
    def timed(self, part: str):
        """Time ``part`` of the loop into :attr:`seconds` (and say the loop is doing it)."""
        start = time.perf_counter()
        with self.doing(part):
            try:
                yield
            finally:
                self.seconds[part] += time.perf_counter() - start

    def status(self, last: str = "") -> str:
        """The progress line: steps, episodes, tasks solved, steps/s and ETA since this process
        started (the sooner of the step budget's end and the last task's verification, at this
        process's rates), where the loop's time went, what it is doing now, and ``last``."""
        c, steps, solved = self.cfg, self.counter["validate"], self.solved
        elapsed = max(time.perf_counter() - self.started[0], 1e-9)
        sps = (steps - self.started[1]) / elapsed
        ends = [(c.steps - steps) / sps] if sps > 0 else []
        if solved > self.started[2]:
            ends.append((len(self.train_tasks) - solved) * elapsed / (solved - self.started[2]))
        eta = f"{min(ends) / 60:.1f} min" if ends else "unknown (no step yet)"
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in self.seconds.items())
        return (f"steps {steps:,}/{c.steps:,}  episode {self.episodes}  solved {solved}/"
                f"{len(self.train_tasks)}  {sps:,.0f} steps/s  ETA {eta}  ({parts})  [{self.activity}]  {last}").rstrip()

    # ------------------------------------------------------------ one learning episode

    def candidates(self, task: Task) -> list[str]:
        """The beam, filtered and ordered as the protocol says.  With ``dedupe``, a beam that
        brings nothing new is drawn again hotter (x1.5, then x2): a fine-tuned model tends to
        repeat the expressions it was trained on.  If even that brings nothing new, the task's
        tried goal sets are forgotten and the last beam is tried again on fresh episodes: a right
        expression can fail one validation by chance (a basis WVF near 96% can win fewer
        than 92 of 100 episodes), and a task must never be left with no candidate at all."""
        atoms, search = self.loop_candidates(task)
        leading = int(self.cfg.greedy_first)               # the T=0 parse leads the beam, unsorted
        beam = self.parser.propose(task.instruction, self.cfg.beam, self.cfg.temperature,
                                   greedy_first=self.cfg.greedy_first)
        first, beam = beam[:leading], beam[leading:] + atoms
        if not self.cfg.dedupe and not self.cfg.sequential:
            return first + beam + list(islice(search, SEARCH_WIDTH))
        keep = self.filtered(task, first) + self.shortest_first(
            self.filtered(task, beam) + self.filtered(task, search, limit=SEARCH_WIDTH))
        for heat in (1.5, 2.0) if self.cfg.dedupe else ():
            if keep:
                return keep
            beam = self.parser.propose(task.instruction, self.cfg.beam, self.cfg.temperature * heat) + atoms
            keep = self.filtered(task, beam)
        if keep:
            return keep
        self.tried[task.instruction] = set()
        return self.filtered(task, first) + self.filtered(task, beam)

    def loop_candidates(self, task: Task) -> tuple[list[str], Iterable[str]]:
        """The loop's own candidates for an unsolved task, beside the model's: ``(atoms,
        search)``.  The atoms are the symbols no verified example uses (``atoms``); the search
        (``search``) runs over the grammar (:func:`grammar_search`) on the symbols the store ties
        to the task's words, strongest first, followed by the unused symbols (``atom_pairs``)
        when exactly one of its words is new to the store or once it has taken more than
        ``STUCK_ATTEMPTS`` learning episodes.  One new word most likely names an unused symbol,
        the known words the rest.  ``templates`` (the ablation) keeps the earlier loop's shapes:
        at most two literals, over the two strongest ties (and the unused symbols)."""
        if task.instruction in self.store or self.cfg.search == "off" and not self.cfg.atoms:
            return [], []
        unused: list[str] = []
        if self.cfg.atoms:
            used = set().union(*(e.symbols for e in self.store.examples.values()))
            unused = [symbol for symbol in SYMBOLS if symbol not in used]
        if self.cfg.search == "off":
            return unused, []
        tied = self.store.associated_symbols(task.instruction, k=SEARCH_POOL)
        if self.cfg.search == "templates":
            tied = tied[:2]
        new_words = set(task.instruction.split()) - self.store.vocabulary()
        stuck = self.attempts.get(task.instruction, 0) > STUCK_ATTEMPTS
        pool = tied + (unused if self.cfg.atom_pairs and (stuck or len(new_words) == 1) else [])
        return unused, grammar_search(pool, max_leaves=2 if self.cfg.search == "templates" else MAX_LEAVES)

    def signature(self, text: str, tree) -> int:
        """The goals ``tree``'s composed WVF rewards, read off the WVF's values (memoised by text)."""
        if text not in self.signatures:
            self.signatures[text] = self.wvf.goal_signature(tree)
        return self.signatures[text]

    def shortest_first(self, texts: list[str]) -> list[str]:
        """``texts`` by length (stable) when ``sequential``, else as they are."""
        return sorted(texts, key=lambda text: length(parse(text))) if self.cfg.sequential else texts

    def filtered(self, task: Task, texts: Iterable[str], limit: int | None = None) -> list[str]:
        """Valid candidates that could still change the store, new goal sets only (``dedupe``,
        by :meth:`signature`), shortest first (``sequential``), at most ``limit`` of them."""
        stored = self.store.examples.get(task.instruction)
        tried = self.tried.setdefault(task.instruction, set())
        keep: list[str] = []
        for text in texts:
            if limit is not None and len(keep) == limit:
                break
            tree = parse_or_none(text)
            if tree is None:
                continue
            if self.cfg.sequential and stored is not None and length(tree) >= stored.length:
                continue                                   # could not replace the stored example
            if self.cfg.dedupe:
                goals = self.signature(text, tree)
                if goals in tried:
                    continue
                tried.add(goals)
            keep.append(text)
        return self.shortest_first(keep)

    def draw_task(self) -> Task:
        """The next learning episode's task: uniform over the training set, or over its unsolved
        tasks (``focus_unsolved``), or among those with the fewest words plus attempts (``curriculum``)."""
        pool = self.train_tasks
        if self.cfg.focus_unsolved or self.cfg.curriculum:
            pool = [t for t in self.train_tasks if t.instruction not in self.store] or self.train_tasks
        if self.cfg.curriculum:
            rank = [len(t.instruction.split()) + self.attempts.get(t.instruction, 0) for t in pool]
            pool = [t for t, r in zip(pool, rank) if r == min(rank)]
        return pool[self.rng.integers(len(pool))]

    def learning_episode(self) -> Example | None:
        """Draw a task, try its candidates; the example it verified and stored, if any."""
        c = self.cfg
        task = self.draw_task()
        self.attempts[task.instruction] = self.attempts.get(task.instruction, 0) + 1
        if c.verify == "goals":
            vouched = self.vouched_reading(task) if c.vouch else None
            with self.timed("sampling"):
                pool = self.goal_pool(task, vouched)
            verified = self.verified_by_goals(task, pool, vouched)
            self.episodes += 1
            if verified is None or not self.store.add(verified):
                return None
            if not verified.vouched and task.instruction in self.readings:
                goals = self.signature(verified.expression, parse(verified.expression))
                self.record.mark(task.instruction, self.readings[task.instruction] == goals)
            return verified
        verified = None
        with self.timed("sampling"):
            candidates = [(text, tree) for text in self.candidates(task)
                          if (tree := parse_or_none(text)) is not None]   # a failed candidate costs no step
        for i, (text, tree) in enumerate(candidates):
            seed = int(self.rng.integers(2**31))
            trial = self.validate(task, tree, self.threshold, seed, stop_on_pass=not c.challenge)
            if trial.passed:
                if c.challenge:
                    text, trial = self.challenged(task, text, trial, seed, candidates[i + 1:])
                example = Example(task.instruction, self.spelled(task, [text]), trial.wins / trial.played,
                                  self.counter["validate"])
                if self.store.add(example):
                    verified = example
                if c.sequential or c.challenge:
                    break
        self.episodes += 1
        return verified

    def spelled(self, task: Task, texts: list[str]) -> str:
        """How a verified expression is stored (``cerlla.parser.spelling``): with ``respell``,
        among ``texts`` (one goal set's equally short candidates) and every order of their
        operands, those whose symbols follow the order of the words they tie to, and of those the
        parser's likeliest (:meth:`FinetunedParser.likeliest`); else the first text."""
        if not self.cfg.respell:
            return texts[0]
        with self.timed("sampling"):
            written = in_sentence_order(task.instruction, spellings(texts), self.store.word_symbols())
            return self.parser.likeliest(task.instruction, written)

    def vouched_reading(self, task: Task) -> str | None:
        """``vouch``: the T=0 parse of an instruction with no verified example where the run's
        record vouches for it (``cerlla.parser.vouching``: each of its words in ``MIN_RECORD``
        sentences read right, none read wrong, and the analogy parse with no doubt on it); None
        otherwise.  The first time the loop meets the instruction, its reading is kept for the record."""
        instruction = task.instruction
        if instruction in self.store:
            return None
        with self.timed("sampling"):
            if instruction not in self.readings:
                text = self.t0_parser.greedy([instruction])[0]
                tree = parse_or_none(text)
                self.readings[instruction] = 0 if tree is None else self.signature(text, tree)
            if not self.record.vouches_for(instruction):
                return None
            read = self.t0_parser.analogy_read(instruction)
        return read[0] if read is not None and read[1] is not None else None

    def goal_pool(self, task: Task, vouched: str | None = None) -> list[tuple[str, Expr, int, list[str]]]:
        """Goal verification's candidates: ``(text, tree, goal signature, spellings)``, one per
        signature (its shortest text, the model's before the search's, and every text of that
        signature as short: :meth:`spelled` picks among them), shortest first.  They are the beam, the
        atoms and the grammar search over the symbols the task's words tie to (as for
        :meth:`candidates`; ``rivals="named"``: over the symbols its words are tied to one for one),
        and (``rivals="all"``) every expression of at most two literals over all nine symbols: the
        rivals a right candidate must be told apart from.  When the task's labels allow none of
        them, the whole grammar search over all nine symbols joins (up to ``MAX_LEAVES`` literals):
        a task is never left without a candidate its episodes have not ruled out, if the grammar
        has one.  With a stored example, only shorter ones; ``vouched`` (:meth:`vouched_reading`) joins too."""
        atoms, search = self.loop_candidates(task)
        beam = self.parser.propose(task.instruction, self.cfg.beam, self.cfg.temperature,
                                   greedy_first=self.cfg.greedy_first)
        stored = self.store.examples.get(task.instruction)
        labels = self.labels.get(task.instruction, GoalLabels())
        pool: dict[int, tuple[str, Expr, int, list[str]]] = {}

        def join(texts: Iterable[str]) -> None:
            for text in texts:
                tree = parse_or_none(text)
                if tree is None or stored is not None and length(tree) >= stored.length:
                    continue
                goals = self.signature(text, tree)
                if goals not in pool or length(tree) < length(pool[goals][1]):
                    pool[goals] = (text, tree, goals, [text])
                elif length(tree) == length(pool[goals][1]):
                    pool[goals][3].append(text)

        if self.cfg.rivals == "named":
            search = grammar_search(named_symbols(task.instruction, self.store.word_symbols()))
        rivals = grammar_search(list(SYMBOLS), max_leaves=2) if self.cfg.rivals == "all" else ()
        join([*beam, *atoms, *search, *rivals, *([vouched] if vouched else [])])
        if not any(labels.allows(goals) for goals in pool):
            join(grammar_search(list(SYMBOLS), wide=len(SYMBOLS)))
        return sorted(pool.values(), key=lambda candidate: length(candidate[1]))

    def verified_by_goals(self, task: Task, pool: list[tuple[str, Expr, int, list[str]]],
                          vouched: str | None = None) -> Example | None:
        """Goal verification (``verify="goals"``) of ``pool`` (:meth:`goal_pool`), in waves of
        ``goal_wave`` episodes (once no rival is left, just the episodes its own check still needs:
        :func:`~cerlla.parser.goals.own_episodes_needed`), ``rollouts`` at most: the best candidate
        is the shortest the task's labels (:class:`~cerlla.parser.goals.GoalLabels`) still allow;
        each wave's episodes go to the goals on which it and the other allowed candidates disagree
        (where their rooms hold one: :func:`~cerlla.parser.goals.destinations`), or else play it.
        A ``vouched`` reading (:meth:`vouched_reading`) is the best candidate while the labels allow
        it, with no rivals: its own check alone decides.
        Once no rival is left and it has won at least ``threshold`` of its own episodes,
        ``GOAL_CONFIRM`` or more (one, with ``pooled_confirm``, for a goal set the store holds for
        another instruction: :meth:`held_for_another`), it is the example returned
        (:meth:`spelled`).  The labels persist: a later learning episode of the task goes on from
        them."""
        from cerlla.wvf.evaluate import goal_episodes

        c = self.cfg
        labels = self.labels.setdefault(task.instruction, GoalLabels())
        vouched_goals = None if vouched is None else self.signature(vouched, parse(vouched))
        best_goals, own_wins, own_played, played = -1, 0, 0, 0
        while played < self.rollouts:
            live = [candidate for candidate in pool if labels.allows(candidate[2])]
            if not live:
                return None
            best = next((candidate for candidate in live if candidate[2] == vouched_goals), live[0])
            text, tree, goals, spellings = best
            if goals != best_goals:                         # a new best candidate: its own check starts
                best_goals, own_wins, own_played = goals, 0, 0
            rivals = [] if goals == vouched_goals else [candidate[2] for candidate in live if candidate is not best]
            least = 1 if c.pooled_confirm and self.held_for_another(task, goals) else GOAL_CONFIRM
            if not rivals and own_played >= least and own_wins >= self.threshold * own_played:
                return Example(task.instruction, self.spelled(task, spellings), own_wins / own_played,
                               self.counter["validate"], vouched=goals == vouched_goals)
            dispute = disputed(goals, rivals, labels)
            wave = c.goal_wave if rivals else max(own_episodes_needed(own_wins, own_played, self.threshold,
                                                                      least, c.goal_wave), 1)
            with self.timed("rollouts"):
                seen = goal_episodes(self.wvf.q_values, task, tree,
                                     partial(destinations, best=goals, disputed_goals=dispute, labels=labels),
                                     wave, int(self.rng.integers(2**31)), self.counter, symbols=self.wvf.basis,
                                     loop_guard=self.cfg.loop_guard)
            failpoint("rollouts")
            played += wave
            for goal, rewarded in zip(seen.picked.tolist(), seen.success.tolist()):
                labels.add(goal, rewarded)
            own = seen.sent == 0
            own_played, own_wins = own_played + int(own.sum()), own_wins + int(seen.success[own].sum())
        return None

    def held_for_another(self, task: Task, goals: int) -> bool:
        """Does the store hold an example with goal signature ``goals`` for an instruction other
        than ``task``'s: a goal set whose composed WVF has already passed an own check
        (``pooled_confirm``)?  The store's examples by signature are worked out once per store version."""
        if self._stored_goal_sets[0] != self.store.version:
            by_goals: dict[int, set[str]] = {}
            for example in self.store.examples.values():
                signature = self.signature(example.expression, parse(example.expression))
                by_goals.setdefault(signature, set()).add(example.instruction)
            self._stored_goal_sets = (self.store.version, by_goals)
        return bool(self._stored_goal_sets[1].get(goals, set()) - {task.instruction})

    def validate(self, task: Task, tree, threshold: float, seed: int, stop_on_pass: bool = True, order=None):
        """``cerlla.wvf.evaluate.validate`` with this run's WVF, budget and switches."""
        from cerlla.wvf.evaluate import validate

        c = self.cfg
        with self.timed("rollouts"):
            trial = validate(self.wvf.q_values, task, tree, self.rollouts, threshold, seed=seed, counter=self.counter,
                             symbols=self.wvf.basis, stop_early=c.sequential, stop_on_pass=stop_on_pass,
                             loop_guard=c.loop_guard, order=order)
        failpoint("rollouts")                                    # steps counted, not saved yet
        return trial

    def challenged(self, task: Task, text: str, trial, seed: int, rest: list):
        """The candidate that passed (``text``; ``trial``, its :class:`Validation` on all
        ``rollouts`` episodes of ``seed``) against the untried ones of ``rest`` ((text, tree), in
        beam order: shortest first), up to ``CHALLENGERS``: ``(text, trial)`` of the one that lost
        fewest of those episodes (the earlier on a tie).  Each challenger plays the episodes the
        best so far lost first, then the rest, and stops once it has lost as many: one that
        loses all of those costs just them."""
        episodes = self.rollouts
        for challenger, challenger_tree in rest[:CHALLENGERS]:
            lost = np.flatnonzero(trial.outcomes == 0)
            if len(lost) == 0:
                break
            order = np.concatenate([lost, np.flatnonzero(trial.outcomes != 0)])
            fewer = (episodes - len(lost) + 1) / episodes  # passing = losing at most len(lost) - 1
            before = self.counter["validate"]
            attempt = self.validate(task, challenger_tree, fewer, seed, stop_on_pass=False, order=order)
            self.challenges["steps"] += self.counter["validate"] - before
            if attempt.passed:
                self.challenges["replaced"] += 1
                self.progress(f"  challenge: {challenger} loses {episodes - attempt.wins} of the {episodes} "
                              f"episodes, {text} {len(lost)}: it replaces it")
                text, trial = challenger, attempt
        return text, trial

    def refit_due(self) -> bool:
        """Have enough examples been verified since the last fine-tune: at least one, and at least
        ``finetune_every`` times the examples fitted before them?"""
        fitted = len(self.store) - len(self.unfitted)
        return bool(self.unfitted) and len(self.unfitted) >= self.cfg.finetune_every * max(fitted, 1)

    def refit(self, max_rounds: int | None = None) -> tuple[float, int]:
        """Fine-tune on the store, each batch leading with the examples verified since the last
        fine-tune (:attr:`unfitted`; all of them on resume), until the greedy parse reproduces
        (:meth:`FinetunedParser.reproduces`) the stored expressions of a check set, or
        ``max_rounds`` rounds (default ``finetune_rounds``); ``(last loss, rounds)``.  The check set
        is those new examples and up to ``REFIT_CHECKS`` other stored pairs drawn at random, so its
        cost does not grow with the store; after the last round allowed it would decide nothing, so
        it is not run.  There is always a first round, even when the model already writes the new
        examples: two 162-task runs that skipped it (for 29% and 40% of their examples) had 76 and
        79 tasks verified by 89k steps, a run that did not had 93 (seed 0 each, docs/HISTORY.md)."""
        pairs = self.store.pairs()
        stored = set(pairs)
        new = [p for p in self.unfitted if p in stored] or pairs   # a replaced example is not in the store
        fresh = set(new)
        others = [p for p in pairs if p not in fresh]
        check = new + [others[i] for i in self.rng.permutation(len(others))[:REFIT_CHECKS]]   # drawn always: one RNG stream
        rounds, max_rounds = 0, self.cfg.finetune_rounds if max_rounds is None else max_rounds
        while rounds < max_rounds:
            rounds += 1
            loss = self.finetuned.fit(new)
            failpoint("fine-tuning")
            if rounds < max_rounds and self.finetuned.reproduces(check):
                break
        self.unfitted = []
        return loss, rounds

    def refit_now(self) -> None:
        """:meth:`refit` with its progress line and its time."""
        with self.timed("fine-tuning"):
            count = len(self.unfitted)
            loss, rounds = self.refit()
        self.progress(f"  fine-tuned on {len(self.store)} examples, {count} new ({rounds} rounds), loss {loss:.3f}")

    def consolidate(self) -> None:
        """Fine-tune on the stored pairs whose greedy parse is not their expression (checked over
        the whole store in teacher-forced passes; each round long enough that every one of them
        leads a batch), until none is left or ``CONSOLIDATE_ROUNDS`` rounds: a refit checks only
        the newest examples and a sample of the rest, and one learnt long ago can drift.  A round
        can also make others drift (on the extended family's words split one took 15 missed to
        143), so the weights of the round that missed fewest are the ones kept, those before the
        first round included: consolidation never leaves more missed than it found.  Its progress
        line says how many were missed before and after."""
        pairs = self.store.pairs()

        def missed_pairs() -> list[tuple[str, str]]:
            return [p for p, ok in zip(pairs, self.finetuned.reproduced(pairs)) if not ok]

        with self.timed("fine-tuning"):
            missed = missed_pairs()
            before, rounds = len(missed), 0
            fewest, best = before, self.finetuned.trained_weights() if missed else []
            while missed and rounds < CONSOLIDATE_ROUNDS:
                rounds += 1                                 # enough steps that each missed pair leads a batch
                self.finetuned.fit(missed, steps=max(self.cfg.finetune_steps,
                                                     -(-2 * len(missed) // self.finetuned.batch_size)))
                failpoint("fine-tuning")
                missed = missed_pairs()
                if len(missed) < fewest:
                    fewest, best = len(missed), self.finetuned.trained_weights()
            if len(missed) > fewest:
                self.finetuned.load_trained(best)
        if before:
            self.progress(f"  consolidated: the greedy parse missed {before} of the {len(pairs)} stored examples, "
                          f"{fewest} after {rounds} rounds (the best round's weights kept)")

    def consolidated(self) -> bool:
        """Does the greedy parse reproduce every stored example (always, without fine-tuning)?"""
        return not self.cfg.finetune or self.finetuned.reproduces(self.store.pairs())

    # ------------------------------------------------------------ evaluation

    def evaluate(self) -> dict:
        """T=0 parse (grounded with ``ground``, by analogy with ``analogy``) of every task of each
        set, ``eval_episodes`` episodes each; the oracle on the same layouts."""
        t0 = self.t0_parser if self.cfg.analogy else \
            GroundedParser(self.parser, self.wvf.goal_signature) if self.cfg.ground else self.parser
        result = evaluate_parser(t0, self.wvf, {"train": self.train_tasks, "held_out": self.held_out},
                                 self.cfg.eval_episodes, EVAL_SEED + self.cfg.seed, self.counter, self.cfg.loop_guard,
                                 self.eval_rates)
        self.last_eval, self.evaluated_at = result, self.counter["validate"]
        return result

    # ------------------------------------------------------------ the run

    def save(self) -> None:
        from cerlla.io import atomic_write_text

        state = {"config": asdict(self.cfg), "counter": self.counter.to_dict(), "episodes": self.episodes,
                 "wall_s": self.wall_s, "rng": self.rng.bit_generator.state,
                 "tried": {k: sorted(v) for k, v in self.tried.items()}, "attempts": self.attempts,
                 "seconds": self.seconds, "challenges": self.challenges,
                 "last_eval": self.last_eval, "evaluated_at": self.evaluated_at, "eval_row": self.eval_row,
                 "eval_rates": self.eval_rates, "unfitted": self.unfitted,
                 "labels": {k: [v.right, v.wrong] for k, v in self.labels.items()},
                 "readings": self.readings, "word_record": [self.record.right, self.record.wrong],
                 "wvf_sha256": self.wvf.sha256}
        atomic_write_text(self.out / STATE_FILE, json.dumps(state))

    def log(self, row: dict) -> None:
        from cerlla.io import append_csv_row

        append_csv_row(self.out / LOG_FILE, LOG_FIELDS, row)

    def eval_and_log(self) -> None:
        """Fine-tune on any examples not fitted yet, evaluate, save the parser and the state
        (which holds the evaluation and its log row), then log the row: a run killed in between
        logs it on resume instead of evaluating again."""
        if self.cfg.finetune and self.unfitted:
            self.refit_now()
        if self.cfg.finetune and len(self.store):
            self.consolidate()
        with self.doing("evaluating"):
            result = self.evaluate()
        train = result["train"]
        row = {"env_steps": self.counter["validate"], "learning_episodes": self.episodes,
               "solved": self.solved, "eval_mean": round(train["eval_mean"], 4),
               "oracle_mean": round(train["oracle_mean"], 4), "wall_s": round(self.wall_s, 1)}
        held = result.get("held_out")
        if held:
            row.update(held_out_eval_mean=round(held["eval_mean"], 4), held_out_oracle_mean=round(held["oracle_mean"], 4))
        self.eval_row = row
        if self.cfg.finetune:
            self.save_parser()
        self.save()
        extra = f"  held-out {held['eval_mean']:.1%} (oracle {held['oracle_mean']:.1%})" if held else ""
        self.progress(f"eval at {row['env_steps']:,} steps: T=0 success {train['eval_mean']:.1%} "
                      f"(oracle {train['oracle_mean']:.1%}), {row['solved']} tasks solved{extra}")
        self.log_evaluation()

    def log_evaluation(self) -> None:
        """The last evaluation's row, appended to the log unless it is there already; the curve."""
        path = self.out / LOG_FILE
        rows = list(csv.DictReader(path.read_text().splitlines())) if path.exists() else []
        if self.eval_row and (not rows or int(rows[-1]["env_steps"]) < self.eval_row["env_steps"]):
            self.log(self.eval_row)
        plot_learning(self.out / LOG_FILE, self.out / "curve.png")

    def run(self) -> dict:
        """Learning episodes until every training task is solved or the step budget is spent,
        with an evaluation every ``eval_every`` steps; the summary (see the CLI's ``--json``).
        ``wall_s`` counts everything: sampling, rollouts, fine-tuning and evaluations."""
        try:
            with self.beat:
                return self._run()
        finally:
            self.lock.close()                              # the run directory is free again

    def _run(self) -> dict:
        c = self.cfg
        mark = time.perf_counter()
        self.started = (mark, self.counter["validate"], self.solved)
        self.activity = "learning"

        def mark_after(steps: int) -> int:
            """The first evaluation mark (a multiple of ``eval_every`` validation steps) after ``steps``."""
            return (max(steps, 0) // c.eval_every + 1) * c.eval_every

        next_eval = mark_after(self.evaluated_at)     # a kill may have come between a mark and its evaluation

        def tick():
            nonlocal mark
            now = time.perf_counter()
            self.wall_s, mark = self.wall_s + now - mark, now

        if self.refit_on_start:
            with self.timed("fine-tuning"):
                loss, rounds = self.refit(max_rounds=8)
            self.refit_on_start = False
            self.progress(f"  fine-tuned the restored parser on {len(self.store)} examples ({rounds} rounds), "
                          f"loss {loss:.3f}")
            tick()
        if self.eval_row:
            self.log_evaluation()                # resumed: a kill may have come between state and log
        elif not (self.out / LOG_FILE).exists():
            self.eval_and_log()
        if self.counter["validate"] >= next_eval:            # resumed past a mark it owes an evaluation
            next_eval = mark_after(self.counter["validate"])
            self.eval_and_log()
        idle = 0
        while self.counter["validate"] < c.steps and self.solved < len(self.train_tasks):
            before = self.counter["validate"]
            example = self.learning_episode()
            idle = 0 if self.counter["validate"] > before else idle + 1
            if idle == STALLED_EPISODES:
                self.progress(f"stopping: {idle} learning episodes in a row brought no valid candidate "
                              f"(does {c.llm} answer with expressions?)")
                break
            self.save()                                    # the steps behind what the store holds now
            if example is not None and c.finetune:
                self.unfitted.append((example.instruction, example.expression))
                if self.refit_due():
                    self.refit_now()
            tick()
            steps = self.counter["validate"]
            if example is not None:
                self.progress(self.status(f"new: {example.instruction!r} -> {example.expression}"))
            if steps >= next_eval:
                next_eval = mark_after(steps)
                self.eval_and_log()
                tick()
            self.save()
        if self.evaluated_at != self.counter["validate"] or not self.consolidated():
            self.eval_and_log()
        if c.finetune:
            self.save_parser()
        tick()
        self.save()
        train = self.last_eval["train"]
        summary = {"env_steps": self.counter["validate"], "solved": self.solved,
                   "eval_mean": round(train["eval_mean"], 4), "oracle_mean": round(train["oracle_mean"], 4)}
        if "held_out" in self.last_eval:
            summary["held_out_eval_mean"] = round(self.last_eval["held_out"]["eval_mean"], 4)
            summary["held_out_oracle_mean"] = round(self.last_eval["held_out"]["oracle_mean"], 4)
        summary["wall_s"] = round(self.wall_s, 1)
        summary["seconds"] = {k: round(v, 1) for k, v in self.seconds.items()}
        summary["challenges"] = dict(self.challenges)
        if self.cfg.vouch:
            summary["vouched"] = sum(e.vouched for e in self.store.examples.values())
        return summary
