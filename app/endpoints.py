"""zenoh endpoints as a person types them: checked before any session opens, so a typo is refused at
once with its name instead of being retried forever."""

from __future__ import annotations

import json
import re

import zenoh

from uwbquad.common.errors import ConfigError

# zenoh 1.x link protocols; those with an address of the form HOST:PORT are checked further.
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
LOCAL_ROUTER = "tcp/127.0.0.1:7447"

_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:\[\]]+):(?P<port>[^:]*)$")


def check_endpoint(endpoint: str, flag: str, *, listen: bool = False) -> str:
    """Return `endpoint` ("tcp/HOST:PORT", zenoh's PROTOCOL/ADDRESS[?METADATA][#CONFIG]) if it is well
    formed, else raise ConfigError naming `flag`. A listening endpoint may take port 0 (any free port)."""
    protocol, sep, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not sep or not protocol or not address:
        raise ConfigError(f"{flag} {endpoint!r}: an endpoint reads PROTOCOL/ADDRESS, e.g. {LOCAL_ROUTER}")
    if protocol not in HOST_PORT_PROTOCOLS + OTHER_PROTOCOLS:
        raise ConfigError(f"{flag} {endpoint!r}: unknown protocol {protocol!r}; zenoh speaks "
                          f"{', '.join(HOST_PORT_PROTOCOLS + OTHER_PROTOCOLS)}")
    if protocol in HOST_PORT_PROTOCOLS:
        m = _HOST_PORT.match(address)
        if m is None:
            raise ConfigError(f"{flag} {endpoint!r}: the address must read HOST:PORT, e.g. {LOCAL_ROUTER}")
        port = m.group("port")
        lowest = 0 if listen else 1
        if not port.isdigit() or not lowest <= int(port) <= 65535:
            raise ConfigError(f"{flag} {endpoint!r}: port {port!r} is not a number from {lowest} to 65535")
    return endpoint


def host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a HOST:PORT endpoint (IPv6 brackets kept off), None for other protocols."""
    protocol, _, rest = endpoint.partition("/")
    if protocol not in HOST_PORT_PROTOCOLS:
        return None
    m = _HOST_PORT.match(re.split(r"[?#]", rest, maxsplit=1)[0])
    if m is None or not m.group("port").isdigit():
        return None
    return m.group("host").strip("[]"), int(m.group("port"))


def endpoints_of(conf: zenoh.Config, key: str) -> list[str]:
    """The endpoints a zenoh config lists under `key` ("connect/endpoints" or "listen/endpoints"); a
    per-mode table ({router: [...], peer: [...]}) gives the entry for the config's mode."""
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):
        value = value.get(json.loads(conf.get_json("mode")), [])
    return [str(e) for e in value] if isinstance(value, list) else []
