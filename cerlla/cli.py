"""The ``cerlla`` command: one sub-command per job, one config dataclass each."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cerlla.baseline import ENCODERS, VIEWS
from cerlla.config import add_config, arg, config_from_args
from cerlla.domain.families import SPLITS
from cerlla.env.loop_guard import LOOP_GUARD_HELP
from cerlla.parser.protocol import T0_PARSES

# ---------------------------------------------------------------- tasks

FAMILY_HELP = ("task family: 'paper' (the 162), 'extended' (the generated English family) or a JSON/JSONL file "
               "of {\"instruction\", \"goals\": [[colour, type], ...]} or {\"instruction\", \"expression\"}")


@dataclass
class TasksConfig:
    """List a task family: instructions, ground-truth expressions and goal sets."""

    family: str = arg("paper", FAMILY_HELP)
    tasks: str = arg("all", "the family's tasks, or the training part of a split (as `cerlla learn --tasks`)",
                     choices=SPLITS)
    held_out: bool = arg(False, "the split's held-out part instead of its training part")
    seed: int = arg(0, "the seed of the 'half' split")
    json: bool = arg(False, "print a JSON list of {instruction, expression, goals} (a task file `--family` reads)")


def run_tasks(cfg: TasksConfig) -> None:
    from cerlla.domain.families import split_tasks

    train, held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed)
    tasks = held_out if cfg.held_out else train
    if not tasks:
        raise ValueError(f"--tasks {cfg.tasks} holds no held-out tasks; choose a split (half, forms, words, random)")
    if cfg.json:
        print(json.dumps([t.to_json() for t in tasks]))
        return
    width = max(len("instruction"), *(len(t.instruction) for t in tasks))
    shown = [t.expression or "(goals)" for t in tasks]
    column = max(len("expression"), *(len(e) for e in shown))
    print(f"{'#':>4}  {'instruction':<{width}}  {'expression':<{column}}  goals")
    for i, (t, expression) in enumerate(zip(tasks, shown)):
        print(f"{i:>4}  {t.instruction:<{width}}  {expression:<{column}}  {len(t.goals):>2} object{'s' if len(t.goals) > 1 else ''}")


# ---------------------------------------------------------------- episode

def check_out_file(out: str) -> None:
    """A ValueError naming ``--out`` unless a file can be written there: called before the work
    whose result it is, so that a missing folder is said at once, not after the episode."""
    path = Path(out)
    folder = path.parent
    if path.is_dir():
        raise ValueError(f"--out {out} is a directory: give a file name, e.g. --out {path / 'episode.gif'}")
    if not folder.exists():
        raise ValueError(f"--out {out}: the folder {folder} does not exist; create it or choose another --out")
    if not folder.is_dir():
        raise ValueError(f"--out {out}: {folder} is a file, not a folder; choose another --out")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: the folder {folder} is not writable; choose another --out")


@dataclass
class EpisodeConfig:
    """Play one episode in the Minigrid environment and save it as a GIF."""

    task: str | None = arg(None, "the instruction (default: a random task)")
    seed: int = arg(0, "random seed of the layout and of the random policy")
    out: str = arg("episode.gif", "where to write the GIF")


def run_episode(cfg: EpisodeConfig) -> None:
    import numpy as np

    from cerlla.domain.attributes import OBJECTS
    from cerlla.env.pickup import PickUpObjectEnv
    from cerlla.env.render import caption_frame, save_gif

    check_out_file(cfg.out)
    env = PickUpObjectEnv(task=cfg.task)
    obs, _ = env.reset(seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    print(f"mission: {obs['mission']}\n{env.pprint_grid()}")
    frames = [caption_frame(obs["image"], obs["mission"])]
    names = [a.name for a in env.actions]
    for step in range(1, env.max_steps + 1):
        action = int(rng.integers(7))
        obs, reward, terminated, truncated, info = env.step(action)
        outcome = ""
        if terminated:
            outcome = f"picked the {' '.join(OBJECTS[info['picked']])}: {'success' if info['success'] else 'failure'}"
        frames.append(caption_frame(obs["image"], f"{obs['mission']}\nstep {step}: {names[action]} {outcome}"))
        if terminated or truncated:
            break
    print(f"random policy, {step} steps: {outcome or 'truncated'}")
    save_gif(frames, cfg.out)
    print(f"wrote {cfg.out}")


# ---------------------------------------------------------------- world value functions

def run_pretrain(cfg) -> None:
    from cerlla.wvf.pretrain import Pretrainer

    result = Pretrainer(cfg).run(progress=lambda line: print(line, flush=True))
    print(json.dumps(result))


T0_HELP = ("with --run: its T=0 parse, 'analogy' (read as the stored sentences nearest in form were verified: "
           "cerlla.parser.analogy), 'grounded' (checked against the words' tied symbols: cerlla.parser.grounding), "
           "'plain' greedy, or 'run': as the run's own evaluations parsed")


@dataclass
class EvaluateConfig:
    """Success of the basis WVFs (and, with --oracle, of the oracle on every task), batched."""

    wvf: str | None = arg(None, "WVF checkpoint directory (default: the shipped one)")
    oracle: bool = arg(False, "also run the oracle agent (ground-truth expressions) on every task of the family")
    family: str | None = arg(None, FAMILY_HELP + " (default: paper; with --run, the run's own tasks)")
    episodes: int = arg(100, "episodes per task")
    seed: int = arg(0, "random seed of the layouts")
    json: bool = arg(False, "print the result as JSON")
    loop_guard: bool = arg(True, LOOP_GUARD_HELP)
    exact: bool = arg(False, "evaluate exact WVFs (value iteration on each frame, the checkpoint's discount "
                             "and penalty) instead of the learned ones: the ceiling of these episodes; slow")
    run: str | None = arg(None, "evaluate this `cerlla learn` run's T=0 parser instead (its WVFs, its training "
                                   "and held-out tasks, or --family's), beside the oracle on the same episodes")
    t0_parse: str = arg("run", T0_HELP, choices=T0_PARSES)


def run_evaluate(cfg: EvaluateConfig) -> None:
    ignored = ([f for f, on in (("--wvf", cfg.wvf), ("--exact", cfg.exact), ("--oracle", cfg.oracle)) if on]
               if cfg.run else ["--t0-parse"] if cfg.t0_parse != "run" else [])
    if ignored:
        raise ValueError(f"{', '.join(ignored)} {'is' if len(ignored) == 1 else 'are'} "
                         + ("for the WVFs' own evaluation: --run evaluates the run's parser on its own WVFs, beside "
                            "the oracle" if cfg.run else "for --run (a learning run's T=0 parse)"))
    if cfg.family and not (cfg.run or cfg.oracle):
        raise ValueError("--family chooses the tasks of --oracle (or of --run): add one of them")
    if cfg.run:
        from cerlla.parser.evaluation import evaluate_run

        result = evaluate_run(cfg.run, cfg.episodes, cfg.seed, cfg.loop_guard, cfg.family, cfg.t0_parse)
        summary = {name: {k: round(v[k], 4) for k in ("eval_mean", "oracle_mean")} for name, v in result.items()}
        if cfg.json:
            print(json.dumps({"run": cfg.run, "loop_guard": cfg.loop_guard, "episodes": cfg.episodes,
                              "t0_parse": cfg.t0_parse, **summary}))
            return
        for name, row in summary.items():
            print(f"{name}: T=0 parse {row['eval_mean']:.2%}, oracle {row['oracle_mean']:.2%} "
                  f"({'loop guard' if cfg.loop_guard else 'plain greedy'}, {cfg.episodes} episodes a task)")
        return
    import time

    import numpy as np

    from cerlla.domain.families import family_tasks
    from cerlla.steps import StepCounter
    from cerlla.wvf.checkpoint import load_wvf
    from cerlla.wvf.evaluate import basis_success, oracle_success

    wvf = load_wvf(cfg.wvf)
    q_values = wvf.q_values
    if cfg.exact:
        from functools import partial

        from cerlla.env.layout import WRONG_REWARD
        from cerlla.wvf.config import PretrainConfig
        from cerlla.wvf.exact import optimal_q

        train = {"gamma": PretrainConfig.gamma, "penalty": PretrainConfig.penalty,
                 "min_reward": WRONG_REWARD, **wvf.pretrain_config}        # (checkpoints before --min-reward: 0)
        q_values = partial(optimal_q, gamma=train["gamma"], penalty=train["penalty"], min_reward=train["min_reward"])
    family = family_tasks(cfg.family or "paper") if cfg.oracle else []      # a bad task file: said before the work
    counter, start = StepCounter(), time.perf_counter()
    basis = basis_success(q_values, cfg.episodes, cfg.seed, counter, loop_guard=cfg.loop_guard)
    tasks = (oracle_success(q_values, cfg.episodes, cfg.seed + 1, counter, family, loop_guard=cfg.loop_guard)
             if cfg.oracle else {})
    scores = list((tasks or basis).values())
    result = {"basis": basis, "tasks": tasks, "mean": float(np.mean(scores)),
              "pretrain_steps": wvf.pretrain_steps, "eval_steps": counter["eval"], "loop_guard": cfg.loop_guard,
              "exact": cfg.exact,
              "wall_s": round(time.perf_counter() - start, 1)}
    if cfg.json:
        print(json.dumps(result))
        return
    for attribute, rate in basis.items():
        print(f"basis {attribute:<7} {rate:6.1%}")
    if tasks:
        worst = sorted(tasks.items(), key=lambda kv: kv[1])[:5]
        print(f"oracle mean over {len(tasks)} tasks: {result['mean']:.1%}; worst: "
              + ", ".join(f"{t!r} {r:.0%}" for t, r in worst))
    print(f"pretrain steps {wvf.pretrain_steps:,}; {counter['eval']:,} evaluation steps in {result['wall_s']} s")


@dataclass
class RenderConfig:
    """Save one episode of a composed WVF policy as a GIF."""

    expression: str = arg("", "the Boolean expression over Symbol_0..Symbol_8 (or attribute names)", required=True)
    task: str | None = arg(None, "the instruction (default: a random task)")
    wvf: str | None = arg(None, "WVF checkpoint directory (default: the shipped one)")
    seed: int = arg(0, "random seed of the layout")
    out: str = arg("episode.gif", "where to write the GIF")
    loop_guard: bool = arg(True, LOOP_GUARD_HELP)


def run_render(cfg: RenderConfig) -> None:
    import numpy as np

    from cerlla.domain.attributes import OBJECTS
    from cerlla.domain.expression import parse
    from cerlla.env.loop_guard import LoopGuard
    from cerlla.env.pickup import PickUpObjectEnv
    from cerlla.env.render import caption_frame, save_gif
    from cerlla.wvf.checkpoint import load_wvf
    from cerlla.wvf.compose import action_values

    check_out_file(cfg.out)
    wvf = load_wvf(cfg.wvf)
    tree = parse(cfg.expression)
    env = PickUpObjectEnv(task=cfg.task)
    obs, _ = env.reset(seed=cfg.seed)
    guard, only = LoopGuard(1, enabled=cfg.loop_guard), np.zeros(1, dtype=np.int64)
    caption = f"{obs['mission']}\n{cfg.expression}"
    frames, outcome = [caption_frame(obs["image"], caption)], "truncated"
    while True:
        view = obs["image"][None]
        q_min, q_max = wvf.q_values(view)
        action = int(guard.act(only, view, action_values(wvf.compose(tree, q_min, q_max)))[0])
        obs, _, terminated, truncated, info = env.step(action)
        if terminated:
            outcome = f"picked the {' '.join(OBJECTS[info['picked']])}: {'success' if info['success'] else 'failure'}"
        frames.append(caption_frame(obs["image"], f"{caption}\nstep {env.step_count}: {outcome if terminated else ''}"))
        if terminated or truncated:
            break
    save_gif(frames, cfg.out)
    print(f"{obs['mission']!r} with {cfg.expression!r}: {outcome} after {env.step_count} steps; wrote {cfg.out}")


@dataclass
class ExplainConfig:
    """Print the goal set an expression selects under the checkpoint's hidden symbol map."""

    expression: str = arg("", "the Boolean expression", positional=True, required=True)
    wvf: str | None = arg(None, "WVF checkpoint directory (default: the shipped one)")
    json: bool = arg(False, "print the result as JSON")


