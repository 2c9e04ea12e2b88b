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
from dataclasses import asdict, dataclass, fields, replace
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cerlla.config import arg
from cerlla.domain.expression import SYMBOLS, ExpressionError, length, parse
from cerlla.domain.families import SPLITS, split_tasks
from cerlla.domain.tasks import Task
from cerlla.env.loop_guard import LOOP_GUARD_HELP
from cerlla.io import CheckpointError, check_run_dir, failpoint, file_digest, start_run_dir
from cerlla.parser.parsers import FinetunedParser, InContextParser
from cerlla.parser.store import Example, ExampleStore
from cerlla.progress import Heartbeat
from cerlla.steps import StepCounter

STORE_FILE = "examples.jsonl"
STATE_FILE = "state.json"
LOG_FILE = "log.csv"
PARSER_DIR = "parser"
"""The fine-tuned model's weights (``model.safetensors`` and its ``.sha256``), written at each
evaluation and when a cerlla-protocol run ends."""
RUN_FILES = (STORE_FILE, STATE_FILE, LOG_FILE, PARSER_DIR)
REFIT_CHECKS = 15
"""Stored pairs, besides the newest, whose greedy parse must come back right after a fine-tune."""
CHALLENGERS = 16
"""Untried candidates of a beam that may challenge the one that passed (``challenge``)."""
STUCK_ATTEMPTS = 2
"""Learning episodes an unsolved task may take before its beam also pairs the unused symbols
with those its words tie to (``atom_pairs``)."""
RESUME_KEYS = ("family", "tasks", "task_ids", "seed", "protocol", "llm", "wvf", "rollouts", "threshold", "search")
"""Settings a resumed run must share with the run it continues."""
EVAL_SEED = 50_000
"""The evaluations' layouts come from ``EVAL_SEED + seed``: apart from every validation's."""
PROGRESS_EVERY = 15.0
"""Most seconds between two progress lines (the heartbeat fills the gaps)."""
STALLED_EPISODES = 50
"""Learning episodes in a row without a valid candidate (no step taken) that end a run."""
LOG_FIELDS = ("env_steps", "learning_episodes", "solved", "eval_mean", "oracle_mean", "held_out_eval_mean",
              "held_out_oracle_mean", "wall_s")


CERLLA_ADDITIONS = ("finetune", "augment", "constrained", "prefixes", "focus_unsolved", "dedupe", "sequential",
                    "curriculum", "greedy_first", "atoms", "atom_pairs", "challenge", "loop_guard")
"""The ``cerlla`` protocol's on/off switches beyond the paper (all on by default, all off for
``paper``); the grammar search (``search``) is the other addition."""
MAX_LEAVES = 4
"""Most literals in an expression of the grammar search."""
SEARCH_POOL = 4
"""Most symbols the grammar search combines (the strongest ties first, then unused symbols)."""
SEARCH_WIDTH = 48
"""Most new (by goal signature) search expressions a learning episode tries."""
PAPER_THRESHOLD = 0.92
CERLLA_THRESHOLD = 0.96
"""Stricter than the paper's 92 of 100: with the loop guard the right expression of every task
wins at least 97% of its episodes (``cerlla evaluate --oracle --episodes 1000``), while a
narrower or broader one that mostly works ("a ball" for "a ball or a green object", "a box"
for "a box that is not red") wins less and, tried first for being shorter, can pass the
paper's test and be kept for good (`cerlla parse --examples` audits a run's store)."""
PAPER_ROLLOUTS = 100
CERLLA_ROLLOUTS = 50
"""Validation episodes per candidate.  The cerlla protocol's pass, 96% of 50 (48 wins), costs
half the steps of 96 of 100, and the right expression, at 97-99%, passes about as often
(P(at most 2 of 50 lost) = 0.81 at 97%, 0.92 at 98%, against P(at most 4 of 100 lost) = 0.82,
0.95); a candidate at 90% slips through more often (11% against 2%; a challenger that loses
fewer of its episodes still replaces it).  On the held-out splits it doubles the verified examples by
20k steps (README, Held-out tasks)."""


