"""Config dataclasses for the command line: every field carries its ``--help`` text."""

from __future__ import annotations

import argparse
import typing
from dataclasses import MISSING, field, fields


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
        if f.default is not MISSING and f.default not in (None, ()) and kind is not bool:
            help_text += f" (default: {f.default})"
        if meta.get("positional"):
            many = typing.get_origin(kind) is list
            nargs = ("+" if f.default is None else "*") if many else None
            parser.add_argument(f.name, nargs=nargs, choices=meta.get("choices"), help=help_text,
                                **({} if f.default is None else {"default": f.default}))
        elif kind is bool:  # on by default: --name / --no-name
            action = argparse.BooleanOptionalAction if f.default else "store_true"
            parser.add_argument("--" + f.name.replace("_", "-"), action=action, default=f.default, help=help_text)
        else:
            parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=kind, default=f.default,
                                choices=meta.get("choices"), help=help_text)


def config_from_args(config_cls: type, args: argparse.Namespace):
    return config_cls(**{f.name: getattr(args, f.name) for f in fields(config_cls)})
