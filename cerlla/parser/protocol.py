"""The learning protocols (``paper``: as published; ``cerlla``: its additions) and
:class:`LearnConfig`, the settings of a learning run."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from cerlla.config import arg, precision_arg
from cerlla.domain.families import SPLITS, family_spec
from cerlla.env.loop_guard import LOOP_GUARD_HELP
from cerlla.parser.search import MAX_LEAVES
from cerlla.parser.vouching import MIN_RECORD

CHALLENGERS = 16
"""Untried candidates of a beam that may challenge the one that passed (``challenge``)."""
STUCK_ATTEMPTS = 2
"""Learning episodes an unsolved task may take before its beam also pairs the unused symbols
with those its words tie to (``atom_pairs``)."""
GOAL_WAVE = 2
"""Episodes played at once by goal verification while rivals are left (``verify="goals"``;
``--goal-wave``): the verdict is looked at after every wave, so the smaller the fewer steps past it.
On development data (the words split's 505 held-out sentences online from the seed-103 store,
seed 0, 20k steps, 2026-12-23) waves of 8 / 4 / 2 verified 266 / 309 / 342; on the 162 (seed 0)
all in 16,456 / 15,302 / 14,616 steps."""
GOAL_CONFIRM = 8
"""Least episodes the best candidate plays itself, once no rival is left, before goal verification keeps it."""
LEGACY_SETTINGS = {"verify": "rollouts", "respell": False, "analogy": False, "finetune_rounds": 4, "precision": "fp32",
                   "pooled_confirm": False, "goal_wave": 8}
"""What a run saved before a setting existed ran with, where that is not today's default."""
RESUME_KEYS = ("family", "tasks", "task_ids", "seed", "protocol", "llm", "wvf", "rollouts", "threshold", "search",
               "verify", "start_from")
"""Settings a resumed run must share with the run it continues."""
CERLLA_ADDITIONS = ("finetune", "augment", "constrained", "prefixes", "focus_unsolved", "dedupe", "sequential",
                    "curriculum", "greedy_first", "atoms", "atom_pairs", "challenge", "loop_guard", "respell",
                    "analogy", "pooled_confirm")
"""The ``cerlla`` protocol's on/off switches beyond the paper (all on by default, all off for
``paper``; ``analogy``, the analogy T=0 parse, since 2026-12-18); the grammar search (``search``)
and goal verification (``verify``) are the others, and the grounded T=0 parse (``ground``, off by
default; with ``analogy`` it answers where no stored form has as many slots)."""
T0_PARSES = ("run", "analogy", "grounded", "plain")
"""How a finished run's T=0 parse is read back (``cerlla parse|evaluate --t0-parse``): as its own
evaluations parsed (its ``ground`` and ``analogy``), the analogy parse, grounded, or plain greedy."""
RATE_ONLY = ("dedupe", "sequential", "challenge")
"""The additions that act on verification by success rate (``verify="rollouts"``) alone."""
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


PATH_SETTINGS = ("family", "wvf", "start_from")
"""The settings that name files (``family`` when a task file): recorded absolute, found again
after a move (:func:`cerlla.io.moved_with_run`)."""


