"""What each column of ``cycles.csv`` is: its unit and a one-line meaning (the table of ``docs/run-files.md``).

The files written beside ``cycles.csv`` (``cycles.mf4``, ``run.mcap``) and the live view take their units and
comments from here, so a channel in asammdf or a field in Foxglove says what it is.  Columns are named as
:func:`fivebar_hil.cycle.loop.log_columns` names them; ``{j}`` is the joint number.  The plant's live view uses
a few more (``qd{j}_true``, ``strain_true``: the plant's true state).
"""
from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class Column:
    """A column's unit (as ``cycles.csv``'s documentation writes it) and meaning."""

    unit: str
    comment: str


#: per-cycle columns without a joint number
_PLAIN: dict[str, Column] = {
    "t": Column("s", "loop clock: cycle k's SYNC at k * P"),
    "cycle": Column("", "cycle index k, from 0"),
    "sync_lateness_us": Column("us", "how late the SYNC was sent after its slot t0 + k * P (0 in lockstep)"),
    "feedback_latency_us": Column("us", "SYNC sent to the last TPDO of the cycle received"),
    "compute_us": Column("us", "feedback complete to commands computed (estimator, controller, checks)"),
    "command_latency_us": Column("us", "SYNC sent to the last RPDO sent"),
    "miss": Column("", "1: a deadline miss (feedback missing, or the commands sent after the next SYNC was due)"),
    "held": Column("", "1: the feedback was unusable and the last command was repeated"),
    "strain": Column("m/m", "surface strain at the gauge (ADC counts x strain_per_count, 0x6401:01)"),
    "strain_true": Column("m/m", "the plant's true, noise-free surface strain at the gauge"),
    "tip_est": Column("m", "tip deflection estimated by the Kalman filter"),
    "tip_true": Column("m", "the plant's true tip deflection"),
    "t_epoch": Column("s", "the SYNC's send time, s since 1970-01-01 UTC (the time base of can.log)"),
}

#: per-joint columns: the name with ``{j}`` for the joint number
_JOINT: dict[str, Column] = {
    "q{j}": Column("rad", "joint {j} angle measured at the SYNC (position actual 0x6064)"),
    "qd{j}": Column("rad/s", "joint {j} speed measured at the SYNC (velocity actual 0x606C)"),
    "q{j}_ref": Column("rad", "joint {j} reference of the trajectory at this SYNC"),
    "tau{j}": Column("N*m", "joint {j} torque commanded in this cycle (acts from the next SYNC)"),
    "tau{j}_actual": Column("N*m", "joint {j} torque actual value 0x6077 in the drive's TPDO"),
    "q{j}_true": Column("rad", "joint {j} true angle of the plant at this SYNC"),
    "qd{j}_true": Column("rad/s", "joint {j} true speed of the plant at this SYNC"),
    "tau{j}_plant": Column("N*m", "joint {j} torque the plant applied from this SYNC on (the drive's quantised "
                                  "command)"),
    "statusword{j}": Column("", "drive {j} CiA 402 statusword 0x6041 of the cycle's feedback"),
}

_JOINT_RE = {re.compile("^" + re.escape(k).replace(r"\{j\}", r"(\d+)") + "$"): k for k in _JOINT}


def joint_of(name: str) -> tuple[str, int] | None:
    """``(pattern, joint)`` of a per-joint column (``("q{j}_ref", 2)`` for ``q2_ref``), None for another."""
    for rx, pattern in _JOINT_RE.items():
        m = rx.match(name)
        if m:
            return pattern, int(m.group(1))
    return None


def column(name: str) -> Column:
    """Unit and meaning of column ``name`` (an unknown column: no unit, its name as the meaning)."""
    if name in _PLAIN:
        return _PLAIN[name]
    found = joint_of(name)
    if found is None:
        return Column("", name)
    pattern, j = found
    c = _JOINT[pattern]
    return Column(c.unit, c.comment.format(j=j))


def per_joint(pattern: str) -> Column:
    """Unit and meaning of a per-joint column ``pattern`` (``"q{j}"``) for every joint at once."""
    c = _JOINT[pattern]
    return Column(c.unit, c.comment.replace("joint {j} ", "").replace("drive {j} ", "each drive's "))
