"""zenoh configuration for every uwbquad process, and the CLI flags that build it.

Every CLI takes the same flags: --mode, --connect, --listen, --config FILE (a zenoh JSON5 file, the
other flags applied on top of it) and --cfg KEY:JSON5VALUE (any zenoh key, applied last).
Multicast scouting is off by default (it leaves loopback and sees other people's networks); with it
off, scouting/delay is set to 0 so a router or peer does not wait 500 ms at open for scouting that
cannot happen.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable

import zenoh

from uwbquad.common.errors import ConfigError

MODES = ("peer", "client", "router")


def _insert(conf: zenoh.Config, key: str, value: str) -> None:
    try:
        conf.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config {key!r} = {value!r} rejected: {exc}") from None


def parse_cfg_item(item: str) -> tuple[str, str]:
    """Split "KEY:JSON5VALUE" at its first colon (values such as endpoints may hold colons)."""
    key, sep, value = item.partition(":")
    if not sep or not key or not value:
        raise ConfigError(f"zenoh --cfg item must read KEY:JSON5VALUE, got {item!r}")
    return key.strip(), value.strip()


# How a client that lost its router tries again (zenoh's default starts at 1 s and doubles to 4 s):
# a restarted router (its unit's RestartSec is 200 ms) is rejoined within about 0.1 s of its start.
RECONNECT = "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"


def make_config(mode: str | None = "peer", connect: Iterable[str] = (), listen: Iterable[str] = (),
                multicast: bool | None = False, extra: Iterable[str] = (), *, wait_for_router: bool = False,
                base: zenoh.Config | None = None) -> zenoh.Config:
    """A zenoh.Config. mode: "peer", "client", "router" (None: keep base's); connect/listen:
    endpoints such as "tcp/127.0.0.1:7447"; multicast: multicast scouting on or off (None: keep
    base's); extra: "KEY:JSON5VALUE" items applied last; wait_for_router: connect/timeout_ms = -1, so
    a client opens only once its router is up instead of failing at once; base: start from this
    config (e.g. read from a file) instead of zenoh's defaults."""
    conf = base if base is not None else zenoh.Config()
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"zenoh mode must be one of {MODES}, got {mode!r}")
        _insert(conf, "mode", json.dumps(mode))
    connect = list(connect)
    listen = list(listen)
    if connect:
        _insert(conf, "connect/endpoints", json.dumps(connect))
    if listen:
        _insert(conf, "listen/endpoints", json.dumps(listen))
    if multicast is not None:
        _insert(conf, "scouting/multicast/enabled", json.dumps(multicast))
        if not multicast:
            _insert(conf, "scouting/delay", "0")
    if wait_for_router:
        _insert(conf, "connect/timeout_ms", "-1")
    for item in extra:
        _insert(conf, *parse_cfg_item(item))
    return conf


def add_zenoh_args(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """Add --mode --connect --listen --zenoh-config --cfg to `parser` (read back with config_from_args).
    (--config is the stack configuration in uwbquad's commands, hence --zenoh-config.)"""
    group = parser.add_argument_group("zenoh")
    group.set_defaults(default_zenoh_mode=default_mode)
    group.add_argument("--mode", choices=MODES, default=None,
                       help=f"zenoh mode (default: {default_mode}, or the --zenoh-config file's)")
    group.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    group.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 configuration file")
    group.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                       help='any zenoh config key with a JSON5 value, e.g. connect/timeout_ms:-1 '
                            '(repeatable, applied last)')


def config_from_args(ns: argparse.Namespace) -> zenoh.Config:
    """The zenoh.Config that the flags of add_zenoh_args describe. A client waits for its router
    (connect/timeout_ms -1) so a machine's services may start before the router does."""
    base = None
    if ns.zenoh_config is not None:
        try:
            base = zenoh.Config.from_file(ns.zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh --zenoh-config file {ns.zenoh_config!r} rejected: {exc}") from None
    if base is not None:
        # The file's own mode and scouting stand unless a flag overrides them.
        return make_config(ns.mode, ns.connect, ns.listen, multicast=None, extra=ns.cfg, base=base)
    mode = ns.mode or getattr(ns, "default_zenoh_mode", "peer")
    return make_config(mode, ns.connect, ns.listen, multicast=False, extra=ns.cfg,
                       wait_for_router=mode == "client")