def run_explain(cfg: ExplainConfig) -> None:
    from cerlla.domain.attributes import goals_of_mask
    from cerlla.domain.expression import evaluate, operands_of, parse, to_string
    from cerlla.wvf.checkpoint import load_wvf

    wvf = load_wvf(cfg.wvf)
    tree = parse(cfg.expression)
    goals = goals_of_mask(evaluate(tree, wvf.symbol_map))
    if cfg.json:
        print(json.dumps({"expression": to_string(tree), "goals": [list(g) for g in goals]}))
        return
    meaning = {s: a for s, a in wvf.symbol_map.items() if s in operands_of(tree)}
    print(f"{to_string(tree)}\n  symbols: " + ", ".join(f"{s} = {a}" for s, a in sorted(meaning.items())))
    print(f"  goals ({len(goals)}): " + ", ".join(" ".join(g) for g in goals))


# ---------------------------------------------------------------- bench

@dataclass
class BenchEnvConfig:
    """Steps per second of the Minigrid environment and of the batched twin (random actions): RGB
    frames copied out, RGB in the twin's own buffers, and cell codes (symbolic mode)."""

    num_envs: int = arg(256, "environments in the batched twin")
    seconds: float = arg(3.0, "seconds to time each implementation")
    seed: int = arg(0, "random seed")
    json: bool = arg(False, "print the result as JSON")


