"""The `cuas` console script: one subcommand per module.

Each subcommand lives in its own module, which exposes
`add_arguments(parser: argparse.ArgumentParser) -> None` and
`run(args: argparse.Namespace) -> int`. Only the module of the subcommand
that is invoked is imported, so `cuas --help` stays fast and `gcs_plugin`
never imports torch or `models` unless the user asks for training.

Bad input: a command raises `CliError` (or ValueError/FileNotFoundError from
validation); it is printed as one line `cuas <cmd>: error: ...` with exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("sim_harness.cli_sim", "write a simulated session"),
    "replay": ("sim_harness.replay", "run the loop on a session, write tracks.csv (+ tlog)"),
    "run": ("gcs_plugin.live", "live: zenoh in, MAVLink out"),
    "publish": ("gcs_plugin.cli_publish", "play a session onto zenoh"),
    "record": ("gcs_plugin.cli_record", "write what arrives on zenoh into a session"),
    "config": ("gcs_plugin.cli_config", "print a commented example site.toml"),
    "survey": ("gcs_plugin.cli_survey", "find the reflecting plane below an array (no truth)"),
    "train": ("models.cli_train", "stage I/II localizer, stage III policy"),
    "export": ("models.export", "torch -> ONNX with parity check and model card"),
    "eval": ("sim_harness.evaluate", "metrics tables on a benchmark of sessions"),
    "report": ("sim_harness.report", "tables + figures (Markdown + PNG)"),
    "bench": ("sim_harness.bench", "performance figures"),
}


class CliError(Exception):
    """Bad user input: printed as one line, exit status 2."""


def _top_parser() -> argparse.ArgumentParser:
    epilog = "commands:\n" + "\n".join(f"  {n:<9} {h}" for n, (_, h) in COMMANDS.items())
    p = argparse.ArgumentParser(
        prog="cuas",
        description="Acoustic counter-UAV cueing for MAVLink ground stations.",
        epilog=epilog + "\n\n`cuas COMMAND --help` for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND", help="subcommand")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cuas` console script."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not args_in or args_in[0] in ("-h", "--help"):
        top.print_help()
        return 0 if args_in else 2
    name = args_in[0]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    module_name, help_line = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"cuas {name}", description=help_line)
    module.add_arguments(parser)
    args = parser.parse_args(args_in[1:])
    try:
        return int(module.run(args) or 0)
    except (CliError, ValueError, FileNotFoundError) as exc:
        print(f"cuas {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cuas {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
