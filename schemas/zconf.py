"""Shared Zenoh connectivity flags (as zenoh-python's examples have them) and the config builder.

    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    args = parser.parse_args()
    conf = zenoh_config(args, default_listen=["tcp/127.0.0.1:7447"])     # the server
    conf = zenoh_config(args, default_connect=["tcp/127.0.0.1:7447"])    # a client

Precedence, lowest first: Zenoh's own defaults < ours (peer mode, multicast and gossip scouting
off, the given default endpoints) < ``--config FILE`` (when given, it replaces ours entirely) <
``--mode/--listen/--connect/--multicast-scouting`` < ``--cfg KEY:VALUE`` (applied last, in order).
Nothing here re-invents Zenoh's configuration: every flag becomes one ``insert_json5`` call.
"""
from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:  # annotations only: building a parser must not need the zenoh wheel
    import zenoh

DEFAULT_SERVER_ENDPOINT = "tcp/127.0.0.1:7447"


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    g = parser.add_argument_group("zenoh", "Zenoh connectivity (passed through to Zenoh's configuration)")
    g.add_argument("--config", "-c", dest="zenoh_config", metavar="FILE",
                   help="Zenoh configuration file (JSON5); replaces ffcomp's defaults")
    g.add_argument("--mode", "-m", choices=("peer", "client", "router"), help="Zenoh session mode (default: peer)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="any Zenoh config key with a JSON5 value, e.g. 'transport/link/tx/lease:3000' (repeatable)")
    g.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_false",
                   help="disable multicast scouting (the default)")
    g.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_true",
                   help="enable multicast scouting (find peers on the LAN without --connect)")
    parser.set_defaults(multicast_scouting=None)
    return parser


def parse_cfg_item(item: str) -> tuple[str, str]:
    """'KEY:VALUE' -> (key, json5 value); split at the first ':' (values may contain ':')."""
    key, sep, value = item.partition(":")
    if not sep or not key.strip() or not value.strip():
        raise ValueError(f"--cfg expects KEY:VALUE (VALUE in JSON5), got {item!r}")
    return key.strip(), value.strip()


def zenoh_config(args: argparse.Namespace, default_listen: Sequence[str] = (),
                 default_connect: Sequence[str] = (), default_mode: str = "peer") -> zenoh.Config:
    """A ``zenoh.Config`` from the parsed flags of :func:`add_zenoh_args`. Raises ValueError on bad input."""
    import zenoh  # imported here: building a parser must not need the zenoh wheel

    file = getattr(args, "zenoh_config", None)
    if file:
        try:
            conf = zenoh.Config.from_file(file)
        except Exception as exc:  # zenoh raises ZError for missing files and JSON5 errors alike
            raise ValueError(f"cannot read Zenoh config {file!r}: {exc}") from None
    else:
        conf = zenoh.Config()
        _insert(conf, "mode", json.dumps(default_mode))
        _insert(conf, "scouting/multicast/enabled", "false")
        _insert(conf, "scouting/gossip/enabled", "false")
        _insert(conf, "listen/endpoints", json.dumps(list(default_listen)))
        _insert(conf, "connect/endpoints", json.dumps(list(default_connect)))
    if getattr(args, "mode", None):
        _insert(conf, "mode", json.dumps(args.mode))
    if getattr(args, "listen", None):
        _insert(conf, "listen/endpoints", json.dumps(list(args.listen)))
    if getattr(args, "connect", None):
        _insert(conf, "connect/endpoints", json.dumps(list(args.connect)))
    if getattr(args, "multicast_scouting", None) is not None:
        _insert(conf, "scouting/multicast/enabled", json.dumps(bool(args.multicast_scouting)))
    for item in getattr(args, "cfg", None) or ():
        key, value = parse_cfg_item(item)
        _insert(conf, key, value)
    return conf


def _insert(conf: zenoh.Config, key: str, value: str) -> None:
    try:
        conf.insert_json5(key, value)
    except Exception as exc:
        raise ValueError(f"invalid Zenoh config {key}={value}: {exc}") from None


def client_config(connect: Sequence[str] = (DEFAULT_SERVER_ENDPOINT,), listen: Sequence[str] = ()) -> zenoh.Config:
    """A peer-mode client config without any flags: connect to ``connect``, listen nowhere, no scouting."""
    ns = argparse.Namespace(zenoh_config=None, mode=None, listen=[], connect=[], cfg=[], multicast_scouting=None)
    return zenoh_config(ns, default_listen=listen, default_connect=connect)
