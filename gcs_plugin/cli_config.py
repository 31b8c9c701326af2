"""`cuas config`: print a commented example site.toml, or check one.

    cuas config example > site.toml
    cuas config check site.toml
"""

from __future__ import annotations

import argparse
import json
import sys

from gcs_plugin.config import EXAMPLE_TOML, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=["example", "check"],
                        help="example: print a commented site.toml (loopback only); "
                             "check: validate FILE and print a summary")
    parser.add_argument("file", nargs="?", default=None, help="site.toml to check")


def run(args: argparse.Namespace) -> int:
    if args.action == "example":
        sys.stdout.write(EXAMPLE_TOML)
        return 0
    if args.file is None:
        raise ValueError("cuas config check needs a FILE (e.g. cuas config check site.toml)")
    cfg = load_config(args.file)
    summary = {
        "site": cfg.site.name,
        "zenoh": {"mode": cfg.zenoh.mode, "listen": list(cfg.zenoh.listen),
                  "connect": list(cfg.zenoh.connect),
                  "multicast_scouting": cfg.zenoh.multicast_scouting,
                  "loopback_only": cfg.zenoh.loopback_only()},
        "arrays": [{"id": a.array_id, "fs": a.fs,
                    "geometry": "config" if a.geometry is not None else "info queryable",
                    "mics": None if a.geometry is None else a.geometry.n_mics}
                   for a in cfg.arrays],
        "models": {"localizer": cfg.models.localizer, "policy": cfg.models.policy},
        "mavlink": None if cfg.mavlink is None else cfg.mavlink.url,
        "cameras": [c.name for c in cfg.cameras],
        "sbs": None if cfg.sbs is None or not cfg.sbs.enabled else f"{cfg.sbs.host}:{cfg.sbs.port}",
    }
    print(json.dumps(summary))
    return 0
