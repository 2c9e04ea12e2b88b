"""A learning run's directory: its files (store, state, log, fine-tuned parser), the schema
of its state, and reading a run back (its config, its parser, an audit of its store)."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

from cerlla.config import check_values, use_bf16
from cerlla.domain.expression import parse
from cerlla.domain.tasks import Task
from cerlla.io import CheckpointError, check_sidecar, moved_with_run
from cerlla.parser.parsers import FinetunedParser, InContextParser
from cerlla.parser.protocol import LEGACY_SETTINGS, PATH_SETTINGS, T0_PARSES, LearnConfig
from cerlla.parser.search import parse_or_none
from cerlla.parser.store import ExampleStore
from cerlla.plots import Line, plot_log

STORE_FILE = "examples.jsonl"
STATE_FILE = "state.json"
LOG_FILE = "log.csv"
PARSER_DIR = "parser"
"""The fine-tuned model's weights (``model.safetensors`` and its ``.sha256``), written at each
evaluation and when a cerlla-protocol run ends."""
RUN_FILES = (STORE_FILE, STATE_FILE, LOG_FILE, PARSER_DIR)
LOG_FIELDS = ("env_steps", "learning_episodes", "solved", "eval_mean", "oracle_mean", "held_out_eval_mean",
              "held_out_oracle_mean", "wall_s")


class RunParser:
    """A finished (or interrupted) run's parser, for ``cerlla parse``."""

    def __init__(self, parser, store: ExampleStore):
        self.parser, self.store = parser, store

    def parse(self, instructions: list[str], wvf, beam: int = 0, seed: int = 0) -> list[dict]:
        """``[{"instruction", "expression", "goals", "confidence", "agreement", "verified",
        "new_words"}]``: the T=0 parse, the goals its composed WVF rewards (read off its values,
        :meth:`WVF.goal_signature`; ``[]`` when the parse is not a valid expression), how sure it
        is, whether the run verified the instruction in rollouts with an expression that rewards
        the same goals (its store's example), and the words of the instruction no stored sentence
        holds, in order: what the run knows nothing of ("anything but" where it never met them),
        which no confidence here can weigh.

        For an analogy parse near the stored forms the confidence is the share of the store's
        evidence behind it (:meth:`GroundedParser.analogy_read`; the model is not run): a fine-tuned
        model's samples seldom write a reading it was never trained on, one made through
        constituents, so their agreement does not measure it.  Else, with a ``beam`` of samples at
        T=1, ``agreement`` is the share of them that reward the same goals (``None`` without), and
        the confidence is that agreement times how near the sentence is to the stored forms
        (:meth:`GroundedParser.nearness`; 1 for a parser that reads no analogies): the samples
        agree on a form the model never saw as readily as on one it did.  Each instruction's beam
        is drawn from ``seed`` and the instruction alone, so it gets the same confidence every
        time, alone or among others.  An instruction none of whose words the store ties to a
        symbol gets ``expression`` ``None`` and a ``note`` saying so: the run has learnt nothing
        it names."""
        import zlib

        import torch

        from cerlla.domain.attributes import goals_of_mask

        analogy_read = getattr(self.parser, "analogy_read", lambda instruction: None)
        nearness = getattr(self.parser, "nearness", lambda instruction: 1.0)
        vocabulary = self.store.vocabulary()
        by_analogy: dict[str, tuple[str, float | None] | None] = {i: analogy_read(i) for i in instructions}
        modelled = [i for i in instructions if by_analogy[i] is None]
        greedy = dict(zip(modelled, self.parser.greedy(modelled))) if modelled and not beam else {}
        rows: list[dict] = []

        def new_words(instruction: str) -> list[str]:
            return [word for word in dict.fromkeys(instruction.split()) if word not in vocabulary]

        for instruction in instructions:
            if not self.store.associated_symbols(instruction):
                rows.append({"instruction": instruction, "expression": None, "goals": [], "confidence": 0.0,
                             "agreement": None, "verified": False, "new_words": new_words(instruction),
                             "note": "no word of this instruction ties to a symbol this run has learnt"})
                continue
            samples: list[str] = []
            confidence: float | None = None
            agreement: float | None = None
            read = by_analogy[instruction]
            if read is not None and read[1] is not None:   # the model's samples do not measure it
                expression, confidence = read[0], round(read[1], 2)
            elif beam:                                     # one pass: the T=0 parse is the beam's row 0
                with torch.random.fork_rng():              # the caller's random state is left as it was
                    torch.manual_seed((seed << 32) | zlib.crc32(instruction.encode()))
                    expression, *samples = self.parser.samples(instruction, beam, 1.0, greedy_first=True)
            else:
                expression = read[0] if read is not None else greedy[instruction]
            tree = parse_or_none(expression)
            mask = wvf.goal_signature(tree) if tree is not None else None
            if samples and mask is not None:
                trees = [t for t in map(parse_or_none, samples) if t is not None]
                agreement = sum(wvf.goal_signature(t) == mask for t in trees) / max(len(trees), 1)
                confidence = round(agreement * nearness(instruction), 2)
                agreement = round(agreement, 2)
            verified = mask is not None and self.store.verified_goals(instruction, wvf.goal_signature) == mask
            rows.append({"instruction": instruction, "expression": expression,
                         "goals": [list(g) for g in goals_of_mask(mask or 0)], "confidence": confidence,
                         "agreement": agreement, "verified": verified, "new_words": new_words(instruction)})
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


