"""The project's exceptions: each names what was wrong."""

from __future__ import annotations


class UwbquadError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(UwbquadError, ValueError):
    """A configuration value is impossible; the message names the field."""


class MessageError(UwbquadError, ValueError):
    """A payload failed to decode or validate. `reason` is a short stable tag used in counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class GeometryError(UwbquadError, ValueError):
    """Anchors cannot give the requested fix (too few, or degenerate geometry)."""
