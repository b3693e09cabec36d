"""The project's exceptions: each names what was wrong."""

from __future__ import annotations


class UwbquadError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(UwbquadError, ValueError):
    """A configuration value is impossible; the message names the field."""


class MessageError(UwbquadError, ValueError):
    """A payload failed to decode or validate. `reason` is a short stable tag used in counters;
    `detail` says what was wrong for a log. Where one field was at fault, `field` is its path in the
    message ("delay", "position[1]") and `problem` what is wrong with it ("must be >= 0 s, got -1 s"),
    so a caller can word the error in its own terms (the dashboard names its widgets)."""

    def __init__(self, reason: str, detail: str, *, field: str | None = None, problem: str | None = None) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.field = field
        self.problem = problem


class GeometryError(UwbquadError, ValueError):
    """Anchors cannot give the requested fix (too few, or degenerate geometry)."""