@dataclass
class LearnConfig:
    """Learn a semantic parser for the tasks from environment rollouts alone (CERLLA)."""

    llm: str = arg("local", "language model: 'local' (SmolLM2-135M, offline) or 'openai:MODEL'")
    protocol: str = arg("cerlla", "'cerlla' (fine-tuning and step savers) or 'paper' (in-context, as published)",
                        choices=("cerlla", "paper"))
    family: str = arg("paper", "the task family: 'paper' (the 162), 'extended' (cerlla.domain.extended) or a "
                               "JSON/JSONL task file (`cerlla tasks --help`)")
    tasks: str = arg("all", "train on every task of the family, on a seeded half (evaluated on both halves), or "
                            "on the train half of the extended family's 'forms', 'words' or 'random' split",
                     choices=SPLITS)
    task_ids: str | None = arg(None, "comma-separated task numbers (`cerlla tasks`) to train on instead (quick checks)")
    steps: int = arg(150_000, "budget of environment steps for validation rollouts")
    seed: int = arg(0, "random seed (task draws, sampling, layouts, the half split)")
    out: str = arg("runs/learn", "run directory: examples.jsonl, log.csv, curve.png, the parser's weights")
    wvf: str | None = arg(None, "WVF checkpoint directory (default: the shipped one)")
    base_url: str | None = arg(None, "OpenAI-compatible server for openai:MODEL, e.g. http://127.0.0.1:8000/v1")
    timeout: float = arg(60.0, "seconds to wait for an openai:MODEL server's reply (its connection: 10 s)")
    beam: int = arg(10, "candidates sampled per learning episode")
    temperature: float = arg(1.0, "sampling temperature while learning (evaluation uses 0)")
    rollouts: int | None = arg(None, "validation episodes per candidate "
                                        f"(default: {PAPER_ROLLOUTS} paper, {CERLLA_ROLLOUTS} cerlla)")
    threshold: float | None = arg(None, "success rate that makes a candidate a verified example "
                                           f"(default: {PAPER_THRESHOLD} paper, {CERLLA_THRESHOLD} cerlla)")
    eval_every: int = arg(25_000, "learning steps between temperature-0 evaluations on all tasks of the set")
    eval_episodes: int = arg(100, "episodes per task at each evaluation")
    finetune: bool = arg(True, "cerlla: fine-tune the local model on the verified examples (off: in-context)")
    finetune_steps: int = arg(12, "cerlla: gradient steps (batches of 8 from the store) after each new example")
    finetune_every: float = arg(0.0, "cerlla: fine-tune once the examples verified since the last fine-tune number "
                                       "this fraction of those fitted before (0: after every new example; "
                                       "always before an evaluation)")
    finetune_layers: int = arg(6, "cerlla: fine-tune the top N transformer blocks only (0: all weights)")
    augment: bool = arg(True, "cerlla: half of each fine-tuning batch is pairs made from the store by swapping a "
                               "word and its symbol for another of its kind (ExampleStore.substitutions)")
    focus_unsolved: bool = arg(True, "cerlla: draw learning tasks among those without a verified example while any remain")
    constrained: bool = arg(True, "cerlla: grammar-constrained decoding")
    prefixes: bool = arg(True, "cerlla: each sample's top-level prefixes are candidates too")
    dedupe: bool = arg(True, "cerlla: drop candidates whose goal set was already tried for the task")
    sequential: bool = arg(True, "cerlla: stop rollouts once the verdict is decided; shortest first, stop at a pass")
    curriculum: bool = arg(True, "cerlla: draw the unsolved tasks with the fewest words plus attempts first")
    greedy_first: bool = arg(True, "cerlla: the model's temperature-0 parse is the beam's first candidate")
    search: str = arg("grammar", "cerlla: an unsolved task's beam also gets expressions from a search over the "
                                 f"grammar (up to {MAX_LEAVES} literals over the symbols its words tie to, fewest "
                                 "first, strongest ties first); 'templates': the paper's shapes over the two "
                                 "strongest (an ablation); 'off'", choices=("grammar", "templates", "off"))
    atoms: bool = arg(True, "cerlla: an unsolved task's beam also holds each symbol that no verified example "
                            "uses yet (the grammar's shortest expressions)")
    atom_pairs: bool = arg(True, "cerlla: with atoms, an unsolved task whose instruction holds exactly one word that no "
                                  f"verified instruction holds, or that is still unsolved after {STUCK_ATTEMPTS} "
                                  "learning episodes, also searches over the unused symbols beside the tied ones: "
                                  "a word first met beside known ones ('key' in 'a red key') is learnt there")
    challenge: bool = arg(True, f"cerlla: after a pass, up to {CHALLENGERS} untried candidates of the beam play "
                                "the same episodes; one that loses fewer of them is kept instead")
    loop_guard: bool = arg(True, "cerlla: " + LOOP_GUARD_HELP + "; in validation and evaluation, for CERLLA and the "
                                 "oracle alike")
    json: bool = arg(False, "print a JSON summary as the last line")
    resume: bool = arg(False, "continue the run in --out")
    overwrite: bool = arg(False, "start again in an --out that holds a run (its examples, state, log and parser are "
                                 "deleted); without it or --resume such an --out is refused")

    def effective(self) -> LearnConfig:
        """The paper protocol turns every cerlla addition off; the threshold and the rollouts get
        their protocol's defaults."""
        paper = self.protocol == "paper"
        changes: dict[str, Any] = dict(dict.fromkeys(CERLLA_ADDITIONS, False), search="off") if paper else {}
        if self.threshold is None:
            changes["threshold"] = PAPER_THRESHOLD if paper else CERLLA_THRESHOLD
        if self.rollouts is None:
            changes["rollouts"] = PAPER_ROLLOUTS if paper else CERLLA_ROLLOUTS
        return replace(self, **changes)