def run_bench_env(cfg: BenchEnvConfig) -> None:
    from cerlla.env.bench import bench_env

    result = bench_env(num_envs=cfg.num_envs, seconds=cfg.seconds, seed=cfg.seed)
    if cfg.json:
        print(json.dumps(result))
    else:
        bound = result["copy_bound_frames_per_s"]
        print(f"minigrid: {result['minigrid_steps_per_s']:,.0f} steps/s\n"
              f"copying a 56x56x3 frame into a buffer (the memory-bandwidth bound): {bound:,.0f} frames/s")
        for name, what in (("vector", "RGB, a fresh frame a step"), ("vector_view", "RGB, its own buffers"),
                           ("symbolic", "cell codes, its own buffers")):
            print(f"batched twin ({cfg.num_envs} envs, {what}): {result[name + '_steps_per_s']:,.0f} steps/s "
                  f"({result[name + '_of_bound']:.1%} of the bound)")


@dataclass
class BenchParseConfig:
    """Latency of the local parser: a beam of candidates (constrained sampling) and a greedy parse;
    and the cost of fine-tuning it: one gradient step on a batch of 8 pairs with the frozen blocks
    cached, against transformers' whole forward pass with the same blocks trained, and the check
    that the parse reproduces 16 pairs, one teacher-forced pass against greedy decoding."""

    beam: int = arg(10, "candidates per beam")
    repeats: int = arg(10, "instructions timed (each a different task)")
    finetune_repeats: int = arg(5, "times each fine-tuning cost is measured (the median is reported)")
    run: str | None = arg(None, "a `cerlla learn` run whose fine-tuned parser to time (default: the untouched model); "
                                "then `cerlla parse` of it on sentences it never verified, the first (which also "
                                "learns the store's analogies) and the rest apart")
    json: bool = arg(False, "print the result as JSON")


