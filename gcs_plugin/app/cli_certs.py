"""`cuas certs`: a site CA and node certificates for zenoh's mutual TLS ([zenoh.tls]).

    cuas certs init --out certs                         # certs/ca.pem, certs/ca.key
    cuas certs node plugin --out certs --san 192.168.1.10
    cuas certs node node-rig1 --out certs               # certs/node-rig1.pem, .key

NAME is the certificate's common name, what [zenoh.access] lists. `--san` (repeatable)
names the addresses/host names the node is reached at; the default is loopback only
(localhost, 127.0.0.1, ::1). Keep ca.key off the nodes: each node gets ca.pem and its
own NAME.pem and NAME.key. Existing files are not overwritten without --force.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gcs_plugin.app.certs import DEFAULT_SANS, make_ca, make_node_cert


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="{init,node}")
    init = sub.add_parser("init", help="a new site CA: DIR/ca.pem and DIR/ca.key")
    init.add_argument("--out", type=Path, required=True, metavar="DIR")
    init.add_argument("--name", default="cuas-site-ca", help="the CA's common name")
    init.add_argument("--force", action="store_true", help="overwrite an existing CA")
    node = sub.add_parser("node", help="a node certificate DIR/NAME.pem + DIR/NAME.key")
    node.add_argument("name", metavar="NAME",
                      help="common name (what [zenoh.access] lists), e.g. plugin, node-rig1")
    node.add_argument("--out", type=Path, required=True, metavar="DIR")
    node.add_argument("--ca", type=Path, default=None, metavar="DIR",
                      help="directory of ca.pem/ca.key (default: --out)")
    node.add_argument("--san", action="append", default=None, metavar="HOST",
                      help="address or host name the node is reached at (repeatable; "
                           f"default {' '.join(DEFAULT_SANS)})")
    node.add_argument("--force", action="store_true", help="overwrite existing files")


def run(args: argparse.Namespace) -> int:
    if args.action == "init":
        cert, key = make_ca(args.out, name=args.name, force=args.force)
    else:
        sans = tuple(args.san) if args.san else DEFAULT_SANS
        cert, key = make_node_cert(args.out, args.name, sans=sans, ca_dir=args.ca,
                                   force=args.force)
    print(json.dumps({"certificate": str(cert), "private_key": str(key)}))
    return 0
