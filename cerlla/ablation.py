"""The ablation table: the paper protocol against the cerlla protocol, and each cerlla addition off in turn.

Every variant is one ``cerlla learn`` process per seed (run like the
experiments' trials: ``OUT/VARIANT/trial-SEED``, in parallel, resumable), on
the same tasks, budget and seeds.  A run stops when every task of its set has
a verified example or the budget is spent; it is evaluated (T=0 parse of
every task, 100 episodes each, the oracle on the same episodes) at its start
and its end.  The table gives, per variant (mean over seeds): tasks solved,
validation steps spent, the steps at which every task was solved (when it
was), T=0 success against the oracle's at the end, and wall time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cerlla.config import arg
from cerlla.parser.protocol import CERLLA_ADDITIONS, PAPER_ROLLOUTS, PAPER_THRESHOLD, RATE_ONLY
from cerlla.trials import SUMMARY_FILE, address_arg, backend_arg, check_backend, run_trials, seeds_arg, trial_seeds


def variant_flags() -> dict[str, list[str]]:
    """``{variant: extra cerlla learn flags}``: the full cerlla protocol, the paper protocol,
    cerlla verifying by success rate (the paper's rule) instead of goal by goal, that with the
    paper's 92% threshold and with its 100 validation episodes a candidate, cerlla with each
    addition off (``no-analogy``: the plain greedy T=0 parse), and cerlla with the grounded T=0
    parse instead of the analogy one (``--ground --no-analogy``).  The
    curriculum draws among unsolved tasks too, so ``no-focus-unsolved`` turns both off (uniform
    draws over the training set, as the paper)."""
    by_rate = ["--verify", "rollouts"]
    variants = {"cerlla": [], "paper": ["--protocol", "paper"], "verify-rollouts": by_rate,
                "paper-threshold": [*by_rate, "--threshold", str(PAPER_THRESHOLD)],
                "paper-rollouts": [*by_rate, "--rollouts", str(PAPER_ROLLOUTS)]}
    for name in CERLLA_ADDITIONS:
        variants[f"no-{name.replace('_', '-')}"] = [*(by_rate if name in RATE_ONLY else []),
                                                   f"--no-{name.replace('_', '-')}"]
    variants["no-focus-unsolved"].append("--no-curriculum")
    variants["no-search"] = ["--search", "off"]
    variants["template-search"] = ["--search", "templates"]
    variants["ground"] = ["--ground", "--no-analogy"]
    return variants


@dataclass
class AblationConfig:
    """Run the ablation table's learning runs (paper protocol, cerlla, cerlla minus each addition)."""

    variants: str | None = arg(None, "comma-separated variants (default: all of " + ", ".join(variant_flags()) + ")")
    family: str = arg("paper", "task family: 'paper', 'extended' or a JSON/JSONL task file")
    task_ids: str | None = arg(None, "comma-separated task numbers (`cerlla tasks --family F`) to learn "
                                        "(default: every task of the family)")
    steps: int = arg(150_000, "each run's budget of validation steps")
    trials: int = arg(1, "seeds per variant (0..N-1)")
    seeds: str | None = seeds_arg()
    eval_episodes: int = arg(100, "episodes per task at the start and end evaluations")
    jobs: int = arg(1, "runs at once (each gets cores / jobs threads)")
    backend: str = backend_arg()
    address: str | None = address_arg()
    out: str = arg("runs/ablation", "directory: one run per variant and seed, ablation.md, ablation.json")
    resume: bool = arg(False, "resume unfinished runs, skip finished ones")


def variant_names(cfg: AblationConfig) -> list[str]:
    """The variants ``--variants`` names (all of :func:`variant_flags` without it), or a
    ValueError naming the unknown ones."""
    flags = variant_flags()
    names = [v.strip() for v in cfg.variants.split(",")] if cfg.variants else list(flags)
    unknown = sorted(set(names) - set(flags))
    if unknown:
        raise ValueError(f"unknown variants {', '.join(unknown)}: choose among {', '.join(flags)}")
    return names


def run_ablation(cfg: AblationConfig, progress=print) -> list[dict]:
    """Run every unfinished (variant, seed), then :func:`ablation_table`."""
    flags, names = variant_flags(), variant_names(cfg)
    seeds = trial_seeds(cfg.trials, cfg.seeds)
    check_backend(cfg.backend, cfg.address)
    out = Path(cfg.out)
    trials = []
    for name in names:
        for seed in seeds:
            run_dir = out / name / f"trial-{seed}"
            args = ["learn", "--family", cfg.family, "--steps", str(cfg.steps), "--seed", str(seed), "--out", str(run_dir),
                    "--eval-every", str(cfg.steps), "--eval-episodes", str(cfg.eval_episodes), "--json",
                    *(["--task-ids", cfg.task_ids] if cfg.task_ids else []), *flags[name],
                    *(["--resume"] if cfg.resume else [])]
            trials.append((f"{name} seed {seed}", run_dir, args))
    run_trials(trials, cfg.jobs, cfg.resume, progress, cfg.backend, cfg.address)
    return ablation_table(out, names)


def ablation_table(out: str | Path, names: list[str] | None = None) -> list[dict]:
    """Rows of the table from the runs' summaries (``ablation.json``, ``ablation.md`` in ``out``)."""
    from cerlla.parser.run import STATE_FILE  # (the parsers' torch modules: not for checking flags)

    out = Path(out)
    names = names or [p.name for p in sorted(out.iterdir()) if p.is_dir()]
    rows: list[dict[str, Any]] = []
    for name in names:
        finished = [d for d in sorted((out / name).glob("trial-*")) if (d / SUMMARY_FILE).exists()]
        if not finished:
            continue
        runs = [json.loads((d / SUMMARY_FILE).read_text()) for d in finished]
        tasks = [len(json.loads((d / STATE_FILE).read_text())["last_eval"]["train"]["parses"]) for d in finished]
        done = [r["env_steps"] for r, n in zip(runs, tasks) if r["solved"] == n]
        mean = lambda key, runs=runs: float(np.mean([r[key] for r in runs]))
        rows.append({"variant": name, "trials": len(runs), "tasks": tasks[0], "solved": mean("solved"),
                     "env_steps": mean("env_steps"), "all_solved_in": len(done),
                     "steps_to_all_solved": float(np.mean(done)) if len(done) == len(runs) else None,
                     "eval_mean": mean("eval_mean"), "oracle_mean": mean("oracle_mean"), "wall_s": mean("wall_s")})
    (out / "ablation.json").write_text(json.dumps(rows, indent=1))
    lines = ["| variant | trials | tasks solved | validation steps | steps to solve all | T=0 success | oracle | wall |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        to_all = f"{r['steps_to_all_solved']:,.0f}" if r["steps_to_all_solved"] is not None else \
            f"not within budget ({r['all_solved_in']}/{r['trials']} runs)"
        lines.append(f"| {r['variant']} | {r['trials']} | {r['solved']:.1f} of {r['tasks']} | {r['env_steps']:,.0f} | "
                     f"{to_all} | {r['eval_mean']:.1%} | {r['oracle_mean']:.1%} | {r['wall_s'] / 60:.1f} min |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    return rows