def run_bench_parse(cfg: BenchParseConfig) -> None:
    from cerlla.parser.bench import bench_parse

    result = bench_parse(cfg.beam, cfg.repeats, cfg.run, cfg.finetune_repeats,
                         progress=lambda m: print(m, file=sys.stderr))
    print(json.dumps(result) if cfg.json else "\n".join(f"{k}: {v}" for k, v in result.items()))


@dataclass
class BenchBaselineConfig:
    """Cost of the baseline agent: one learner update (batch 64) and one acting step of its 16
    rooms, at each width."""

    encoder: str = arg("gru", "instruction encoder: 'gru' or 'mpnet'", choices=ENCODERS)
    channels: str = arg("32,128", "comma-separated widths to time (BabyAI: 128)")
    view: str = arg("room", "what the network sees: 'room', the paper's 7x7 cells from above, or 'egocentric', "
                            "9x9 cells around the agent", choices=VIEWS)
    updates: int = arg(30, "updates timed at each width (the median is reported)")
    json: bool = arg(False, "print the result as JSON (one object per width, in a list)")


def run_bench_baseline(cfg: BenchBaselineConfig) -> None:
    from cerlla.baseline.bench import bench_updates

    results = [bench_updates(cfg.encoder, int(c), cfg.updates, view=cfg.view) for c in cfg.channels.split(",")]
    if cfg.json:
        print(json.dumps(results))
    else:
        for r in results:
            print(f"{r['encoder']}, {r['channels']} channels, {r['view']} view: update {r['update_ms']} ms "
                  f"(batch {r['batch']}), acting step {r['collect_ms']} ms ({r['num_envs']} rooms), "
                  f"{r['threads']} threads")


