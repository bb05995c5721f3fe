"""The built-in ``lqi`` controller with a step that takes longer at given cycles, for runs whose commands go out
after later SYNCs (``test_replay_skipped.py``).  The torques are the ``lqi`` controller's: only when they are
returned changes."""
from __future__ import annotations

import time

from controllers.interface import Cycle, Torques
from controllers.standard import DampedRigidController


class SlowAt(DampedRigidController):
    """``lqi``, whose step at cycle ``at[i]`` returns ``delay_s[i]`` s later (wall clock)."""

    def __init__(self, at: list[int], delay_s: list[float], **kw) -> None:
        super().__init__(**kw)
        if len(at) != len(delay_s):
            raise ValueError("at and delay_s: one delay a cycle")
        self.delays = {int(k): float(d) for k, d in zip(at, delay_s, strict=True)}

    def step(self, c: Cycle) -> Torques:
        tau = super().step(c)
        delay = self.delays.get(int(c.k))
        if delay:
            time.sleep(delay)
        return tau
