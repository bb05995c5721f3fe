"""Exceptions for user mistakes: the CLI prints them as one line, never a traceback.

:class:`UserError` is an :class:`controllers.errors.InputError`, the one-line error of the
control laws and trajectories, so that one ``except InputError`` catches both.
"""
from __future__ import annotations

from controllers.errors import InputError

from .config import ConfigError


class UserError(InputError):
    """Bad input from the user (arguments, files, trajectory, bus setup): printed as one line."""


__all__ = ["ConfigError", "InputError", "UserError"]