@dataclass
class BenchSB3Config:
    """The baseline agent's DQN loop against Stable-Baselines3's DQN: the same network (GRU
    encoder) on the same tasks and settings, side by side in one run (needs the sb3 extra)."""

    family: str = arg("paper", "task family: 'paper', 'extended' or a JSON/JSONL task file")
    channels: int = arg(32, "channels of every convolution (BabyAI: 128)")
    env_steps: int = arg(4_096, "environment steps timed for each loop, acting and updating (one update per 4)")
    learning_starts: int = arg(1_024, "environment steps of acting before the timed part (fills the replay)")
    seed: int = arg(0, "random seed of both")
    json: bool = arg(False, "print the result as JSON")


def run_bench_sb3(cfg: BenchSB3Config) -> None:
    from cerlla.baseline.sb3 import bench_against_sb3

    r = bench_against_sb3(cfg.family, cfg.channels, cfg.env_steps, cfg.learning_starts, cfg.seed)
    if cfg.json:
        print(json.dumps(r))
        return
    for name, label in (("cerlla", "cerlla (twin, cell codes, double DQN)"), ("sb3", "Stable-Baselines3 DQN")):
        s = r[name]
        print(f"{label}: {s['updates_per_s']} updates/s, {s['env_steps_per_s']} env steps/s over {r['env_steps']:,} "
              f"steps ({s['updates']} updates, {s['seconds']} s); one update alone {s['update_ms']} ms")
    print(f"cerlla / SB3: {r['ratio']['updates_per_s']}x the updates per second of the training loop, "
          f"{r['ratio']['update_ms']}x for an update alone ({r['channels']} channels, batch {r['batch']}, "
          f"{r['num_envs']} rooms, {r['threads']} threads)")
    print(f"the network alone (a forward pass without gradient, one with its backward): {r['network_floor_ms']} ms, "
          f"so no update with it can be more than {r['ceiling']['update_ms']}x faster than SB3's")


# ---------------------------------------------------------------- main

COMMANDS: dict[str, tuple[type, Callable]] = {
    "tasks": (TasksConfig, run_tasks),
    "episode": (EpisodeConfig, run_episode),
    "evaluate": (EvaluateConfig, run_evaluate),
    "render": (RenderConfig, run_render),
    "explain": (ExplainConfig, run_explain),
}
GROUPS: dict[str, tuple[str, dict[str, tuple[type, Callable]]]] = {
    "bench": ("benchmarks of speed and sample efficiency", {"env": (BenchEnvConfig, run_bench_env),
                                                            "parse": (BenchParseConfig, run_bench_parse),
                                                            "baseline": (BenchBaselineConfig, run_bench_baseline),
                                                            "sb3": (BenchSB3Config, run_bench_sb3)}),
}


