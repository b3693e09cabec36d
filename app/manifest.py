"""Launch manifests: what one machine of a deployment runs (see deploy/machines/*.toml)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from uwbquad.common.config import from_dict
from uwbquad.common.errors import ConfigError

RUNNABLE = ("plant", "uwb", "estimator", "controller")


@dataclass(frozen=True)
class MachineManifest:
    """name: the machine's role; services: which of plant, uwb, estimator, controller it runs;
    router_listen: endpoint of a router this machine hosts ("" for none); connect: the router its
    processes connect to ("" means this machine's own router); dashboard and where it binds;
    config: the stack configuration file ("" for the defaults)."""

    name: str
    services: tuple[str, ...] = ()
    router_listen: str = ""
    connect: str = ""
    dashboard: bool = False
    dashboard_host: str = "127.0.0.1"
    dashboard_port: int = 8080
    config: str = ""
    time_scale: float = 1.0

    def __post_init__(self) -> None:
        for s in self.services:
            if s not in RUNNABLE:
                raise ConfigError(f"manifest {self.name!r}: unknown service {s!r}; services are {RUNNABLE}")
        if len(set(self.services)) != len(self.services):
            raise ConfigError(f"manifest {self.name!r}: a service is listed twice in {self.services}")
        if not self.router_listen and not self.connect:
            raise ConfigError(f"manifest {self.name!r}: give router_listen (host the router) or connect (use one)")
        if not 0 < self.dashboard_port < 65536:
            raise ConfigError(f"manifest {self.name!r}: dashboard_port {self.dashboard_port} is not a TCP port")
        if not self.time_scale > 0:
            raise ConfigError(f"manifest {self.name!r}: time_scale must be > 0")

    @property
    def endpoint(self) -> str:
        """The endpoint this machine's processes connect to."""
        return self.connect or self.router_listen.replace("0.0.0.0", "127.0.0.1")


def load_manifest(path: str | Path) -> MachineManifest:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"manifest file {str(p)!r} does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"manifest file {str(p)!r} is not valid TOML: {exc}") from None
    return from_dict(MachineManifest, data, path=f"manifest {p.name}")
