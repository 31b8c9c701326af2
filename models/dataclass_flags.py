"""Command-line flags from a dataclass: one `--flag` per field, its docstring the help.

The training commands (models.cli_train) declare their settings once, as dataclass fields
with a docstring each (`TrainArgs`, `PolicyTrainArgs`); `add_dataclass_flags` turns them
into argparse options, `dataclass_from_args` back into the dataclass, and `field_docs`
gives the docstrings (the model cards record them beside the values).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
from collections.abc import Mapping, Sequence
from typing import Any


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal after each field)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for a, b in zip(body, body[1:], strict=False):
        if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


def add_dataclass_flags(parser: argparse.ArgumentParser, cls: type,
                        skip: tuple[str, ...] = (), flags: Mapping[str, str] | None = None,
                        choices: Mapping[str, Sequence[str]] | None = None) -> None:
    """One `--flag` per dataclass field, typed from the default, help from its docstring.

    The flag is the field name with dashes (`n_envs` -> `--n-envs`) unless `flags` names
    another (`{"out_dir": "--out"}`); a bool field gets `--flag` / `--no-flag`; `choices`
    limits a field's values. Every flag defaults to None (`dataclass_from_args` then keeps
    the field's default).
    """
    docs = field_docs(cls)
    names = dict(flags or {})
    allowed = dict(choices or {})
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = names.get(f.name, "--" + f.name.replace("_", "-"))
        default = f.default
        help_ = f"{docs.get(f.name, '')} (default: {default!r})".replace("%", "%%")
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, default=None,
                                action=argparse.BooleanOptionalAction, help=help_)
        else:
            parser.add_argument(flag, dest=f.name, type=type(default), default=None,
                                choices=allowed.get(f.name), help=help_)


def dataclass_from_args(cls: type, args: argparse.Namespace, **override: Any) -> Any:
    """Instance of `cls` from the flags that were given (the rest keep their defaults)."""
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
          if getattr(args, f.name, None) is not None}
    return cls(**(kw | override))
