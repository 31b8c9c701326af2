"""The `cuas` console script: one subcommand per module.

Each subcommand lives in its own module, which exposes
`add_arguments(parser: argparse.ArgumentParser) -> None` and
`run(args: argparse.Namespace) -> int`. Only the module of the subcommand
that is invoked is imported, so `cuas --help` stays fast and `gcs_plugin`
never imports torch or `models` unless the user asks for training.

Bad input: a command raises a ValueError (SessionError and the config's errors are
ValueErrors; library code raises its own errors, never a CLI one) or an OSError
(FileNotFoundError, PermissionError, ...) from validation; it is printed as one line
`cuas COMMAND: error: PATH: what was wrong` with exit 2, and so is a bad argument
(argparse's usage block is left out: `--help` shows it).
Any other exception is a bug: one line `cuas COMMAND: internal error: ...`, exit 1.
`--debug` (before or after COMMAND) shows the traceback instead, for both.

Logs: every command takes `--log-level` and `--log-format {logfmt,json}` (added here,
set up with adapters.logs.setup_logging before the command runs).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from adapters.logs import add_log_arguments, setup_logging

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("sim_harness.world.cli_sim", "write a simulated session"),
    "replay": ("sim_harness.eval.site_replay",
               "run the loop on a session (or every array of a site session and the "
               "fusion), write tracks.csv (+ tlog)"),
    "run": ("gcs_plugin.app.live", "live: zenoh in, MAVLink out"),
    "publish": ("gcs_plugin.app.cli_publish", "play a session onto zenoh"),
    "record": ("gcs_plugin.app.cli_record", "write what arrives on zenoh into a session"),
    "config": ("gcs_plugin.app.cli_config", "print a commented example site.toml"),
    "survey": ("gcs_plugin.app.cli_survey", "find the reflecting plane below an array (no truth)"),
    "train": ("models.cli_train", "stage I/II localizer, stage III policy"),
    "export": ("models.export", "torch -> ONNX with parity check and model card"),
    "eval": ("sim_harness.eval.eval_cli", "metrics tables on a benchmark of sessions "
             "(or of site sessions, or of several drones)"),
    "report": ("sim_harness.eval.report", "tables + figures (Markdown + PNG)"),
    "bench": ("cuas.bench", "performance figures"),
    "import": ("gcs_plugin.app.cli_import", "a field recording (WAV/FLAC/RF64) into a session"),
    "capture": ("gcs_plugin.app.cli_capture", "a sound card onto zenoh, as a mic node"),
    "devices": ("gcs_plugin.app.cli_devices", "the sound cards' inputs"),
    "certs": ("gcs_plugin.app.cli_certs", "a site CA and node certificates (zenoh mutual TLS)"),
    "view": ("sim_harness.eval.view_replay", "the operator's web page: live (--config) or "
             "a replayed session"),
}


BAD_INPUT = (ValueError, OSError)
"""What a command raises for bad input (a bad session, file or argument): exit status 2."""


def one_line(text: str) -> str:
    """A message on one line: its non-empty lines joined with "; "."""
    return "; ".join(s.strip() for s in str(text).splitlines() if s.strip())


def error_message(exc: BaseException) -> str:
    """The `PATH: what was wrong` part of an error line (an OSError that carries a file
    name but no message of ours is written `FILE: strerror`)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return one_line(f"{exc.filename}: {exc.strerror}")
    return one_line(str(exc)) or type(exc).__name__


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line `PROG: error: MESSAGE`, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {one_line(message)} (`{self.prog} --help` for "
                     "the options)\n")


def _top_parser() -> argparse.ArgumentParser:
    epilog = "commands:\n" + "\n".join(f"  {n:<9} {h}" for n, (_, h) in COMMANDS.items())
    p = OneLineParser(
        prog="cuas",
        description="Acoustic counter-UAV cueing for MAVLink ground stations.",
        epilog=epilog + "\n\n`cuas COMMAND --help` for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND", help="subcommand")
    p.add_argument("-V", "--version", action="version", version=f"cuas {package_version()}")
    return p


def package_version() -> str:
    """The installed cuas distribution's version (pyproject.toml's), "unknown" if it is not
    installed (run from a source tree without `pip install`)."""
    from importlib.metadata import PackageNotFoundError, version  # start-up: --version only

    try:
        return version("cuas")
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cuas` console script."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    debug = bool(args_in) and args_in[0] == "--debug"
    if debug:
        args_in = args_in[1:]
    if args_in and args_in[0] in ("-V", "--version"):
        print(f"cuas {package_version()}")
        return 0
    if not args_in or args_in[0] in ("-h", "--help"):
        top.print_help()
        return 0 if args_in else 2
    name = args_in[0]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    module_name, help_line = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = OneLineParser(prog=f"cuas {name}", description=help_line)
    module.add_arguments(parser)
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error instead of one line")
    add_log_arguments(parser)  # --log-level, --log-format: the same for every command
    args = parser.parse_args(args_in[1:])
    debug = debug or args.debug
    setup_logging(args.log_level, args.log_format)
    try:
        return int(module.run(args) or 0)
    except BAD_INPUT as exc:
        if debug:
            raise
        print(f"cuas {name}: error: {error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cuas {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug:
            raise
        print(f"cuas {name}: internal error: {type(exc).__name__}: {error_message(exc)} "
              "(`--debug` shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
