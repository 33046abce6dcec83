"""Error types that carry what was wrong and where, for user-facing messages."""

from __future__ import annotations


class LpsError(Exception):
    """Base of every error this project raises on purpose (never a bare traceback for users)."""


class ConfigError(LpsError):
    """A configuration or scenario value is wrong. ``key`` is the dotted path of the field."""

    def __init__(self, key: str, message: str, source: str | None = None):
        self.key = key
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {message}")


class DecodeError(LpsError):
    """A message, frame or file could not be decoded."""


class RecordingError(LpsError):
    """A recording cannot be used for what was asked."""