def grammar_search(symbols: list[str], max_leaves: int = MAX_LEAVES, wide: int = SEARCH_POOL):
    """Expressions over ``symbols`` (strongest first), fewest literals first: each literal (a
    symbol or its negation); two literals joined by ``&`` or ``|``; three, as a literal joined to
    a pair (``x & (y | ~z)``); four, as two pairs (``(a & b) | (c & ~d)``, ``(a | b) & (c | d)``).
    Negated compounds need no search of their own (De Morgan: ``~(a & b)`` is ``~a | ~b``).
    Literals and pairs range over all ``symbols``, the larger expressions over the first
    ``wide``; within a size, expressions of stronger symbols come first.  A generator: callers
    take what they can afford."""
    from itertools import combinations, product

    rank = {name: i for i, name in enumerate(symbols)}

    def strongest_first(size: int, names: list[str]) -> list[tuple[str, ...]]:
        return sorted(combinations(names, size), key=lambda group: sum(rank[n] for n in group))

    def signs(*names: str):
        return product(*((n, f"~{n}") for n in names))

    for name in symbols:
        yield name
        yield f"~{name}"
    for a, b in strongest_first(2, symbols) if max_leaves >= 2 else ():
        for op in ("&", "|"):
            yield from (f"{x} {op} {y}" for x, y in signs(a, b))
    for trio in strongest_first(3, symbols[:wide]) if max_leaves >= 3 else ():
        for lone in trio:
            a, b = (n for n in trio if n != lone)
            for inner, outer in product(("&", "|"), repeat=2):
                for x, y, z in signs(a, b, lone):
                    yield f"{x} {inner} {y} {outer} {z}" if inner == outer else f"{z} {outer} ({x} {inner} {y})"
    for quad in strongest_first(4, symbols[:wide]) if max_leaves >= 4 else ():
        for b in quad[1:]:
            c, d = (n for n in quad[1:] if n != b)
            for inner, outer in (("&", "|"), ("|", "&")):
                for w, x, y, z in signs(quad[0], b, c, d):
                    yield f"({w} {inner} {x}) {outer} ({y} {inner} {z})"


def parse_or_none(text: str):
    try:
        return parse(text)
    except ExpressionError:
        return None