def run_learn(cfg) -> None:
    from cerlla.parser.learn import Learner

    summary = Learner(cfg, progress=lambda m: print(m, file=sys.stderr if cfg.json else sys.stdout,
                                                    flush=True)).run()
    print(json.dumps(summary) if cfg.json else "\n".join(f"{k}: {v}" for k, v in summary.items()))


@dataclass
class ParseConfig:
    """Parse instructions with a learning run's parser; goals are read off the composed WVF's values."""

    instructions: list[str] = arg((), "instructions to parse; '-' alone: read them from standard input, one a "
                                      "line, each answered as it comes (the model loaded once)", positional=True)
    run: str = arg("runs/learn", "the run directory of `cerlla learn`")
    all: bool = arg(False, "parse every task of the run's family and count the parses that select exactly the "
                           "task's goals")
    examples: bool = arg(False, "audit the run's verified examples instead of parsing: which select exactly "
                                "their task's goals")
    family: str | None = arg(None, "with --all: parse this family's tasks (default: the run's own), e.g. "
                                      "'extended' for a run that learnt the paper's; else the family whose tasks "
                                      "the instructions are judged against")
    beam: int = arg(10, "(not with --all) samples at T=1 whose agreement with the T=0 parse, times how near the sentence is to "
                        "the stored forms (1 within CHECK_DISTANCE word edits, 0 where none has as many slots), is "
                        "its confidence; an analogy parse "
                        "read near the stored forms, every word it leaves unread stored and tied to nothing, gets "
                        "instead the share of the store's evidence behind it (its nearest forms' readings, its "
                        "constituents' precision), and the model is not run")
    seed: int = arg(0, "seed of the beam's samples (with the instruction: the same sentence, the same confidence)")
    t0_parse: str = arg("run", T0_HELP.removeprefix("with --run: "), choices=T0_PARSES)
    json: bool = arg(False, "print a JSON list of {instruction, expression, goals, confidence, agreement (the "
                            "beam's), verified, new_words (no stored sentence holds them), relation, right, "
                            "split} (with '-': one such object a line)")


STDIN = "-"
"""The instruction that makes `cerlla parse` read its instructions from standard input."""


def run_parse(cfg: ParseConfig) -> None:
    stream = STDIN in cfg.instructions
    if stream and (len(cfg.instructions) > 1 or cfg.all or cfg.examples):
        raise ValueError(f"'{STDIN}' reads the instructions from standard input: give it alone, without "
                         "other instructions, --all or --examples")
    if cfg.instructions and (cfg.all or cfg.examples):
        raise ValueError(f"{'--all parses the family' if cfg.all else '--examples audits the store'} instead of "
                         "given instructions: give one or the other")
    from cerlla.domain.families import family_tasks, split_tasks
    from cerlla.parser.run import audit_examples, judged, load_run_parser, run_config

    run = run_config(cfg.run)
    train, held_out = split_tasks(run.family, run.tasks, run.seed, run.task_ids)
    half = {t.instruction: "train" for t in train} | {t.instruction: "held_out" for t in held_out}
    if cfg.examples:
        rows = [{**row, "split": half.get(row["instruction"], "new")} for row in audit_examples(cfg.run)]
        return show_parses(rows, cfg.json)
    tasks = {t.instruction: t for t in family_tasks(cfg.family or run.family)}
    instructions = list(tasks) if cfg.all else list(cfg.instructions)
    if not instructions:
        raise ValueError("give instructions, '-' to read them from standard input, or --all, or --examples")
    parser, wvf = load_run_parser(cfg.run, cfg.t0_parse)

    def parsed(batch: list[str]) -> list[dict]:
        """Each row judged against its task of the family, if any, and named by the run's split."""
        return [{**row, **judged(row["goals"], tasks.get(row["instruction"])),
                 "split": half.get(row["instruction"], "new")}      # trained on, held out, or neither
                for row in parser.parse(batch, wvf, beam=0 if cfg.all else cfg.beam, seed=cfg.seed)]

    if not stream:
        return show_parses(parsed(instructions), cfg.json)
    rows = []
    for line in sys.stdin:
        if line.strip():
            row, = parsed([line.strip()])
            print(json.dumps(row) if cfg.json else parse_line(row), flush=True)
            rows.append(row)
    if not cfg.json:
        print_relations(rows)