SURE = 0.9
"""A confidence at or above which a parse is called sure in :func:`calibration`."""


def calibration(rows: list[dict], key: str = "confidence") -> dict | None:
    """How well ``key`` (``"confidence"``, or the beam's ``"agreement"``) tells right parses from
    wrong among ``rows`` judged against their tasks (:func:`judged`): ``{"right", "wrong"}`` (how
    many of each), their mean ``key``, ``auroc`` (the chance that a right parse has the higher
    ``key`` than a wrong one, ties half: Mann-Whitney U over both counts; None without both kinds),
    and ``sure`` / ``sure_right`` (parses at ``key`` >= :data:`SURE`, and how many are right).
    Rows with no task or no ``key`` do not count; None when none counts.  For evaluation only."""
    from scipy.stats import mannwhitneyu

    scored = [(row[key], row["right"]) for row in rows if row.get(key) is not None and row.get("right") is not None]
    if not scored:
        return None
    right = [value for value, ok in scored if ok]
    wrong = [value for value, ok in scored if not ok]

    def mean(values: list[float]) -> float | None:
        return round(sum(values) / len(values), 3) if values else None

    auroc = (round(float(mannwhitneyu(right, wrong).statistic) / (len(right) * len(wrong)), 3)
             if right and wrong else None)
    return {"right": len(right), "wrong": len(wrong), "right_mean": mean(right), "wrong_mean": mean(wrong),
            "auroc": auroc, "sure": sum(value >= SURE for value, _ in scored),
            "sure_right": sum(value >= SURE and ok for value, ok in scored)}


STATE_TYPES: dict[str, type | tuple[type, ...]] = {
    "config": dict, "counter": dict, "episodes": int, "wall_s": (int, float), "rng": dict, "tried": dict,
    "attempts": dict, "seconds": dict, "challenges": dict, "last_eval": dict, "evaluated_at": int,
    "eval_row": dict, "eval_rates": dict, "unfitted": list, "labels": dict, "readings": dict, "word_record": list,
    "wvf_sha256": str}
"""The keys of a run's ``state.json`` and their JSON types (:meth:`Learner.save` writes them all)."""
STATE_DEFAULTS: dict[str, Any] = {"eval_rates": {}, "unfitted": [], "labels": {}, "readings": {}, "word_record": [],
                                  "wvf_sha256": ""}
"""Keys a run saved before they existed lacks (2026-12-17, labels 2026-12-18, the readings and their
record of ``vouch`` 2026-12-24, the SHA-256 of its WVF checkpoint 2026-12-25), and what such a run
resumes with."""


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
            raise ValueError(f"{path}: {key!r} is missing or not of type {getattr(kind, '__name__', 'number')}")
    record = state["word_record"]
    if len(record) not in (0, 2) or not all(isinstance(marks, dict) and all(
            isinstance(n, int) and not isinstance(n, bool) for n in marks.values()) for marks in record):
        raise ValueError(f"{path}: 'word_record' is [right marks, wrong marks], two {{word: count}} objects")
    check_values(LearnConfig, state["config"], f"{path}, config")
    return state