class Learner:
    """The loop, its parser, its store and its evaluation (see the module docstring)."""

    def __init__(self, cfg: LearnConfig, progress=print, llm=None):
        """``llm``: an already loaded language model to use instead of loading ``cfg.llm``."""
        from cerlla.parser.llm import LocalModel, make_model
        from cerlla.wvf.checkpoint import load_wvf

        self.cfg = cfg.effective()
        assert self.cfg.threshold is not None and self.cfg.rollouts is not None   # effective() sets both
        self.threshold: float = self.cfg.threshold
        self.rollouts: int = self.cfg.rollouts
        self.out = Path(cfg.out)
        self.beat = Heartbeat(progress, self.status, PROGRESS_EVERY)
        self.progress = self.beat.line
        self.activity = "starting"
        """What the loop is doing now (the heartbeat's status says it)."""
        self.started = (time.perf_counter(), 0)
        """``(perf_counter, validation steps)`` when this process's :meth:`run` began (steps/s, ETA)."""
        check_run_dir(self.out, RUN_FILES, cfg.resume, cfg.overwrite)   # every check before any file is touched
        state = read_state(self.out / STATE_FILE) if cfg.resume and (self.out / STATE_FILE).exists() else None
        if state is not None:                              # and before the model loads
            saved = {**asdict(LearnConfig().effective()), **state["config"]}
            differ = [k for k in RESUME_KEYS if saved.get(k) != getattr(self.cfg, k)]
            if differ:
                raise ValueError(f"--resume: {self.out} was started with other settings: " + ", ".join(
                    f"--{k.replace('_', '-')} {saved.get(k)} (now {getattr(self.cfg, k)})" for k in differ))
        self.train_tasks, self.held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed, cfg.task_ids)
        self.progress(f"cerlla learn: {len(self.train_tasks)} training tasks ({cfg.family}, --tasks {cfg.tasks}), "
                      f"{len(self.held_out)} held out, {cfg.steps:,} steps at most, seed {cfg.seed}; "
                      f"loading the WVFs and the language model ({cfg.llm})")
        self.wvf = load_wvf(cfg.wvf)
        self.llm = llm or make_model(cfg.llm, cfg.base_url, progress, cfg.timeout)
        self.lock = start_run_dir(self.out, RUN_FILES, cfg.resume, cfg.overwrite)   # held until the process ends
        self.store = ExampleStore(self.out / STORE_FILE)
        self.parser: FinetunedParser | InContextParser
        if self.cfg.finetune:
            if not isinstance(self.llm, LocalModel):
                raise ValueError("the cerlla protocol fine-tunes the local model; use --protocol paper with "
                                 "openai:MODEL (or --no-finetune)")
            self.parser = FinetunedParser(self.llm, self.store, steps=self.cfg.finetune_steps,
                                          constrained=self.cfg.constrained, prefixes=self.cfg.prefixes,
                                          seed=cfg.seed, layers=self.cfg.finetune_layers, augment=self.cfg.augment)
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
            verified_at = max((e.env_steps for e in self.store.examples.values()), default=0)
            if verified_at > self.counter["validate"]:      # killed between an example's append and the save after it
                self.counter.add("validate", verified_at - self.counter["validate"])
            if self.cfg.finetune:
                self.restore_parser()
            progress(f"resumed {self.out}: {self.counter['validate']:,} steps, {len(self.store)} examples")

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

    def restore_parser(self) -> None:
        """On resume: the last saved fine-tuned weights (the optimizer's moments restart), then
        fine-tuning until the greedy parse reproduces the store, which may have grown since."""
        from transformers import AutoModelForCausalLM

        saved = parser_dir(self.out)
        if saved is not None:
            weights = AutoModelForCausalLM.from_pretrained(saved, dtype=torch.float32).state_dict()
            self.finetuned.llm.model.load_state_dict(weights)
        if len(self.store):
            self.unfitted = self.store.pairs()               # the saved weights may predate any of them
            self.refit(max_rounds=8)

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
        started, where the loop's time went, what it is doing now, and ``last``."""
        c, steps = self.cfg, self.counter["validate"]
        elapsed = time.perf_counter() - self.started[0]
        sps = (steps - self.started[1]) / max(elapsed, 1e-9)
        eta = f"{(c.steps - steps) / sps / 60:.1f} min" if sps > 0 else "unknown (no step yet)"
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in self.seconds.items())
        return (f"steps {steps:,}/{c.steps:,}  episode {self.episodes}  solved {len(self.store)}/"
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
                example = Example(task.instruction, text, trial.wins / trial.played, self.counter["validate"])
                if self.store.add(example):
                    verified = example
                if c.sequential or c.challenge:
                    break
        self.episodes += 1
        return verified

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

    def refit(self, max_rounds: int = 4) -> tuple[float, int]:
        """Fine-tune on the store, each batch leading with the examples verified since the last
        fine-tune (:attr:`unfitted`; all of them on resume), until the greedy parse reproduces
        (:meth:`FinetunedParser.reproduces`) the stored expressions of a check set, or
        ``max_rounds`` rounds; ``(last loss, rounds)``.  The check set is those new examples and up
        to ``REFIT_CHECKS`` other stored pairs drawn at random, so its cost does not grow with the
        store.  There is always a first round, even when the model already writes the new
        examples: two 162-task runs that skipped it (for 29% and 40% of their examples) had 76 and
        79 tasks verified by 89k steps, a run that did not had 93 (seed 0 each, docs/HISTORY.md)."""
        pairs = self.store.pairs()
        stored = set(pairs)
        new = [p for p in self.unfitted if p in stored] or pairs   # a replaced example is not in the store
        fresh = set(new)
        others = [p for p in pairs if p not in fresh]
        check = new + [others[i] for i in self.rng.permutation(len(others))[:REFIT_CHECKS]]
        rounds = 0
        while rounds < max_rounds:
            rounds += 1
            loss = self.finetuned.fit(new)
            failpoint("fine-tuning")
            if self.finetuned.reproduces(check):
                break
        self.unfitted = []
        return loss, rounds

    def refit_now(self) -> None:
        """:meth:`refit` with its progress line and its time."""
        with self.timed("fine-tuning"):
            count = len(self.unfitted)
            loss, rounds = self.refit()
        self.progress(f"  fine-tuned on {len(self.store)} examples, {count} new ({rounds} rounds), loss {loss:.3f}")

    # ------------------------------------------------------------ evaluation

    def evaluate(self) -> dict:
        """T=0 parse of every task of each set, ``eval_episodes`` episodes each; the oracle on the same layouts."""
        result = evaluate_parser(self.parser, self.wvf, {"train": self.train_tasks, "held_out": self.held_out},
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
                 "eval_rates": self.eval_rates, "unfitted": self.unfitted}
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
        with self.doing("evaluating"):
            result = self.evaluate()
        train = result["train"]
        row = {"env_steps": self.counter["validate"], "learning_episodes": self.episodes,
               "solved": len(self.store), "eval_mean": round(train["eval_mean"], 4),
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
        self.started = (mark, self.counter["validate"])
        self.activity = "learning"

        def mark_after(steps: int) -> int:
            """The first evaluation mark (a multiple of ``eval_every`` validation steps) after ``steps``."""
            return (max(steps, 0) // c.eval_every + 1) * c.eval_every

        next_eval = mark_after(self.evaluated_at)     # a kill may have come between a mark and its evaluation

        def tick():
            nonlocal mark
            now = time.perf_counter()
            self.wall_s, mark = self.wall_s + now - mark, now

        if self.eval_row:
            self.log_evaluation()                # resumed: a kill may have come between state and log
        elif not (self.out / LOG_FILE).exists():
            self.eval_and_log()
        if self.counter["validate"] >= next_eval:            # resumed past a mark it owes an evaluation
            next_eval = mark_after(self.counter["validate"])
            self.eval_and_log()
        idle = 0
        while self.counter["validate"] < c.steps and len(self.store) < len(self.train_tasks):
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
        if self.evaluated_at != self.counter["validate"]:
            self.eval_and_log()
        if c.finetune:
            self.save_parser()
        tick()
        self.save()
        train = self.last_eval["train"]
        summary = {"env_steps": self.counter["validate"], "solved": len(self.store),
                   "eval_mean": round(train["eval_mean"], 4), "oracle_mean": round(train["oracle_mean"], 4)}
        if "held_out" in self.last_eval:
            summary["held_out_eval_mean"] = round(self.last_eval["held_out"]["eval_mean"], 4)
            summary["held_out_oracle_mean"] = round(self.last_eval["held_out"]["oracle_mean"], 4)
        summary["wall_s"] = round(self.wall_s, 1)
        summary["seconds"] = {k: round(v, 1) for k, v in self.seconds.items()}
        summary["challenges"] = dict(self.challenges)
        return summary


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
                 family: str | None = None) -> dict:
    """A learning run's parser (:func:`load_run_parser`) evaluated as :func:`evaluate_parser` on its
    training and held-out tasks, or on every task of ``family``."""
    cfg = run_config(run_dir)
    run_parser, wvf = load_run_parser(run_dir)
    if family is not None:
        from cerlla.domain.families import family_tasks

        sets = {"tasks": family_tasks(family)}
    else:
        train, held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed, cfg.task_ids)
        sets = {"train": train, "held_out": held_out}
    return evaluate_parser(run_parser.parser, wvf, sets, episodes, seed, StepCounter(), loop_guard)


class RunParser:
    """A finished (or interrupted) run's parser, for ``cerlla parse``."""

    def __init__(self, parser, store: ExampleStore):
        self.parser, self.store = parser, store

    def parse(self, instructions: list[str], wvf, beam: int = 0) -> list[dict]:
        """``[{"instruction", "expression", "goals", "confidence"}]``: the T=0 parse, the goals its
        composed WVF rewards (read off its values, :meth:`WVF.goal_signature`; ``[]`` when the
        parse is not a valid expression) and, with a ``beam`` of samples at T=1, the share of
        them that reward the same goals (``None`` without).  An instruction none of whose words
        the store ties to a symbol gets ``expression`` ``None`` and a ``note`` saying so: the
        run has learnt nothing it names."""
        from cerlla.domain.attributes import goals_of_mask

        rows: list[dict] = []
        greedy = self.parser.greedy(instructions) if not beam else [None] * len(instructions)
        for instruction, expression in zip(instructions, greedy):
            if not self.store.associated_symbols(instruction):
                rows.append({"instruction": instruction, "expression": None, "goals": [], "confidence": 0.0,
                             "note": "no word of this instruction ties to a symbol this run has learnt"})
                continue
            samples = []
            if beam:                                       # one pass: the T=0 parse is the beam's row 0
                expression, *samples = self.parser.samples(instruction, beam, 1.0, greedy_first=True)
            tree = parse_or_none(expression)
            mask = wvf.goal_signature(tree) if tree is not None else None
            confidence = None
            if beam and mask is not None:
                trees = [t for t in map(parse_or_none, samples) if t is not None]
                confidence = round(sum(wvf.goal_signature(t) == mask for t in trees) / max(len(trees), 1), 2)
            rows.append({"instruction": instruction, "expression": expression,
                         "goals": [list(g) for g in goals_of_mask(mask or 0)], "confidence": confidence})
        return rows


def goal_relation(goals: list[list[str]], task: Task | None) -> str | None:
    """How ``goals`` (``[[colour, type], ...]``) relate to ``task``'s goal set: ``"exact"``,
    ``"narrower"`` (a proper subset: "a key" for "a key or a red object"), ``"broader"`` (a
    proper superset), or ``"other"``; ``None`` without a task.  For evaluation only."""
    from cerlla.domain.attributes import mask_of_goals

    if task is None:
        return None
    mask, want = mask_of_goals(goals), task.goal_mask
    if mask == want:
        return "exact"
    return "narrower" if mask & want == mask else "broader" if mask & want == want else "other"


def judged(goals: list[list[str]], task: Task | None) -> dict:
    """``{"relation": goal_relation(...), "right": relation == "exact"}``, ``right`` ``None``
    (like ``relation``) without a task."""
    relation = goal_relation(goals, task)
    return {"relation": relation, "right": None if relation is None else relation == "exact"}


STATE_TYPES: dict[str, type | tuple[type, ...]] = {
    "config": dict, "counter": dict, "episodes": int, "wall_s": (int, float), "rng": dict, "tried": dict,
    "attempts": dict, "seconds": dict, "challenges": dict, "last_eval": dict, "evaluated_at": int,
    "eval_row": dict, "eval_rates": dict, "unfitted": list}
"""The keys of a run's ``state.json`` and their JSON types (:meth:`Learner.save` writes them all)."""
STATE_DEFAULTS: dict[str, Any] = {"eval_rates": {}, "unfitted": []}
"""Keys a run saved before they existed lacks (2026-12-17), and what such a run resumes with."""


def read_state(path: Path) -> dict:
    """A run's ``state.json``, or a ValueError naming the file and what is wrong with it."""
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as err:   # ValueError: bad JSON or UTF-8, a 5,000-digit number
        raise ValueError(f"{path}: not a readable run state ({type(err).__name__}: {str(err)[:200]}); "
                         "--overwrite starts the run again") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: a run state is a JSON object, got {type(state).__name__}")
    for key in state:
        if key not in STATE_TYPES:
            raise ValueError(f"{path}: unknown key {key!r}")
    for key, default in STATE_DEFAULTS.items():
        state.setdefault(key, type(default)(default))
    for key, kind in STATE_TYPES.items():
        if key not in state or not isinstance(state[key], kind) or isinstance(state[key], bool):
            raise ValueError(f"{path}: {key!r} is missing or not a {getattr(kind, '__name__', 'number')}")
    return state


def run_config(run_dir: str | Path) -> LearnConfig:
    """The config a learning run in ``run_dir`` was started with (from its ``state.json``)."""
    run = Path(run_dir)
    if not (run / STATE_FILE).exists():
        raise FileNotFoundError(f"{run} is not a learning run (no {STATE_FILE}); run `cerlla learn --out {run}`")
    saved = read_state(run / STATE_FILE)["config"]
    return LearnConfig(**{f.name: saved[f.name] for f in fields(LearnConfig) if f.name in saved})


def audit_examples(run_dir: str | Path) -> list[dict]:
    """The run's verified examples as ``[{"instruction", "expression", "goals", "relation", "right",
    "success", "env_steps"}]``: how the goals the expression's composed WVF rewards relate to its
    task's (:func:`judged`, against the run's task family); for evaluation only."""
    from cerlla.domain.attributes import goals_of_mask
    from cerlla.domain.families import family_tasks
    from cerlla.wvf.checkpoint import load_wvf

    cfg = run_config(run_dir)
    wvf, tasks = load_wvf(cfg.wvf), {t.instruction: t for t in family_tasks(cfg.family)}
    rows = []
    for example in ExampleStore(Path(run_dir) / STORE_FILE).examples.values():
        goals = [list(g) for g in goals_of_mask(wvf.goal_signature(parse(example.expression)))]
        rows.append({"instruction": example.instruction, "expression": example.expression, "goals": goals,
                     **judged(goals, tasks.get(example.instruction)), "success": example.success,
                     "env_steps": example.env_steps})
    return rows


PARSER_WEIGHTS = "model.safetensors"


def parser_dir(run: Path) -> Path | None:
    """The run's fine-tuned parser folder (``run/parser``), checked against the SHA-256 saved
    beside its weights (a :class:`~cerlla.io.CheckpointError` if it does not match); ``None`` if
    the run has none yet.  A kill between :meth:`Learner.save_parser`'s two renames leaves only
    ``parser.old``: it is put back."""
    saved, old = run / PARSER_DIR, run / f"{PARSER_DIR}.old"
    if not saved.exists() and old.exists():
        old.rename(saved)
    if not saved.exists():
        return None
    weights, sidecar = saved / PARSER_WEIGHTS, saved / f"{PARSER_WEIGHTS}.sha256"
    if not weights.exists():
        raise CheckpointError(f"{weights} is missing: --overwrite starts the run again")
    if sidecar.exists() and file_digest(weights) != sidecar.read_text().split()[0]:
        raise CheckpointError(f"{weights} is damaged: it does not match the checksum it was saved with ({sidecar.name}); "
                              "restore it, or resume the run without it (delete the folder: the store refits it)")
    return saved


def load_run_parser(run_dir: str | Path):
    """``(RunParser, WVF)`` of the run in ``run_dir``: its fine-tuned model if it has one,
    else its language model with its example store in the prompt."""
    from cerlla.parser.llm import LocalModel, make_model
    from cerlla.parser.parsers import FinetunedParser, InContextParser
    from cerlla.wvf.checkpoint import load_wvf

    run, cfg = Path(run_dir), run_config(run_dir)
    store = ExampleStore(run / STORE_FILE)
    parser: FinetunedParser | InContextParser
    if cfg.finetune:
        saved = parser_dir(run)
        if saved is None:
            raise FileNotFoundError(f"{run} has no fine-tuned parser yet ({PARSER_DIR}/ is written at its first "
                                    "evaluation and when the run ends)")
        parser = FinetunedParser(LocalModel(path=saved), store, constrained=cfg.constrained)
    else:
        parser = InContextParser(make_model(cfg.llm, cfg.base_url, timeout=cfg.timeout), store,
                                 constrained=cfg.constrained)
    return RunParser(parser, store), load_wvf(cfg.wvf)


def plot_learning(log_path: Path, png_path: Path) -> None:
    """T=0 success and the oracle's against validation steps, with tasks solved, as PNG."""
    import csv

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(log_path.open()))
    if not rows:
        return
    x = [int(r["env_steps"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(x, [float(r["eval_mean"]) for r in rows], marker="o", label="CERLLA (T=0 parse)")
    ax.plot(x, [float(r["oracle_mean"]) for r in rows], linestyle="--", label="oracle")
    ax.set_xlabel("environment steps (validation rollouts)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    twin = ax.twinx()
    twin.plot(x, [int(r["solved"]) for r in rows], color="grey", alpha=0.5, label="tasks solved")
    twin.set_ylabel("tasks with a verified example")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
