"""Errors of the control laws and trajectories: bad input, reported as one line naming what is wrong."""
from __future__ import annotations


class InputError(ValueError):
    """Bad input to a control law, a controller's parameters or a trajectory (printed as one line)."""


__all__ = ["InputError"]
