"""Exceptions for user mistakes: the CLI prints them as one line, never a traceback."""
from __future__ import annotations

from .config import ConfigError


class UserError(Exception):
    """Bad input from the user (arguments, files, trajectory, bus setup): printed as one line."""


__all__ = ["ConfigError", "UserError"]
