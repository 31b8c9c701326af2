"""`cuas train {localizer,policy,classical} ...`: dispatch to the training modules.

- `localizer`: stages I/II of the Mamba localizer (`models.train_localizer`);
  every field of `TrainArgs` is a flag (`--steps`, `--batch-size`, ...), its
  docstring is the help. `--stage both` runs I then II (II starts from I's best).
- `policy`: stage III PPO (`models.train_policy`, imported lazily).
- `classical`: source-level calibration of the classical localizer
  (`models.train_classical.calibrate_main`, which calls `calibrate_source_level`;
  imported lazily).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
from pathlib import Path
from typing import Any

TARGETS = ("localizer", "policy", "classical")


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
                        skip: tuple[str, ...] = ()) -> None:
    """One `--flag` per dataclass field, typed from the default, help from its docstring."""
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        help_ = f"{docs.get(f.name, '')} (default: {default!r})".replace("%", "%%")
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, default=None,
                                action=argparse.BooleanOptionalAction, help=help_)
        else:
            parser.add_argument(flag, dest=f.name, type=type(default), default=None, help=help_)


def dataclass_from_args(cls: type, args: argparse.Namespace, **override: Any) -> Any:
    """Instance of `cls` from the flags that were given (the rest keep their defaults)."""
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
          if getattr(args, f.name, None) is not None}
    return cls(**(kw | override))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from models.train_localizer import TrainArgs

    sub = parser.add_subparsers(dest="target", required=True, metavar="TARGET")
    loc = sub.add_parser("localizer", help="stages I/II of the Mamba localizer")
    loc.add_argument("--stage", default="both", choices=("1", "2", "both"),
                     help="1: W = W_max, alpha = 1; 2: W, alpha random; both: 1 then 2")
    loc.add_argument("--stage1-steps", type=int, default=None,
                     help="with --stage both: steps of stage I (default: --steps)")
    add_dataclass_flags(loc, TrainArgs, skip=("stage",))
    pol = sub.add_parser("policy", help="stage III PPO policy (models.train_policy)")
    from models.train_policy import add_arguments as add_policy_arguments

    add_policy_arguments(pol)  # its flags start with "--", which REMAINDER would not take
    # its own options follow `--` when the first one starts with a dash:
    # `cuas train classical -- --help`
    cla = sub.add_parser("classical", help="calibrate the classical localizer's source level")
    cla.add_argument("rest", nargs=argparse.REMAINDER,
                     help="arguments for models.train_classical.calibrate_main")


def _lazy(module: str, attr: str, what: str) -> Any:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise ValueError(f"`cuas train {what}` needs module {module}, which is not "
                       f"available ({exc})") from exc
    if not hasattr(mod, attr):
        raise ValueError(f"`cuas train {what}` needs {module}.{attr}, which does not exist yet")
    return getattr(mod, attr)


def _rest(rest: list[str]) -> list[str]:
    return rest[1:] if rest[:1] == ["--"] else list(rest)


def run(args: argparse.Namespace) -> int:
    if args.target == "localizer":
        return _run_localizer(args)
    if args.target == "policy":
        fn = _lazy("models.train_policy", "run", "policy")
        return int(fn(args) or 0)
    if args.target == "classical":
        fn = _lazy("models.train_classical", "calibrate_main", "classical")
        return int(fn(_rest(args.rest)) or 0)
    raise ValueError(f"unknown target {args.target!r} (choose from {', '.join(TARGETS)})")


def _run_localizer(args: argparse.Namespace) -> int:
    from models.train_localizer import TrainArgs, train

    if args.stage in ("1", "2"):
        targs = dataclass_from_args(TrainArgs, args, stage=int(args.stage))
        if targs.stage == 2 and not targs.init_checkpoint:
            default_init = Path(targs.out_dir) / "stage1_best.pt"
            if default_init.is_file():
                targs = dataclasses.replace(targs, init_checkpoint=str(default_init))
        res = train(targs)
        print(f"stage {targs.stage}: best val E {res.best_val_err_m:.3f} m -> "
              f"{res.best_checkpoint} ({res.wall_s:.0f} s)")
        return 0
    base = dataclass_from_args(TrainArgs, args, stage=1)
    s1_steps = args.stage1_steps if args.stage1_steps is not None else base.steps
    r1 = train(dataclasses.replace(base, steps=s1_steps))
    print(f"stage 1: best val E {r1.best_val_err_m:.3f} m -> {r1.best_checkpoint} "
          f"({r1.wall_s:.0f} s)", flush=True)
    r2 = train(dataclasses.replace(base, stage=2, init_checkpoint=str(r1.best_checkpoint)),
               r1.train_sessions, r1.val_sessions, r1.mic_positions)
    print(f"stage 2: best val E {r2.best_val_err_m:.3f} m -> {r2.best_checkpoint} "
          f"({r2.wall_s:.0f} s); stages I+II {r1.wall_s + r2.wall_s:.0f} s")
    return 0