def show_parses(rows: list[dict], as_json: bool) -> None:
    """``cerlla parse``'s rows as one JSON list, or a line each and the counts of their relations."""
    if as_json:
        print(json.dumps(rows))
        return
    for row in rows:
        print(parse_line(row))
    print_relations(rows)


def parse_line(row: dict) -> str:
    """One parse as text: the instruction, its expression, goals and confidence, and whether the
    goals are its task's."""
    if row["expression"] is None and "note" in row:
        return f"{row['instruction']!r} -> no answer: {row['note']}"
    verdict = "" if row["relation"] is None else "  (right)" if row["right"] else f"  (WRONG goals: {row['relation']})"
    sure = f"  confidence {row['confidence']:.0%}" if row.get("confidence") is not None else ""
    sure += "  verified" if row.get("verified") else ""
    sure += "  vouched" if row.get("vouched") else ""
    sure += f"  new words: {', '.join(row['new_words'])}" if row.get("new_words") else ""
    return (f"{row['instruction']!r} -> {row['expression']}  goals: "
            f"{', '.join(' '.join(g) for g in row['goals']) or '(none)'}{sure}{verdict}")


def print_relations(rows: list[dict]) -> None:
    """Per split of the run, how many parses select exactly their task's goals, and how the rest
    differ; then how well the confidence tells them apart (:func:`~cerlla.parser.run.calibration`)."""
    from collections import Counter

    from cerlla.parser.run import SURE, calibration

    for split in ("train", "held_out", "new"):
        relations = Counter(r["relation"] for r in rows if r["relation"] is not None and r["split"] == split)
        if relations:
            wrong = ", ".join(f"{relations[k]} {k}" for k in ("narrower", "broader", "other"))
            name = {"train": "trained on", "held_out": "held out", "new": "not in the run's family"}[split]
            print(f"{name}: {relations['exact']} of {sum(relations.values())} select exactly their task's goals; "
                  f"of the rest {wrong}")
    told = calibration(rows)
    if told is not None and told["auroc"] is not None:
        print(f"confidence, of the {told['right'] + told['wrong']} parses judged that have one: mean "
              f"{told['right_mean']:.0%} on the right, {told['wrong_mean']:.0%} on the wrong (AUROC "
              f"{told['auroc']:.3f}); {told['sure_right']} of the {told['sure']} at {SURE:.0%} or more are right")


# ---------------------------------------------------------------- baselines

def run_train_baseline(cfg) -> None:
    from cerlla.baseline.train import BaselineTrainer

    print(json.dumps(BaselineTrainer(cfg).run(progress=lambda line: print(line, flush=True))))


# ---------------------------------------------------------------- experiments

def run_experiment(cfg) -> None:
    from cerlla.experiments import run_experiment as run

    print(json.dumps(run(cfg, progress=lambda line: print(line, file=sys.stderr, flush=True))))


def run_ablation(cfg) -> None:
    from cerlla.ablation import run_ablation as run

    rows = run(cfg, progress=lambda line: print(line, file=sys.stderr, flush=True))
    print((Path(cfg.out) / "ablation.md").read_text(), file=sys.stderr)
    print(json.dumps(rows))


@dataclass
class PlotConfig:
    """Draw an experiment's figures (PNG) and summaries (JSON, CSV) from its saved logs."""

    out: str = arg(None, "the experiment directory of `cerlla experiment`", positional=True)
    trials_from: str | None = arg(None, "draw agents run in other experiment directories beside OUT's, e.g. "
                                     "'cerlla=runs/exp-a,baseline=runs/exp-b' (OUT/AGENT is then not read; "
                                     "saved in OUT/plot.json, paths from OUT, so a later plot of OUT draws the same)")
    pretrain_steps: int | None = arg(None, "WVF pretraining steps of CERLLA trials whose folder holds no state.json "
                                           "(a results folder's copies: log and summary only); saved in OUT/plot.json")


