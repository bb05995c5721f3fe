"""Exceptions for user mistakes: the CLI prints them as one line, never a traceback.

:class:`UserError` is an :class:`controllers.errors.InputError`, the one-line error of the
control laws and trajectories, so that one ``except InputError`` catches both.
"""
from __future__ import annotations

from controllers.errors import InputError
from drivers.errors import BusError
from fivebar_hil.config import ConfigError


class UserError(InputError):
    """Bad input from the user (arguments, files, trajectory, bus setup): printed as one line."""


#: every exception the CLI prints as one line with exit status 2 (a CAN bus that cannot be opened is
#: :class:`drivers.errors.BusError`: the drivers know nothing of this package)
INPUT_ERRORS = (InputError, ConfigError, BusError)

__all__ = ["BusError", "ConfigError", "InputError", "UserError", "INPUT_ERRORS"]
