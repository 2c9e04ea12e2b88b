"""The ``cerlla`` command: one sub-command per job, one config dataclass each.

Every config field's ``help`` metadata is its ``--help`` text; the fields are
turned into flags by :func:`add_config`.
"""

from __future__ import annotations

import argparse
import json
import sys
import typing
from dataclasses import MISSING, dataclass, field, fields
from typing import Callable, Optional


def arg(default, help: str, positional: bool = False, choices=None):
    """A config field with its ``--help`` text."""
    return field(default=default, metadata={"help": help, "positional": positional, "choices": choices})


def add_config(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """Add one flag per field of ``config_cls`` (a dataclass) to ``parser``."""
    hints = typing.get_type_hints(config_cls)
    for f in fields(config_cls):
        kind = hints[f.name]
        if typing.get_origin(kind) is typing.Union:  # Optional[X]
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        meta = dict(f.metadata)
        help_text = meta.get("help", "")
        if f.default is not MISSING and f.default is not None and kind is not bool:
            help_text += f" (default: {f.default})"
        if meta.get("positional"):
            nargs = "*" if typing.get_origin(kind) is list else None
            parser.add_argument(f.name, help=help_text, nargs=nargs)
        elif kind is bool:
            parser.add_argument("--" + f.name.replace("_", "-"), action="store_true", help=help_text)
        else:
            parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=kind, default=f.default,
                                choices=meta.get("choices"), help=help_text)


# ---------------------------------------------------------------- tasks

@dataclass
class TasksConfig:
    """List the 162 language tasks with their ground-truth expressions and goal sets."""

    json: bool = arg(False, "print a JSON list of {instruction, expression, goals}")


def run_tasks(cfg: TasksConfig) -> None:
    from cerlla.domain.tasks import TASKS

    if cfg.json:
        print(json.dumps([t.to_json() for t in TASKS]))
        return
    width = max(len(t.instruction) for t in TASKS)
    print(f"{'#':>3}  {'instruction':<{width}}  {'expression':<16}  goals")
    for i, t in enumerate(TASKS):
        print(f"{i:>3}  {t.instruction:<{width}}  {t.expression:<16}  {len(t.goals):>2} objects")


# ---------------------------------------------------------------- episode

@dataclass
class EpisodeConfig:
    """Play one episode in the Minigrid environment and save it as a GIF."""

    task: Optional[str] = arg(None, "the instruction (default: a random task)")
    seed: int = arg(0, "random seed of the layout and of the random policy")
    out: str = arg("episode.gif", "where to write the GIF")


def run_episode(cfg: EpisodeConfig) -> None:
    import numpy as np

    from cerlla.domain.attributes import OBJECTS
    from cerlla.env.pickup import PickUpObjectEnv
    from cerlla.env.render import caption_frame, save_gif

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


# ---------------------------------------------------------------- bench

@dataclass
class BenchEnvConfig:
    """Steps per second of the Minigrid environment and of the batched twin (random actions, RGB)."""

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
        speedup = result["vector_steps_per_s"] / result["minigrid_steps_per_s"]
        print(f"minigrid: {result['minigrid_steps_per_s']:,.0f} steps/s\n"
              f"batched twin ({cfg.num_envs} envs): {result['vector_steps_per_s']:,.0f} steps/s ({speedup:.0f}x)")


# ---------------------------------------------------------------- main

COMMANDS: dict[str, tuple[type, Callable]] = {
    "tasks": (TasksConfig, run_tasks),
    "episode": (EpisodeConfig, run_episode),
}
GROUPS: dict[str, tuple[str, dict[str, tuple[type, Callable]]]] = {
    "bench": ("benchmarks of speed and sample efficiency", {"env": (BenchEnvConfig, run_bench_env)}),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cerlla", description=__import__("cerlla").__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def add(subparsers, name, config_cls, run):
        p = subparsers.add_parser(name, help=config_cls.__doc__.splitlines()[0], description=config_cls.__doc__)
        add_config(p, config_cls)
        p.set_defaults(config_cls=config_cls, run=run)

    for name, (config_cls, run) in COMMANDS.items():
        add(sub, name, config_cls, run)
    for group, (help_text, commands) in GROUPS.items():
        gsub = sub.add_parser(group, help=help_text).add_subparsers(dest="subcommand", required=True)
        for name, (config_cls, run) in commands.items():
            add(gsub, name, config_cls, run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = args.config_cls(**{f.name: getattr(args, f.name) for f in fields(args.config_cls)})
    try:
        args.run(cfg)
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
    except (KeyError, ValueError) as err:
        print(f"cerlla {args.command}: error: {err.args[0] if err.args else err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
