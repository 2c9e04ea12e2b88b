"""Config dataclasses for the command line: every field carries its ``--help`` text."""

from __future__ import annotations

import argparse
import types
import typing
from dataclasses import MISSING, dataclass, field, fields

PRECISIONS = ("auto", "bf16", "fp32")


def precision_arg(what: str):
    """The ``--precision`` field of a command whose ``what`` can compute in bfloat16."""
    return arg("auto", f"bf16: {what} (the weights that learn, their optimizer state and the outputs "
                       "stay float32): several times faster where the CPU has bfloat16 instructions; fp32; auto: "
                       "bf16 where the CPU has them (AVX512-BF16 or AMX), else fp32", choices=PRECISIONS)


def use_bf16(precision: str) -> bool:
    """Whether ``--precision`` means bfloat16 here: ``bf16``, or ``auto`` on a CPU that computes in
    bfloat16 natively (oneDNN's check: AVX512-BF16 or AMX; elsewhere it is emulated, slower than float32)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision is one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision == "bf16"
    import torch

    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def arg(default, help: str, positional: bool = False, choices=None, required: bool = False):
    """A config field with its ``--help`` text; ``required``: the command line must give it (``default``
    is only what a config built in Python starts from)."""
    return field(default=default, metadata={"help": help, "positional": positional, "choices": choices,
                                            "required": required})


BOUNDS: dict[str, tuple[float | None, float | None]] = {
    "seed": (0, None), "finetune_layers": (0, None), "finetune_every": (0, None), "learning_starts": (0, None), "lookahead": (0, None),
    "hit_weight": (0, None), "identity_weight": (0, None), "temperature": (0, None), "progress_every": (0, None),
    "epsilon_start": (0, 1), "epsilon_end": (0, 1), "gamma": (0, 1), "pickup_fraction": (0, 1),
    "threshold": (0, 1), "target_tau": (0, 1), "penalty": (None, None), "min_reward": (None, 0),
}
"""Inclusive ``(low, high)`` of the numeric flags that are not counts; every other integer flag
(steps, intervals, episodes, sizes) must be at least 1 and every other float above 0."""


def bounded(kind: type, name: str):
    """An argparse ``type`` that parses ``kind`` and refuses values outside the flag's bounds."""
    low, high = BOUNDS.get(name, (1, None) if kind is int else (None, None))

    def convert(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if value != value:                                 # NaN
            raise argparse.ArgumentTypeError("nan is not a number")
        if kind is float and abs(value) == float("inf"):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        if name not in BOUNDS and kind is float and value <= 0:
            raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
        if low is not None and value < low or high is not None and value > high:
            span = f"at least {low}" if high is None else f"at most {high}" if low is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"must be {span}, got {text}")
        return value

    convert.__name__ = kind.__name__                       # argparse names the type in its errors
    return convert


def add_config(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """Add one flag per field of ``config_cls`` (a dataclass) to ``parser``; numeric flags are
    checked against their bounds (:data:`BOUNDS`) as they are parsed."""
    hints = typing.get_type_hints(config_cls)
    for f in fields(config_cls):
        kind = hints[f.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # Optional[X] or X | None
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        meta = dict(f.metadata)
        help_text = meta.get("help", "")
        if f.default is not MISSING and f.default not in (None, ()) and kind is not bool and not meta.get("required"):
            help_text += f" (default: {f.default})"
        if meta.get("positional"):
            many = typing.get_origin(kind) is list
            nargs = ("+" if f.default is None else "*") if many else None
            default: dict[str, typing.Any] = {} if f.default is None else {"default": f.default}
            parser.add_argument(f.name, nargs=nargs, choices=meta.get("choices"), help=help_text, **default)
        elif kind is bool:  # on by default: --name / --no-name
            action = argparse.BooleanOptionalAction if f.default else "store_true"
            parser.add_argument("--" + f.name.replace("_", "-"), action=action, default=f.default, help=help_text)
        else:
            convert = bounded(kind, f.name) if kind in (int, float) else kind
            parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=convert, default=f.default,
                                choices=meta.get("choices"), help=help_text, required=meta.get("required", False))


def config_from_args(config_cls: type, args: argparse.Namespace):
    return config_cls(**{f.name: getattr(args, f.name) for f in fields(config_cls)})


def check_values(config_cls: type, values: dict, where: str) -> None:
    """A ValueError naming ``where`` and the key unless every value of ``values`` whose key is a
    field of ``config_cls`` (a dataclass) has the field's type (``None`` for an optional one; an
    int for a float)."""
    hints = typing.get_type_hints(config_cls)
    for f in fields(config_cls):
        if f.name not in values:
            continue
        kind, value = hints[f.name], values[f.name]
        kinds = typing.get_args(kind) if typing.get_origin(kind) in (typing.Union, types.UnionType) else (kind,)
        allowed = tuple(k for k in kinds if isinstance(k, type))
        if float in allowed:
            allowed += (int,)
        if not isinstance(value, allowed) or isinstance(value, bool) and bool not in allowed:
            names = " or ".join("null" if k is type(None) else k.__name__ for k in kinds if isinstance(k, type))
            raise ValueError(f"{where}: {f.name!r} is {type(value).__name__} {value!r:.40}, not {names}")


@dataclass
class LoopConfig:
    """The loop's own settings, shared by every off-policy trainer's config (which adds
    ``steps``, ``num_envs``, ``steps_per_update`` and its own)."""

    epsilon_start: float = arg(1.0, "initial exploration rate")
    epsilon_end: float = arg(0.05, "final exploration rate")
    epsilon_decay_steps: int = arg(100_000, "environment steps over which epsilon decays linearly")
    target_tau: float = arg(0.01, "Polyak rate of the target network per update")
    learning_starts: int = arg(5_000, "environment steps before the first update")
    eval_every: int = arg(25_000, "environment steps between evaluations (their steps are counted apart)")
    eval_episodes: int = arg(100, "episodes per task at each evaluation")
    checkpoint_every: int = arg(25_000, "environment steps between checkpoints")
    progress_every: float = arg(10.0, "seconds between progress lines between evaluations")
    resume: bool = arg(False, "continue the run in --out from its last checkpoint")
    overwrite: bool = arg(False, "start again in an --out that holds a run (its checkpoint and log are deleted)")
