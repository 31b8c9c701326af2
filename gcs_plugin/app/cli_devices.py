"""`cuas devices [--json]`: the sound cards' inputs (PortAudio index, name, input
channels, default rate, host API), so that `cuas capture --device` can name one."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict

from adapters.soundcard import list_input_devices


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="one JSON object per line")


def run(args: argparse.Namespace) -> int:
    try:
        devs = list_input_devices()
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None
    if args.json:
        for d in devs:
            print(json.dumps(asdict(d)))
        return 0
    if not devs:
        print("no input devices (is the audio server running, the card plugged in?)")
        return 0
    print(f"{'index':>5}  {'channels':>8}  {'default_fs':>10}  {'host_api':<28} name")
    for d in devs:
        print(f"{d.index:>5}  {d.channels:>8}  {d.default_fs:>10.0f}  {d.host_api:<28} {d.name}")
    return 0