def run_plot(cfg: PlotConfig) -> None:
    from cerlla.experiments import plot_experiment

    print(json.dumps(plot_experiment(cfg.out, cfg.trials_from, cfg.pretrain_steps)))


@dataclass
class TaskSuccessConfig:
    """A run's last evaluation task by task (a `cerlla learn` or `cerlla train-baseline` directory)."""

    run: str = arg(None, "the run directory", positional=True)
    json: bool = arg(False, "print the rows as JSON (a list of {task, instruction, right_objects, split, success})")


def run_task_success(cfg: TaskSuccessConfig) -> None:
    from cerlla.experiments import task_success_rows

    rows = task_success_rows(cfg.run)
    if cfg.json:
        print(json.dumps(rows))
        return
    for split in dict.fromkeys(r["split"] for r in rows):
        mine = [r for r in rows if r["split"] == split]
        mean = sum(r["success"] for r in mine) / len(mine)
        print(f"{split.replace('_', '-')} tasks: {len(mine)}, mean success {mean:.1%}")
        print("  task  right objects  success  instruction")
        for r in mine:
            print(f"  {r['task']:>4}  {r['right_objects']:>13}  {r['success']:>7.1%}  {r['instruction']}")


def _commands() -> dict[str, tuple[type, Callable]]:
    from cerlla.ablation import AblationConfig
    from cerlla.baseline.config import BaselineConfig
    from cerlla.experiments import ExperimentConfig
    from cerlla.parser.protocol import LearnConfig
    from cerlla.wvf.config import PretrainConfig

    more = {"pretrain": (PretrainConfig, run_pretrain), "learn": (LearnConfig, run_learn),
            "parse": (ParseConfig, run_parse), "train-baseline": (BaselineConfig, run_train_baseline),
            "experiment": (ExperimentConfig, run_experiment), "plot": (PlotConfig, run_plot),
            "task-success": (TaskSuccessConfig, run_task_success), "ablation": (AblationConfig, run_ablation)}
    twice = sorted(COMMANDS.keys() & more.keys())
    if twice:                                   # one name would silently hide the other command
        raise RuntimeError(f"commands named twice: {', '.join(twice)}")
    return {**COMMANDS, **more}


def build_parser() -> argparse.ArgumentParser:
    doc = __import__("cerlla").__doc__
    assert doc is not None                                  # the package docstring names the tool
    parser = argparse.ArgumentParser(prog="cerlla", description=doc.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def add(subparsers, name, config_cls, run):
        p = subparsers.add_parser(name, help=config_cls.__doc__.splitlines()[0], description=config_cls.__doc__)
        add_config(p, config_cls)
        p.set_defaults(_config_cls=config_cls, _run=run)

    for name, (config_cls, run) in _commands().items():
        add(sub, name, config_cls, run)
    for group, (help_text, commands) in GROUPS.items():
        gsub = sub.add_parser(group, help=help_text).add_subparsers(dest="subcommand", required=True)
        for name, (config_cls, run) in commands.items():
            add(gsub, name, config_cls, run)
    return parser


def error_message(err: Exception) -> str:
    """The one line a failed command prints: the message it was raised with, or for an error of
    the operating system (``[Errno 2]``-style, with no message of cerlla's), the file and its problem."""
    if isinstance(err, OSError) and err.strerror:
        return f"{err.filename}: {err.strerror}" if err.filename else err.strerror
    return str(err.args[0]) if err.args else str(err)


DEBUG = "CERLLA_DEBUG"
"""Set (to anything), a failure shows its traceback instead of the one-line error."""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args._config_cls, args)
    try:
        args._run(cfg)
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
    except (KeyError, ValueError, RuntimeError, OSError) as err:
        if os.environ.get(DEBUG):
            raise
        print(f"cerlla {args.command}: error: {error_message(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
