"""The paper's experiments: several trials of several agents, run as processes; the figures.

``cerlla experiment simultaneous`` (Figure 3): every agent trains on all 162
tasks.  ``cerlla experiment heldout`` (Figure 4): each trial's seed draws its
own 81/81 split (the same split for every agent of that trial); agents train
on the first half and are evaluated on both.  Each trial of each agent is one
``cerlla learn`` or ``cerlla train-baseline`` process writing its own run
directory ``OUT/AGENT/trial-SEED`` (log, checkpoints, stdout), so trials run
in parallel, resume after an interruption (``--resume`` resumes every
unfinished trial; finished ones, with their ``summary.json``, are skipped),
and ``cerlla plot OUT`` needs only the saved logs.

Agents: ``cerlla`` (the learning loop on the shipped WVFs; its curve starts
at the WVFs' pretraining steps, as the paper's Figure 3 does), ``oracle``
(the ground-truth expressions composed; evaluated inside the cerlla runs on
the same episodes, drawn dashed), ``baseline`` (BabyAI network, GRU encoder),
``lm-baseline`` (BabyAI network, frozen mpnet encoder).  Every agent is
evaluated on all tasks of each set at each evaluation point, 100 episodes
each (the paper, for lack of compute, sampled one task every 5k steps).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cerlla.baseline import VIEWS
from cerlla.config import arg
from cerlla.trials import (
    SUMMARY_FILE,
    address_arg,
    backend_arg,
    check_backend,
    check_recorded,
    run_trials,
    seeds_arg,
    trial_seeds,
    unfinished,
)

AGENTS = ("cerlla", "oracle", "baseline", "lm-baseline")
BASELINE_ENCODERS = {"baseline": "gru", "lm-baseline": "mpnet"}
"""The baseline agents and their instruction encoders (``train-baseline --encoder``)."""
KINDS = ("simultaneous", "heldout")


@dataclass
class ExperimentConfig:
    """Run the trials of an experiment (Figure 3: simultaneous; Figure 4: held-out), then plot."""

    kind: str = arg("simultaneous", "'simultaneous' (all 162 tasks) or 'heldout' (a fresh 81/81 split per trial)",
                    positional=True, choices=KINDS)
    agents: str = arg(",".join(AGENTS), "comma-separated agents: " + ", ".join(AGENTS))
    family: str = arg("paper", "task family of every agent: 'paper', 'extended' or a JSON/JSONL task file")
    trials: int = arg(3, "trials per agent (seeds 0..N-1, or those of --seeds)")
    seeds: str | None = seeds_arg()
    cerlla_steps: int = arg(150_000, "CERLLA's budget of environment steps after pretraining")
    baseline_steps: int = arg(200_000, "each baseline's budget of environment steps (paper: 21M)")
    eval_every: int = arg(25_000, "environment steps between evaluations on all tasks, for every agent")
    cerlla_eval_every: int | None = arg(None, "CERLLA's own interval between evaluations (default: --eval-every): "
                                                 "it learns in far fewer steps, so a finer one shows where it passes "
                                                 "the baselines")
    eval_episodes: int = arg(100, "episodes per task at each evaluation")
    learn_args: str = arg("", "more `cerlla learn` flags for every cerlla trial, after an '=': "
                              "--learn-args='--no-augment' or --learn-args='--llm openai:gpt-4o --protocol paper'")
    baseline_args: str = arg("", "more `cerlla train-baseline` flags for every baseline trial, after an '=': "
                                 "--baseline-args='--lr 1e-3 --steps-per-update 8'")
    baseline_channels: int = arg(32, "channels of the baselines' convolutions (BabyAI: 128; see the README)")
    baseline_view: str = arg("egocentric", "what the baselines see: 'egocentric', the room around the agent (the "
                                           "frame CERLLA's WVF network reads it in), or 'room', the paper's frame "
                                           "from above", choices=VIEWS)
    jobs: int = arg(2, "trials run at once (each gets cores / jobs threads)")
    backend: str = backend_arg()
    address: str | None = address_arg()
    out: str | None = arg(None, "experiment directory: one run directory per agent and trial, figures "
                                   "(default: runs/experiment-KIND)")
    resume: bool = arg(False, "resume unfinished trials, skip finished ones")


TRIAL_FLAGS = {
    "learn": ("--steps", "--family", "--tasks", "--task-ids", "--seed", "--out", "--eval-every", "--eval-episodes", "--json",
              "--resume"),
    "train-baseline": ("--encoder", "--steps", "--family", "--tasks", "--task-ids", "--seed", "--out", "--eval-every",
                       "--eval-episodes", "--channels", "--view", "--checkpoint-every", "--resume"),
}
"""The flags of each trial command that the experiment sets itself, or whose task set it fixes
(``--learn-args`` and ``--baseline-args`` may not; ``--epsilon-decay-steps`` is the
experiment's default, which ``--baseline-args`` may override)."""


def extra_args(cfg: ExperimentConfig, agent: str) -> list[str]:
    """The ``--learn-args`` (cerlla) or ``--baseline-args`` (the baselines) of ``agent``'s trials,
    split like a shell would and checked against the trial command's options before any trial
    starts (a ValueError names the flag that is unknown or the experiment's own)."""
    from cerlla.baseline.config import BaselineConfig
    from cerlla.config import add_config
    from cerlla.parser.protocol import LearnConfig

    option, command = ("learn-args", "learn") if agent == "cerlla" else ("baseline-args", "train-baseline")
    args = shlex.split(cfg.learn_args if agent == "cerlla" else cfg.baseline_args)
    own = [a for a in args if a.split("=")[0] in TRIAL_FLAGS[command]]
    if own:
        raise ValueError(f"--{option}: {', '.join(own)} is set by the experiment (use its own options)")
    flags = argparse.ArgumentParser(prog=f"cerlla {command}", add_help=False)
    add_config(flags, LearnConfig if agent == "cerlla" else BaselineConfig)
    _, unknown = flags.parse_known_args(args)
    if unknown:
        raise ValueError(f"--{option}: `cerlla {command}` has no {' '.join(unknown)}")
    return args


def trial_command(cfg: ExperimentConfig, agent: str, seed: int, run_dir: Path) -> list[str]:
    """The ``cerlla`` command line of one trial."""
    tasks = "all" if cfg.kind == "simultaneous" else "half"
    every = cfg.cerlla_eval_every if agent == "cerlla" and cfg.cerlla_eval_every else cfg.eval_every
    common = ["--family", cfg.family, "--tasks", tasks, "--seed", str(seed), "--out", str(run_dir), "--eval-every", str(every),
              "--eval-episodes", str(cfg.eval_episodes)] + (["--resume"] if cfg.resume else [])
    if agent == "cerlla":
        return ["learn", "--steps", str(cfg.cerlla_steps), "--json"] + common + extra_args(cfg, agent)
    return ["train-baseline", "--encoder", BASELINE_ENCODERS[agent], "--steps", str(cfg.baseline_steps),
            "--epsilon-decay-steps", str(max(1, cfg.baseline_steps // 2)),     # explore over the first half
            "--channels", str(cfg.baseline_channels), "--view", cfg.baseline_view,
            "--checkpoint-every", str(cfg.eval_every)] + common + \
        extra_args(cfg, agent)                                               # last: they may override the decay


def run_experiment(cfg: ExperimentConfig, progress=print) -> dict:
    """Run every unfinished trial (``jobs`` at a time), then :func:`plot_experiment`."""
    agents = [a.strip() for a in cfg.agents.split(",") if a.strip()]
    unknown = sorted(set(agents) - set(AGENTS))
    if unknown:
        raise ValueError(f"unknown agents {', '.join(unknown)}: choose among {', '.join(AGENTS)}")
    if "oracle" in agents and "cerlla" not in agents:
        raise ValueError("the oracle is evaluated inside the cerlla trials: add cerlla to --agents")
    for agent in ("cerlla", "baseline"):
        extra_args(cfg, agent)
    from cerlla.io import atomic_write_text, claim_run_dir

    check_backend(cfg.backend, cfg.address)
    out = Path(cfg.out or f"runs/experiment-{cfg.kind}")
    trials = experiment_trials(cfg, agents, out)               # every check before anything is written
    out.mkdir(parents=True, exist_ok=True)
    lock = claim_run_dir(out)                                # a second experiment on the same --out is refused
    try:
        record = out / "experiment.json"                     # seeds added by a later run join the earlier ones
        earlier = json.loads(record.read_text()).get("seeds", []) if record.exists() else []
        seeds = sorted(set(earlier) | set(trial_seeds(cfg.trials, cfg.seeds)))
        atomic_write_text(record, json.dumps({"kind": cfg.kind, "agents": agents, "seeds": seeds,
                                              "baseline_view": cfg.baseline_view}))
        run_trials(trials, cfg.jobs, cfg.resume, progress, cfg.backend, cfg.address)
    finally:
        lock.close()
    return plot_experiment(out)


def experiment_trials(cfg: ExperimentConfig, agents: list[str], out: Path) -> list[tuple[str, Path, list[str]]]:
    """The experiment's trials, or a ValueError/FileExistsError if ``out`` holds an experiment
    they cannot continue (baselines of another view, a started trial without ``--resume``)."""
    record = out / "experiment.json"
    before = json.loads(record.read_text()) if record.exists() else {}
    views = baseline_views(out, before)
    if views and views != {cfg.baseline_view}:
        view = sorted(views - {cfg.baseline_view})[0]
        raise ValueError(f"{out}'s baselines see the {view!r} view: pass --baseline-view {view}, or another --out")
    trials = [(f"{agent} trial {seed}", run_dir, trial_command(cfg, agent, seed, run_dir))   # seed by seed, so
              for seed in trial_seeds(cfg.trials, cfg.seeds)                                 # a cut run has every
              for agent in agents if agent != "oracle"
              for run_dir in [out / agent / f"trial-{seed}"]]                               # agent's first trials
    check_recorded(trials)
    unfinished(trials, cfg.resume)
    return trials


# ---------------------------------------------------------------- curves and figures

def read_log(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def pretrain_steps_of(run_dir: Path, given: int | None = None) -> int:
    """The pretraining steps of the WVFs a cerlla run used (its curve starts there): from the
    run's ``state.json``, or ``given`` where the folder kept no state (a results folder's copy of
    a trial holds its log and summary only)."""
    from cerlla.wvf.checkpoint import load_wvf

    state = run_dir / "state.json"
    if not state.exists():
        if given is None:
            raise FileNotFoundError(f"{run_dir} holds no state.json to read its WVFs' pretraining steps from: pass "
                                    "--pretrain-steps N (the steps of the WVFs its trials learnt on, as their card gives)")
        return given
    config = json.loads(state.read_text())["config"]
    return load_wvf(config.get("wvf")).pretrain_steps


def agent_curves(run_dir: Path, agent: str, pretrain_steps: int | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Curves of one trial, ``{series: (steps, values)}``: "train" and "held_out" success, and
    for cerlla also "oracle", "oracle_held_out" and "solved"; steps on the paper's axis
    (``pretrain_steps``: :func:`pretrain_steps_of`'s fallback)."""
    rows = read_log(run_dir / "log.csv")
    x = np.array([int(r["env_steps"]) for r in rows], dtype=np.float64)
    if agent == "cerlla":
        x = x + pretrain_steps_of(run_dir, pretrain_steps)
        columns = {"train": "eval_mean", "held_out": "held_out_eval_mean", "oracle": "oracle_mean",
                   "oracle_held_out": "held_out_oracle_mean", "solved": "solved"}
    else:
        columns = {"train": "train_mean", "held_out": "held_out_mean"}
    curves = {}
    for series, column in columns.items():
        if rows and rows[0].get(column, "") != "":
            curves[series] = (x, np.array([float(r[column]) for r in rows]))
    return curves


def mean_and_interval(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``values (trials, points)``, NaN where a trial has no value -> the mean at each point and
    the half-width of its 95% t-interval (over the trials that have a value there; 0 for one)."""
    present = ~np.isnan(values)
    n = present.sum(axis=0)
    mean = np.where(present, values, 0.0).sum(axis=0) / np.maximum(n, 1)
    variance = (np.where(present, values - mean, 0.0) ** 2).sum(axis=0) / np.maximum(n - 1, 1)
    from scipy.stats import t as student_t

    critical = np.where(n >= 2, student_t.ppf(0.975, np.maximum(n - 1, 1)), 0.0)   # two-sided 95%
    return mean, critical * np.sqrt(variance / np.maximum(n, 1))


def combine(trials: list[tuple[np.ndarray, np.ndarray]], bounds: tuple[float, float] | None = None,
            running: list[bool] | None = None) -> dict:
    """Trials' curves on one grid (the union of their steps): a finished trial that ended early
    holds its last value (CERLLA stops once every task is solved), a ``running`` one counts only
    up to its last evaluation.  ``{"steps", "mean", "low", "high", "trials"}`` (the most trials
    at any point); the interval is cut to ``bounds`` (``(0, 1)`` for success rates)."""
    grid = np.unique(np.concatenate([x for x, _ in trials]))
    values = np.stack([np.interp(grid, x, y) for x, y in trials])
    for row, ((x, _), still) in enumerate(zip(trials, running or [False] * len(trials))):
        if still:
            values[row, grid > x[-1]] = np.nan
    mean, half = mean_and_interval(values)
    low, high = mean - half, mean + half
    if bounds is not None:
        low, high = low.clip(*bounds), high.clip(*bounds)
    return {"steps": grid.tolist(), "mean": mean.tolist(), "low": low.tolist(), "high": high.tolist(),
            "trials": int((~np.isnan(values)).sum(axis=0).max())}


LABELS = {"cerlla": "CERLLA", "baseline": "Baseline (GRU)", "lm-baseline": "LM Baseline (mpnet)"}


def baseline_views(out: Path, record: dict) -> set[str]:
    """The views an experiment's baselines were trained in: the one its ``experiment.json`` record
    names or, for an experiment recorded before ``--baseline-view`` existed, those of its baseline
    checkpoints (a checkpoint older than the view's flag saw the room, ``train-baseline``'s default)."""
    if "baseline_view" in record:
        return {record["baseline_view"]}
    from cerlla.baseline.train import STATE_FILE, BaselineConfig
    from cerlla.io import read_safetensors

    return {json.loads(read_safetensors(path, tensors=False)[1]["config"]).get("view", BaselineConfig.view)
            for agent in BASELINE_ENCODERS for path in sorted(out.glob(f"{agent}/trial-*/{STATE_FILE}"))}


def trial_count(n: int) -> str:
    """"1 trial", "3 trials"."""
    return f"{n} trial" + ("" if n == 1 else "s")


def trial_results(run_dir: Path, agent: str) -> tuple[str, dict[str, dict[str, float]]]:
    """A trial's task family (its saved ``--family``: the paper's 162 by default) and its last
    evaluation, task by task: ``(family, {split: {instruction: success}})``, from a cerlla run's
    ``state.json`` or a baseline's checkpoint (no splits when the trial has none yet)."""
    if agent == "cerlla":
        from cerlla.parser.run import STATE_FILE as LEARN_STATE
        from cerlla.parser.run import read_state

        path = run_dir / LEARN_STATE
        state = read_state(path) if path.exists() else {}
        config, last_eval = state.get("config", {}), state.get("last_eval", {})
    else:
        from cerlla.baseline.train import STATE_FILE
        from cerlla.io import read_safetensors

        path = run_dir / STATE_FILE
        meta = read_safetensors(path, tensors=False)[1] if path.exists() else {}
        config, last_eval = json.loads(meta.get("config", "{}")), json.loads(meta.get("last_eval", "{}"))
    return config.get("family", "paper"), {split: result["success"] for split, result in last_eval.items()}


def task_success_rows(run_dir: str | Path) -> list[dict]:
    """The last evaluation of one run (of ``cerlla learn`` or ``cerlla train-baseline``), one row a
    task and split: ``{"task", "instruction", "right_objects", "split", "success"}``, in task order."""
    from cerlla.baseline.train import STATE_FILE
    from cerlla.parser.run import STATE_FILE as LEARN_STATE

    run_dir = Path(run_dir)
    agent = "cerlla" if (run_dir / LEARN_STATE).exists() else "baseline" if (run_dir / STATE_FILE).exists() else None
    if agent is None:
        raise FileNotFoundError(f"{run_dir} holds no run: expected the {LEARN_STATE} of `cerlla learn` or the "
                                f"{STATE_FILE} of `cerlla train-baseline`")
    from cerlla.domain.families import family_tasks

    family, by_split = trial_results(run_dir, agent)
    if not by_split:
        raise ValueError(f"{run_dir} has not been evaluated yet")
    tasks = family_tasks(family)
    return [{"task": number, "instruction": task.instruction, "right_objects": len(task.goals), "split": split,
             "success": rates[task.instruction]}
            for split, rates in by_split.items() for number, task in enumerate(tasks) if task.instruction in rates]


def success_by_breadth(trial_dirs: dict[str, list[Path]]) -> dict[str, dict[int, dict]]:
    """Success against a task's breadth (how many of the 18 objects are right for it), from the
    last evaluation of each trial in ``trial_dirs`` (agent -> run directories):
    ``{agent/split: {breadth: {"tasks", "mean", "trials"}}}``.  An agent that ignores the
    instruction succeeds about as often as a right object is nearest, so its success climbs
    with breadth; one that follows it is flat.  Each trial's tasks are its own family's."""
    from cerlla.domain.families import family_tasks

    table: dict[str, dict[int, dict]] = {}
    for agent, dirs in trial_dirs.items():
        results = [trial_results(d, agent) for d in dirs]
        trials = [success for _, success in results]
        breadth = {t.instruction: len(t.goals) for family in {f for f, _ in results} for t in family_tasks(family)}
        for split in ("train", "held_out"):
            runs = [t[split] for t in trials if t.get(split)]
            if not runs:
                continue
            means: dict[int, list[float]] = {}                     # breadth -> one mean per trial
            counts: dict[int, list[int]] = {}
            for run in runs:
                by_size: dict[int, list[float]] = {}
                for instruction, rate in run.items():
                    by_size.setdefault(breadth[instruction], []).append(rate)
                for size, rates in by_size.items():
                    means.setdefault(size, []).append(float(np.mean(rates)))
                    counts.setdefault(size, []).append(len(rates))
            table[f"{agent}/{split}"] = {size: {"tasks": round(sum(counts[size]) / len(runs), 1),   # per trial
                                               "mean": round(float(np.mean(v)), 4), "trials": len(v)}
                                        for size, v in sorted(means.items())}
    return table


def breadth_markdown(table: dict[str, dict[int, dict]]) -> str:
    """:func:`success_by_breadth` as a Markdown table: one row per breadth, one column per agent and split."""
    columns = list(table)
    sizes = sorted({size for column in table.values() for size in column})
    head = [f"{LABELS.get(c.split('/')[0], c.split('/')[0])}, {c.split('/')[1].replace('_', '-')} "
            f"({trial_count(max(v['trials'] for v in table[c].values()))})" for c in columns]
    lines = ["Success by a task's breadth (right objects of the 18), each trial's last evaluation, mean over trials "
             "(tasks of that breadth in brackets).", "",
             "| right objects | " + " | ".join(head) + " |", "|---|" + "---|" * len(columns)]
    for size in sizes:
        cells = [f"{table[c][size]['mean']:.1%} ({table[c][size]['tasks']:g})" if size in table[c] else ""
                 for c in columns]
        lines.append(f"| {size} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def latest_at(curve: tuple[np.ndarray, np.ndarray], budget: float) -> float | None:
    """The value of a trial's last evaluation at or before ``budget`` steps (None before its first)."""
    x, y = curve
    done = np.flatnonzero(x <= budget)
    return float(y[done[-1]]) if len(done) else None


def evaluation_rounds(trials: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The steps by which every trial has made its k-th evaluation (or its last, if it ended
    sooner), for each k: the budgets at which all trials have shown their k-th result."""
    longest = max(len(x) for x, _ in trials)
    return np.array([max(x[min(k, len(x) - 1)] for x, _ in trials) for k in range(longest)])


def compare_at_budgets(curves: dict[str, list[dict]], split: str) -> list[dict]:
    """CERLLA against each baseline on ``split``, at every evaluation budget of the baseline and
    at each of CERLLA's :func:`evaluation_rounds`.

    At a budget of B environment steps every agent is scored by its last evaluation at or
    before B (what it had shown by then; CERLLA's steps include its WVFs' pretraining, so it
    has no score before that ends): mean and 95% interval over trials, and whether CERLLA's
    interval lies wholly above the baseline's.  ``curves``: agent -> its finished trials'
    curves (:func:`agent_curves`).  Rows: ``{"baseline", "steps", "cerlla", "other", "beats"}``.
    """
    rows = []
    cerlla = [t[split] for t in curves.get("cerlla", []) if split in t]
    for other in BASELINE_ENCODERS:
        steps = [t[split][0] for t in curves.get(other, []) if split in t]
        if not steps or not cerlla:
            continue
        budgets = np.unique(np.concatenate(steps + [evaluation_rounds(cerlla)]))
        for budget in budgets:
            scored = {}
            for agent in ("cerlla", other):
                values = [latest_at(t[split], budget) for t in curves[agent] if split in t]
                if not values or None in values:
                    continue
                mean, half = mean_and_interval(np.array(values)[:, None])
                scored[agent] = {"mean": round(float(mean[0]), 4), "low": round(max(0.0, float(mean[0] - half[0])), 4),
                                 "high": round(min(1.0, float(mean[0] + half[0])), 4), "trials": len(values)}
            if other in scored:
                rows.append({"baseline": other, "steps": int(budget), "cerlla": scored.get("cerlla"),
                             "other": scored[other], "beats": "cerlla" in scored
                             and scored["cerlla"]["low"] > scored[other]["high"]})
    return rows


def comparison_markdown(rows: list[dict], split: str) -> str:
    """:func:`compare_at_budgets`'s rows as a Markdown table."""
    def cell(s):
        return "no score yet (WVF pretraining)" if s is None else \
            f"{s['mean']:.1%} [{s['low']:.1%}, {s['high']:.1%}] ({s['trials']})"

    lines = [f"Success on the {split.replace('_', '-')} tasks at each evaluation budget (the baseline's and "
             "CERLLA's): mean [95% interval] (trials); each agent scored by its last evaluation at or before "
             "the budget.", "",
             "| budget (env steps) | baseline | baseline's success | CERLLA's success | CERLLA's interval above |",
             "|---|---|---|---|---|"]
    for r in rows:
        verdict = "" if r["cerlla"] is None else "yes" if r["beats"] else "no"
        lines.append(f"| {r['steps']:,} | {LABELS[r['baseline']]} | {cell(r['other'])} | {cell(r['cerlla'])} | "
                     f"{verdict} |")
    return "\n".join(lines) + "\n"


PLOT_SOURCES_FILE = "plot.json"


def saved_plot(out: Path) -> dict:
    """What an earlier plot of ``out`` saved in ``out/plot.json`` (its sources and pretraining
    steps); empty when none did."""
    path = out / PLOT_SOURCES_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def trial_sources(out: Path, trials_from: str | dict | None, saved: dict) -> dict[str, Path]:
    """Agent -> the directory holding its ``trial-N`` directories: ``out/AGENT``, except for the
    agents ``trials_from`` takes from other experiment directories (``"cerlla=runs/a,baseline=runs/b"``,
    paths from the working directory), or, without it, those an earlier plot saved in
    ``out/plot.json`` (``saved``: :func:`saved_plot`; paths from ``out``, so ``cerlla plot OUT``
    redraws the same from anywhere)."""
    sources = {p.name: p for p in sorted(out.iterdir()) if p.is_dir()} if out.is_dir() else {}
    origin = "--trials-from"
    if trials_from is None and saved:
        base = out if saved.get("relative_to") == "plot directory" else Path()   # older files: from the cwd
        trials_from = {agent: str(base / experiment) for agent, experiment in saved.get("trials_from", {}).items()}
        origin = str(out / PLOT_SOURCES_FILE)
    if isinstance(trials_from, str):
        pairs = [item.partition("=") for item in trials_from.split(",") if item.strip()]
        bad = [a for a, eq, d in pairs if not eq or not d.strip()]
        if bad:
            raise ValueError(f"--trials-from: {bad[0]!r} is not AGENT=EXPERIMENT_DIR")
        trials_from = {a.strip(): d.strip() for a, _, d in pairs}
    for agent, experiment in (trials_from or {}).items():
        if agent not in AGENTS or agent == "oracle":
            raise ValueError(f"{origin}: unknown agent {agent!r}: choose among cerlla, "
                             f"{', '.join(BASELINE_ENCODERS)} (the oracle comes with cerlla's trials)")
        if not any(Path(experiment, agent).glob("trial-*")):
            raise FileNotFoundError(f"{origin}: no {agent} trials in {experiment} (expected "
                                    f"{Path(experiment, agent, 'trial-N')})")
        sources[agent] = Path(experiment, agent)
    return sources


def plot_experiment(out: str | Path, trials_from: str | dict | None = None, pretrain_steps: int | None = None) -> dict:
    """Figures and summaries of an experiment directory, from its saved logs (and CERLLA trials'
    ``state.json``, for their WVFs' pretraining steps; ``pretrain_steps`` where a trial's folder
    kept none).

    Writes ``success.png`` (train set; Figure 3, or Figure 4's left panel),
    ``held_out.png`` (held-out experiments), ``solved.png`` (tasks with a
    verified example, Figure 5), ``summary.json`` and ``summary.csv``
    (mean and 95% interval of every series at every step) and, with CERLLA
    and a baseline, ``comparison.json`` and ``comparison.md``
    (:func:`compare_at_budgets`), and ``breadth.md`` (:func:`success_by_breadth`, from the
    trials' last evaluations where their state files are still there); these two count finished
    trials only (a trial still running has not shown what it does at the later budgets).
    ``trials_from`` draws agents run in other experiment directories beside this one's
    (:func:`trial_sources`); it and ``pretrain_steps`` are saved in ``plot.json``, so a later
    plot of ``out`` draws the same.  Returns the summary's last points.
    """
    from cerlla.plots import plot_bands

    out = Path(out)
    saved = saved_plot(out)
    sources = trial_sources(out, trials_from, saved)
    if pretrain_steps is None:
        pretrain_steps = saved.get("pretrain_steps")
    if trials_from or pretrain_steps is not None:
        record = dict(saved)                                 # what this plot does not name stays as saved
        if trials_from:
            record.update({"relative_to": "plot directory", "trials_from": {
                a: os.path.relpath(d.parent, out) for a, d in sources.items() if d.parent != out}})
        if pretrain_steps is not None:
            record["pretrain_steps"] = pretrain_steps
        out.mkdir(parents=True, exist_ok=True)
        (out / PLOT_SOURCES_FILE).write_text(json.dumps(record))
    summary: dict[str, dict] = {}
    finished: dict[str, list[Path]] = {}
    """Agent -> its finished trials (with their summary), the ones compared at every budget."""
    curves: dict[str, list[dict]] = {}
    """Agent -> its finished trials' curves."""
    for agent, agent_dir in sorted(sources.items()):
        dirs = [d for d in sorted(agent_dir.glob("trial-*")) if (d / "log.csv").exists()]
        trials = [agent_curves(d, agent, pretrain_steps) for d in dirs]
        if not trials:
            continue
        done = [(d / SUMMARY_FILE).exists() for d in dirs]
        finished[agent] = [d for d, ended in zip(dirs, done) if ended]
        curves[agent] = [t for t, ended in zip(trials, done) if ended]
        for series in trials[0]:
            name = series if agent == "cerlla" and series.startswith("oracle") else f"{agent}/{series}"
            having = [(t, ended) for t, ended in zip(trials, done) if series in t]
            summary[name.replace("cerlla/oracle", "oracle")] = combine(
                [t[series] for t, _ in having], None if series == "solved" else (0.0, 1.0),
                running=[not ended for _, ended in having])
    if not summary:
        raise FileNotFoundError(f"no trial logs under {out} (expected AGENT/trial-N/log.csv)")
    with (out / "summary.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["series", "steps", "mean", "low", "high", "trials"])
        for name, s in summary.items():
            for row in zip(s["steps"], s["mean"], s["low"], s["high"]):
                writer.writerow([name, int(row[0]), *(round(v, 4) for v in row[1:]), s["trials"]])
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    comparison = {split: compare_at_budgets(curves, split) for split in ("train", "held_out")}
    if any(comparison.values()):
        (out / "comparison.json").write_text(json.dumps(comparison, indent=1))
        (out / "comparison.md").write_text("\n".join(comparison_markdown(rows, split)
                                                     for split, rows in comparison.items() if rows))
    breadth = success_by_breadth(finished)
    if breadth:
        (out / "breadth.md").write_text(breadth_markdown(breadth))

    for split, oracle, png, title in (("train", "oracle", "success.png", "training tasks"),
                                      ("held_out", "oracle_held_out", "held_out.png", "held-out tasks")):
        shown = [n for n in summary if n.endswith(f"/{split}")]
        if not shown:
            continue
        bands = [(f"{LABELS.get(n.split('/')[0], n.split('/')[0])} ({trial_count(summary[n]['trials'])})", summary[n])
                 for n in shown]
        plot_bands(out / png, bands, "environment steps (CERLLA: WVF pretraining + learning)",
                   title=f"success on the {title}, mean and 95% interval",
                   reference=(float(np.mean(summary[oracle]["mean"])), "oracle") if oracle in summary else None)
    if "cerlla/solved" in summary:
        s = summary["cerlla/solved"]
        plot_bands(out / "solved.png", [(f"CERLLA ({trial_count(s['trials'])})", s)],
                   "environment steps (WVF pretraining + learning)", "tasks with a verified example",
                   size=(6, 4), rate=False)
    return {name: {"steps": s["steps"][-1], "mean": round(s["mean"][-1], 4),
                   "low": round(s["low"][-1], 4), "high": round(s["high"][-1], 4), "trials": s["trials"]}
            for name, s in summary.items()}