def run_config(run_dir: str | Path) -> LearnConfig:
    """The config a learning run in ``run_dir`` was started with (from its ``state.json``)."""
    run = Path(run_dir)
    if not (run / STATE_FILE).exists():
        raise FileNotFoundError(f"{run} is not a learning run (no {STATE_FILE}); run `cerlla learn --out {run}`")
    saved = moved_with_run({**LEGACY_SETTINGS, **read_state(run / STATE_FILE)["config"]}, PATH_SETTINGS, run)
    return LearnConfig(**{f.name: saved[f.name] for f in fields(LearnConfig) if f.name in saved})


def audit_examples(run_dir: str | Path) -> list[dict]:
    """The run's verified examples as ``[{"instruction", "expression", "goals", "relation", "right",
    "success", "env_steps", "vouched"}]``: how the goals the expression's composed WVF rewards relate to its
    task's (:func:`judged`, against the run's task family), and whether it was kept on the run's
    record of its readings (``--vouch``); for evaluation only."""
    from cerlla.domain.attributes import goals_of_mask
    from cerlla.domain.families import family_tasks
    from cerlla.wvf.checkpoint import load_wvf

    cfg = run_config(run_dir)
    wvf, tasks = load_wvf(cfg.wvf), {t.instruction: t for t in family_tasks(cfg.family)}
    rows = []
    for example in ExampleStore(Path(run_dir) / STORE_FILE, read_only=True).examples.values():
        goals = [list(g) for g in goals_of_mask(wvf.goal_signature(parse(example.expression)))]
        rows.append({"instruction": example.instruction, "expression": example.expression, "goals": goals,
                     **judged(goals, tasks.get(example.instruction)), "success": example.success,
                     "env_steps": example.env_steps, "vouched": example.vouched})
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
    weights = saved / PARSER_WEIGHTS
    if not weights.exists():
        raise CheckpointError(f"{weights} is missing: --overwrite starts the run again")
    check_sidecar(weights)
    return saved


def load_run_parser(run_dir: str | Path, t0_parse: str = "run"):
    """``(RunParser, WVF)`` of the run in ``run_dir``: its fine-tuned model if it has one,
    else its language model with its example store in the prompt.  ``t0_parse``: its T=0 parse
    is ``"analogy"`` or ``"grounded"`` (:class:`~cerlla.parser.grounding.GroundedParser`), ``"plain"``
    greedy, or as the run's own evaluations parsed (``"run"``: its ``ground`` and ``analogy`` settings)."""
    from cerlla.parser.llm import LocalModel, make_model
    from cerlla.parser.parsers import FinetunedParser, InContextParser
    from cerlla.wvf.checkpoint import load_wvf

    if t0_parse not in T0_PARSES:
        raise ValueError(f"t0_parse is one of {', '.join(T0_PARSES)}, got {t0_parse!r}")
    run, cfg = Path(run_dir), run_config(run_dir)
    store = ExampleStore(run / STORE_FILE, read_only=True)
    parser: FinetunedParser | InContextParser
    if cfg.finetune:
        saved = parser_dir(run)
        if saved is None:
            raise FileNotFoundError(f"{run} has no fine-tuned parser yet ({PARSER_DIR}/ is written at its first "
                                    "evaluation and when the run ends)")
        parser = FinetunedParser(LocalModel(path=saved), store, constrained=cfg.constrained,
                                 layers=cfg.finetune_layers, bf16=use_bf16(cfg.precision))   # as the run ran it
    else:
        parser = InContextParser(make_model(cfg.llm, cfg.base_url, timeout=cfg.timeout), store,
                                 constrained=cfg.constrained)
    wvf = load_wvf(cfg.wvf)
    analogy = t0_parse == "analogy" or t0_parse == "run" and cfg.analogy
    if analogy or t0_parse == "grounded" or t0_parse == "run" and cfg.ground:
        from cerlla.parser.grounding import GroundedParser

        return RunParser(GroundedParser(parser, wvf.goal_signature, analogy=analogy), store), wvf
    return RunParser(parser, store), wvf


LEARNING_LINES = (Line("eval_mean", "CERLLA (T=0 parse)", {"marker": "o"}),
                  Line("oracle_mean", "oracle", {"linestyle": "--"}),
                  Line("solved", "tasks solved", {"color": "grey", "alpha": 0.5}, right=True))
"""A learning run's curve (``curve.png``): T=0 success and the oracle's, with tasks solved."""


def plot_learning(log_path: Path, png_path: Path) -> None:
    """:data:`LEARNING_LINES` of a learning run's log against validation steps, as PNG."""
    plot_log(log_path, png_path, LEARNING_LINES, "environment steps (validation rollouts)",
             right_label="tasks with a verified example")
