"""Typed configs that document themselves: each field carries its help text in its metadata,
and the command line is built from the dataclass (no parsing of source comments)."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any


def knob(default: Any, help: str) -> Any:
    """A dataclass field with a default and the help text ``--help`` shows."""
    return dataclasses.field(default=default, metadata={"help": help})


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One ``--flag`` per field of ``cls`` (``--x/--no-x`` for booleans), typed and documented."""
    hints = typing.get_type_hints(cls)  # the annotations are strings (PEP 563)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        text = f"{f.metadata.get('help', '')} (default: {f.default!r})".strip()
        kind = hints[f.name]
        if kind is bool:
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=f.default, help=text
            )
        elif typing.get_origin(kind) is typing.Literal:
            # The choices come from the Literal type. The config refuses any other value on one
            # line (argparse's own choices check would print the usage line too).
            choices = typing.get_args(kind)
            metavar = "{" + ",".join(choices) + "}"
            parser.add_argument(flag, type=str, default=f.default, metavar=metavar, help=text)
        else:
            parser.add_argument(flag, type=kind, default=f.default, help=text)


def from_args(cls: type, args: argparse.Namespace) -> Any:
    """The ``cls`` instance that the parsed flags describe."""
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
