"""`cuas config`: print a commented example site.toml, or check one.

    cuas config example > site.toml
    cuas config check site.toml

The summary's `exposed` names every listener other hosts can reach (zenoh listen
endpoints and multicast scouting, SBS-1, a MAVLink udpin/tcpin), `remote` every
connection out to another host, and `loopback_only` is true only when both are empty.
"""

from __future__ import annotations

import argparse
import json
import sys

from gcs_plugin.app.config import EXAMPLE_TOML, load_config
from gcs_plugin.app.exposure import loopback_only, remote_peers, site_exposures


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
                  "tls": cfg.zenoh.tls is not None,
                  "access_control": None if cfg.zenoh.access is None else
                  {"plugin": cfg.zenoh.access.plugin, "nodes": dict(cfg.zenoh.access.nodes)},
                  "loopback_only": cfg.zenoh.loopback_only()},
        "arrays": [{"id": a.array_id, "fs": a.fs,
                    "geometry": "config" if a.geometry is not None else "info queryable",
                    "mics": None if a.geometry is None else a.geometry.n_mics}
                   for a in cfg.arrays],
        "models": {"localizer": cfg.models.localizer, "policy": cfg.models.policy},
        "mavlink": None if cfg.mavlink is None else cfg.mavlink.url,
        "cameras": [c.name for c in cfg.cameras],
        "sbs": None if cfg.sbs is None or not cfg.sbs.enabled else f"{cfg.sbs.host}:{cfg.sbs.port}",
        "exposed": [e.describe() for e in site_exposures(cfg)],
        "remote": remote_peers(cfg),
        "allow_insecure_remote": cfg.zenoh.allow_insecure_remote,
        "loopback_only": loopback_only(cfg),
    }
    print(json.dumps(summary))
    return 0