def absolute_paths(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The paths among a run's ``settings`` (:data:`PATH_SETTINGS` and the run's own ``out``) as
    its ``state.json`` records them: absolute, so that ``cerlla parse --run`` and
    ``--start-from`` find the same files from any directory, and a run moved with its checkout
    finds them where they moved.  A run that recorded them relative (before 2026-12-25) reads
    them from the directory it is read from, as it did."""
    paths: dict[str, Any] = {"family": family_spec(settings["family"]), "out": str(Path(settings["out"]).absolute())}
    for key in PATH_SETTINGS:
        if key != "family" and settings.get(key):
            paths[key] = str(Path(settings[key]).absolute())
    return paths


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
    start_from: str | None = arg(None, "a learning run directory to begin from: its verified examples and its "
                                       "fine-tuned parser (learn new instructions online, e.g. a split's held-out "
                                       "tasks from `cerlla tasks --held-out --json`)")
    steps: int = arg(150_000, "budget of environment steps for validation rollouts")
    seed: int = arg(0, "random seed (task draws, sampling, layouts, the half split)")
    out: str = arg("runs/learn", "run directory: examples.jsonl, log.csv, curve.png, the parser's weights")
    wvf: str | None = arg(None, "WVF checkpoint directory (default: the shipped one)")
    base_url: str | None = arg(None, "OpenAI-compatible server for openai:MODEL, e.g. http://127.0.0.1:8000/v1")
    timeout: float = arg(60.0, "seconds to wait for an openai:MODEL server's reply (its connection: 10 s)")
    verify: str = arg("goals", "cerlla: how a candidate becomes a verified example: 'goals' (episodes are sent to "
                               "the goals on which the candidates still possible disagree, each settling whether its "
                               "goal is rewarded, until one goal set is left; its expression then wins at least "
                               f"--threshold of at least {GOAL_CONFIRM} episodes of its own; --rollouts episodes at "
                               "most per learning episode) or 'rollouts' (it wins at least --threshold of --rollouts "
                               "episodes; the default before 2026-12-18, and the paper protocol's)",
                      choices=("goals", "rollouts"))
    rivals: str = arg("all", "--verify goals: the candidates a right one is told apart from, beside the beam and "
                             "the atoms: 'all', the search over the symbols the instruction's words tie to and "
                             "every expression of at most two literals over the nine symbols (a new word may name "
                             "any of them); 'named', only the search over the symbols its words are tied to one "
                             "for one (ExampleStore.word_symbols): the store's ties trusted, fewer and cheaper "
                             "labels (development, the words split's 505 online in 20k steps: 432 against 368 "
                             "with 'all'), but a word naming a symbol it is not tied to can leave "
                             "a narrower reading uncontested", choices=("all", "named"))
    goal_wave: int = arg(GOAL_WAVE, "--verify goals: episodes played at once while rivals are left (fewer: the "
                                    "verdict sooner, in fewer steps; more: fewer, larger batches)")
    beam: int = arg(10, "candidates sampled per learning episode")
    temperature: float = arg(1.0, "sampling temperature while learning (evaluation uses 0)")
    rollouts: int | None = arg(None, "validation episodes per candidate "
                                        f"(default: {PAPER_ROLLOUTS} paper, {CERLLA_ROLLOUTS} cerlla)")
    threshold: float | None = arg(None, "success rate that makes a candidate a verified example "
                                           f"(default: {PAPER_THRESHOLD} paper, {CERLLA_THRESHOLD} cerlla)")
    eval_every: int = arg(25_000, "learning steps between temperature-0 evaluations on all tasks of the set")
    eval_episodes: int = arg(100, "episodes per task at each evaluation")
    finetune: bool = arg(True, "cerlla: fine-tune the local model on the verified examples (off: in-context)")
    finetune_steps: int = arg(12, "cerlla: gradient steps (batches of 8 from the store) in each round of a fine-tune")
    finetune_every: float = arg(0.25, "cerlla: fine-tune once the examples verified since the last fine-tune "
                                        "number this fraction of those fitted before (0: after every new example, "
                                        "the default before 2026-12-18 evening; always before an evaluation)")
    finetune_rounds: int = arg(1, "cerlla: most rounds of --finetune-steps in a fine-tune, until the greedy parse "
                                  "reproduces the new examples and a sample of the others (4 before 2026-12-18 "
                                  "evening; the evaluations' consolidation still checks every stored example)")
    finetune_layers: int = arg(6, "cerlla: fine-tune the top N transformer blocks only (0: all weights)")
    precision: str = precision_arg("cerlla: the language model's frozen blocks stored and run in bfloat16, the "
                                   "fine-tuned ones trained under bfloat16 autocast")
    augment: bool = arg(True, "cerlla: half of each fine-tuning batch is pairs made from the store by swapping a "
                               "word and its symbol for another of its kind (ExampleStore.substitutions)")
    focus_unsolved: bool = arg(True, "cerlla: draw learning tasks among those without a verified example while any remain")
    constrained: bool = arg(True, "cerlla: grammar-constrained decoding")
    prefixes: bool = arg(True, "cerlla: each sample's top-level prefixes are candidates too")
    dedupe: bool = arg(True, "cerlla, --verify rollouts: drop candidates whose goal set was already tried for "
                             "the task")
    sequential: bool = arg(True, "cerlla, --verify rollouts: stop rollouts once the verdict is decided; shortest "
                                 "first, stop at a pass")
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
    challenge: bool = arg(True, f"cerlla, --verify rollouts: after a pass, up to {CHALLENGERS} untried candidates "
                                "of the beam play "
                                "the same episodes; one that loses fewer of them is kept instead")
    respell: bool = arg(True, "cerlla: a verified expression is stored in one spelling of its goal set: among the "
                              "equally short candidates of that goal set and every order of their operands, those "
                              "whose symbols follow the order of the words they tie to, and of those the fine-tuned "
                              "model's likeliest (examples of one form then read alike)")
    ground: bool = arg(False, "cerlla: evaluate with the grounded temperature-0 parse (cerlla.parser.grounding): "
                              "a greedy parse that names a symbol tied to a word the instruction lacks, leaves out "
                              "one of its words', repeats one or rewards no goal is repaired from the grammar's "
                              "expressions over the words' tied symbols; off by default (no fresh evaluation of "
                              "it yet: docs/EVALUATION.md)")
    analogy: bool = arg(True, "cerlla: evaluate with the analogy temperature-0 parse (cerlla.parser.analogy): a "
                              "sentence whose greedy parse is not its verified goal set is read as the stored "
                              "sentences nearest in form were verified (their words tied to symbols as slots; an "
                              "edit costs what its word tells of the readings), the grounded parse where no "
                              "stored form has as many slots (--no-analogy: plain greedy; docs/EVALUATION.md)")
    pooled_confirm: bool = arg(True, "cerlla, --verify goals: a candidate whose goal set the store already holds "
                                     "(verified for another instruction) passes its own check with one won "
                                     f"episode, not {GOAL_CONFIRM}: how well a composed WVF acts is its "
                                     "expression's, measured when that example was verified; what is this "
                                     "instruction's own, which goals reward it, its labels settle (off: "
                                     f"{GOAL_CONFIRM} own episodes for every instruction, the default before "
                                     "2026-12-23)")
    vouch: bool = arg(False, "cerlla, --verify goals: a task whose words have each been in "
                             f"{MIN_RECORD} or more sentences whose zero-shot reading its episodes then verified "
                             "(and never in one read wrong), and whose T=0 parse is the analogy's with no doubt, "
                             "keeps that reading without its rivals ruled out, on its own episodes' check "
                             "(cerlla.parser.vouching): far fewer steps a sentence, on the run's record of "
                             "reading right; off: every rival ruled out by labels")
    loop_guard: bool = arg(True, "cerlla: " + LOOP_GUARD_HELP + "; in validation and evaluation, for CERLLA and the "
                                 "oracle alike")
    json: bool = arg(False, "print a JSON summary as the last line")
    resume: bool = arg(False, "continue the run in --out")
    overwrite: bool = arg(False, "start again in an --out that holds a run (its examples, state, log and parser are "
                                 "deleted); without it or --resume such an --out is refused")

    def refuse_conflicts(self) -> None:
        """A ValueError naming the flags of which one would be ignored: the paper protocol with
        cerlla's ``vouch`` or ``ground``, ``vouch`` without goal verification, ``ground`` beside the
        analogy parse (which answers grounded itself where no stored form has as many slots)."""
        if self.protocol == "paper" and (self.vouch or self.ground):
            raise ValueError("--protocol paper runs as published, without --vouch or --ground (cerlla's): drop "
                             "them, or use --protocol cerlla")
        if self.vouch and self.verify != "goals":
            raise ValueError(f"--vouch keeps a reading on goal verification's episodes: it needs --verify goals "
                             f"(got --verify {self.verify})")
        if self.ground and self.analogy:
            raise ValueError("--ground is the grounded T=0 parse in place of the analogy parse (on by default), "
                             "which already answers grounded where no stored form has as many slots: add "
                             "--no-analogy, or drop --ground")

    def effective(self) -> LearnConfig:
        """The paper protocol turns every cerlla addition off; the threshold and the rollouts get
        their protocol's defaults; the paths are made absolute (:func:`absolute_paths`)."""
        paper = self.protocol == "paper"
        changes: dict[str, Any] = (dict(dict.fromkeys(CERLLA_ADDITIONS, False), search="off", verify="rollouts",
                                        ground=False, vouch=False)
                                   if paper else {})
        if self.threshold is None:
            changes["threshold"] = PAPER_THRESHOLD if paper else CERLLA_THRESHOLD
        if self.rollouts is None:
            changes["rollouts"] = PAPER_ROLLOUTS if paper else CERLLA_ROLLOUTS
        return replace(self, **changes, **absolute_paths(asdict(self)))
