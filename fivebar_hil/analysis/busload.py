"""Worst-case CAN bus load of the control cycle, from the configured PDO layout.

A virtual bus has no bandwidth limit, so a loop that keeps up there can still
overrun a real bus.  This module counts the bits of every frame of one cycle
(:func:`drivers.cycle.cycle_frames`), adds the heartbeats and the drives'
event-driven statusword TPDOs (at the rate their inhibit time allows) as an
averaged background load, and says whether a rate fits a budget (a fraction of the
bitrate).  Derivation of the frame lengths: ``docs/busload.md``.

Units: bits, bit/s, Hz, seconds; loads and budgets are fractions of the bitrate
(0.7 = 70 %).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from drivers.cycle import CycleFrame, cycle_frames, event_frames, heartbeat_frames, status_frames
from drivers.objects import TpdoLayout
from fivebar_hil.config import RobotConfig
from fivebar_hil.devices import master_setup
from fivebar_hil.errors import UserError

#: Classical CAN's highest bitrate (bit/s).
MAX_BITRATE = 1_000_000
#: Bits of an 11-bit-identifier data frame outside the data field, 3-bit interframe space included.
FIXED_BITS = 47
#: Of those, the bits exposed to stuffing (SOF, identifier, RTR, IDE, r0, DLC, CRC).
STUFFABLE_FIXED_BITS = 34


def frame_bits_nominal(dlc: int) -> int:
    """Length in bits of a standard (11-bit) data frame with ``dlc`` bytes, no stuff bits, 3-bit IFS included."""
    _check_dlc(dlc)
    return FIXED_BITS + 8 * dlc


def frame_bits_worst(dlc: int) -> int:
    """Worst-case length in bits of a standard data frame with ``dlc`` bytes, 3-bit IFS included.

    ``g = 34 + 8*dlc`` bits are exposed to stuffing; after the first stuff bit
    (5 equal bits) every 4 further equal bits can force another, so at most
    ``floor((g - 1) / 4)`` stuff bits (Davis, Burns, Bril, Lukkien 2007).  This
    equals ``55 + 10*dlc``.
    """
    g = STUFFABLE_FIXED_BITS + 8 * dlc
    return frame_bits_nominal(dlc) + (g - 1) // 4


def _check_dlc(dlc: int) -> None:
    if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc!r}: a classical CAN data frame carries 0 to 8 bytes")


@dataclass(frozen=True)
class FrameLoad:
    """One frame with its lengths (bits) and, for heartbeats, its producer period (s)."""

    frame: CycleFrame
    bits_worst: int
    bits_nominal: int

    @property
    def name(self) -> str:
        return self.frame.name

    @property
    def cob_id(self) -> int:
        return self.frame.cob_id

    @property
    def dlc(self) -> int:
        return self.frame.dlc

    @property
    def group(self) -> str:
        return self.frame.group

    def wire_time(self, bitrate: float) -> float:
        """Worst-case time on the wire (s) at ``bitrate`` bit/s."""
        return self.bits_worst / bitrate

    def as_dict(self, bitrate: float) -> dict[str, Any]:
        d = {"name": self.name, "cob_id": self.cob_id, "dlc": self.dlc, "bits_worst": self.bits_worst,
             "bits_nominal": self.bits_nominal, "group": self.group,
             "wire_time_us": self.wire_time(bitrate) * 1e6}
        if self.frame.period_s is not None:
            d["period_s"] = self.frame.period_s
        return d


def _load(frame: CycleFrame) -> FrameLoad:
    return FrameLoad(frame, frame_bits_worst(frame.dlc), frame_bits_nominal(frame.dlc))


@dataclass(frozen=True)
class CycleOrder:
    """Where the period goes, worst case (s).

    SYNC and TPDOs cross first (``sync_tpdo_s``), the master computes, the
    RPDOs cross (``rpdo_s``) before the next SYNC.  ``compute_s`` is what is
    left for the master; ``compute_with_heartbeats_s`` subtracts
    ``heartbeat_burst_s``, every heartbeat that can fall into one period.
    ``sync_window_s`` is the configured 0x1007 window.
    """

    period_s: float
    sync_tpdo_s: float
    rpdo_s: float
    compute_s: float
    heartbeat_burst_s: float
    compute_with_heartbeats_s: float
    sync_window_s: float

    def as_dict(self) -> dict[str, float]:
        """Every duration in microseconds, keys ending in ``_us``."""
        return {name[:-2] + "_us": round(value * 1e6, 3) for name, value in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class BusLoadReport:
    """Bus load of one configuration at one rate and bitrate.

    ``frames`` are sent once per cycle, ``events`` only on controlword changes
    (not counted), ``heartbeats`` every ``heartbeat_ms`` and ``status`` (the
    drives' event-driven statusword TPDOs) at most once per inhibit time (both
    counted as an averaged load: the background).  ``load_worst`` =
    (``bits_per_cycle_worst`` * rate + background bit/s) / bitrate; the maximum
    rates solve the same expression for 1 and for ``budget``.
    """

    config: str
    bitrate: int
    rate_hz: float
    budget: float
    shared_rpdo: bool
    frames: tuple[FrameLoad, ...]
    events: tuple[FrameLoad, ...]
    heartbeats: tuple[FrameLoad, ...]
    bits_per_cycle_worst: int
    bits_per_cycle_nominal: int
    background_bits_per_s_worst: float
    background_bits_per_s_nominal: float
    order: CycleOrder
    tpdo_layout: TpdoLayout = TpdoLayout.CLASSIC
    status: tuple[FrameLoad, ...] = ()

    @property
    def load_cyclic_worst(self) -> float:
        """Worst-case load of the cycle frames alone (fraction of the bitrate)."""
        return self.bits_per_cycle_worst * self.rate_hz / self.bitrate

    @property
    def background_load(self) -> float:
        """Averaged worst-case load of the heartbeats and statusword TPDOs (fraction of the bitrate)."""
        return self.background_bits_per_s_worst / self.bitrate

    @property
    def load_worst(self) -> float:
        """Worst-case load: cycle frames at the rate plus the averaged background (fraction)."""
        return self.load_cyclic_worst + self.background_load

    @property
    def load_nominal(self) -> float:
        """Load without stuff bits (fraction)."""
        return (self.bits_per_cycle_nominal * self.rate_hz + self.background_bits_per_s_nominal) / self.bitrate

    def max_rate(self, fraction: float) -> float:
        """Highest rate (Hz) whose worst-case load stays within ``fraction`` of the bitrate."""
        return max(0.0, (fraction * self.bitrate - self.background_bits_per_s_worst) / self.bits_per_cycle_worst)

    @property
    def max_rate_hz(self) -> float:
        """Highest rate (Hz) at 100 % of the bitrate, worst case."""
        return self.max_rate(1.0)

    @property
    def max_rate_hz_at_budget(self) -> float:
        """Highest rate (Hz) within the budget, worst case."""
        return self.max_rate(self.budget)

    @property
    def event_bits(self) -> int:
        """Worst-case bits of the event-driven frames if all are sent in the same cycle."""
        return sum(f.bits_worst for f in self.events)

    @property
    def fits(self) -> bool:
        """True when the worst-case load is within the budget."""
        return self.load_worst <= self.budget + 1e-12

    def as_dict(self) -> dict[str, Any]:
        """The report as JSON-ready data."""
        return {
            "config": self.config,
            "bitrate": self.bitrate,
            "rate_hz": self.rate_hz,
            "budget": self.budget,
            "shared_rpdo": self.shared_rpdo,
            "tpdo_layout": self.tpdo_layout,
            "frames": [f.as_dict(self.bitrate) for f in self.frames],
            "bits_per_cycle_worst": self.bits_per_cycle_worst,
            "bits_per_cycle_nominal": self.bits_per_cycle_nominal,
            "load_cyclic_worst": self.load_cyclic_worst,
            "background": [f.as_dict(self.bitrate) for f in (*self.heartbeats, *self.status)],
            "background_bits_per_s": self.background_bits_per_s_worst,
            "background_load": self.background_load,
            "load_worst": self.load_worst,
            "load_nominal": self.load_nominal,
            "max_rate_hz": self.max_rate_hz,
            "max_rate_hz_at_budget": self.max_rate_hz_at_budget,
            "fits": self.fits,
            "event_frames": [f.as_dict(self.bitrate) for f in self.events],
            "event_bits": self.event_bits,
            "order": self.order.as_dict(),
        }


def _positive_finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def check_rate(cfg: RobotConfig, rate_hz: float | None = None, bitrate: int | None = None,
               shared_rpdo: bool | None = None, budget: float | None = None,
               tpdo_layout: TpdoLayout | str | None = None) -> BusLoadReport:
    """Bus load of ``cfg`` at ``rate_hz`` (Hz) and ``bitrate`` (bit/s) against ``budget`` (fraction).

    Each argument left ``None`` is taken from ``cfg.bus``.  Raises
    :class:`UserError` for a rate that is not a positive number, a bitrate that
    is not a whole number in (0, 1 Mbit/s], or a budget outside (0, 1].
    """
    bus = cfg.bus
    rate = bus.rate_hz if rate_hz is None else rate_hz
    rate_bps: Any = bus.bitrate if bitrate is None else bitrate
    shared = bus.shared_rpdo if shared_rpdo is None else bool(shared_rpdo)
    layout = bus.tpdo_layout if tpdo_layout is None else TpdoLayout(tpdo_layout)
    if layout not in ("compact", "classic"):
        raise UserError(f"TPDO layout {layout!r}: must be 'compact' or 'classic'")
    frac = bus.bus_load_budget if budget is None else budget
    if not _positive_finite(rate):
        raise UserError(f"rate {rate!r} Hz: must be a positive, finite number of Hz")
    if isinstance(rate_bps, float) and rate_bps.is_integer():
        rate_bps = int(rate_bps)
    if isinstance(rate_bps, bool) or not isinstance(rate_bps, int) or not 0 < rate_bps <= MAX_BITRATE:
        raise UserError(f"bitrate {rate_bps!r} bit/s: must be a whole number > 0 and <= {MAX_BITRATE} "
                        "(classical CAN)")
    if not (isinstance(frac, (int, float)) and not isinstance(frac, bool) and math.isfinite(frac)
            and 0 < frac <= 1):
        raise UserError(f"budget {frac!r}: must be a fraction of the bitrate in (0, 1], e.g. 0.7 for 70 %")
    rate = float(rate)
    frac = float(frac)

    setup = master_setup(dataclasses.replace(cfg, bus=dataclasses.replace(bus, shared_rpdo=shared,
                                                                          tpdo_layout=layout)))
    frames = tuple(_load(f) for f in cycle_frames(setup))
    events = tuple(_load(f) for f in event_frames(setup))
    beats = tuple(_load(f) for f in heartbeat_frames(setup))
    status = tuple(_load(f) for f in status_frames(setup))
    worst = sum(f.bits_worst for f in frames)
    nominal = sum(f.bits_nominal for f in frames)
    period = 1.0 / rate
    spacing = {id(f): f.frame.period_s or period for f in (*beats, *status)}   # no inhibit time: every cycle
    bg_worst = sum(f.bits_worst / spacing[id(f)] for f in (*beats, *status))
    bg_nominal = sum(f.bits_nominal / f.frame.nominal_period_s for f in (*beats, *status)
                     if f.frame.nominal_period_s)

    period = 1.0 / rate
    tpdo_bits = sum(f.bits_worst for f in frames if f.group in ("sync", "tpdo"))
    rpdo_bits = sum(f.bits_worst for f in frames if f.group == "rpdo")
    # a producer with period P can put ceil(T / P) heartbeats into a window of length T
    burst_bits = sum(f.bits_worst * math.ceil(period / spacing[id(f)] - 1e-9) for f in (*beats, *status))
    compute = period - (tpdo_bits + rpdo_bits) / rate_bps
    order = CycleOrder(period_s=period, sync_tpdo_s=tpdo_bits / rate_bps, rpdo_s=rpdo_bits / rate_bps,
                       compute_s=compute, heartbeat_burst_s=burst_bits / rate_bps,
                       compute_with_heartbeats_s=compute - burst_bits / rate_bps,
                       sync_window_s=bus.sync_window_us * 1e-6)
    return BusLoadReport(config=cfg.source, bitrate=rate_bps, rate_hz=rate, budget=frac, shared_rpdo=shared,
                         frames=frames, events=events, heartbeats=beats, bits_per_cycle_worst=worst,
                         bits_per_cycle_nominal=nominal, background_bits_per_s_worst=bg_worst,
                         background_bits_per_s_nominal=bg_nominal, order=order, tpdo_layout=layout,
                         status=status)


def format_bitrate(bitrate: float) -> str:
    """``1000000`` -> ``"1 Mbit/s"``, ``250000`` -> ``"250 kbit/s"``."""
    if bitrate >= 1e6 and bitrate % 1e5 == 0:
        return f"{bitrate / 1e6:g} Mbit/s"
    if bitrate >= 1e3 and bitrate % 100 == 0:
        return f"{bitrate / 1e3:g} kbit/s"
    return f"{bitrate:g} bit/s"


def percent(fraction: float, other: float | None = None) -> str:
    """A fraction as a whole percentage, with one decimal where that would hide a difference from ``other``."""
    if other is not None and round(fraction * 100) == round(other * 100) and fraction != other:
        return f"{fraction * 100:.1f} %"
    return f"{fraction * 100:.0f} %"


#: how a command without ``--shared-rpdo`` selects the shared RPDO layout
SHARED_RPDO_IN_CONFIG = "shared_rpdo = true in the config's [bus]"


def over_budget_message(report: BusLoadReport, *, shared_rpdo_hint: str | None = "--shared-rpdo",
                        force_hint: str | None = "--force") -> str:
    """One line saying by how much a rate is over its budget and what to change.

    ``shared_rpdo_hint`` / ``force_hint``: how the calling command selects the shared
    RPDO layout / runs over budget anyway (``None``: it cannot, and it is not suggested).
    """
    max_hz = math.floor(report.max_rate_hz_at_budget)
    cure = []
    if not report.shared_rpdo and shared_rpdo_hint:
        cure.append(shared_rpdo_hint)
    if report.bitrate < MAX_BITRATE:
        cure.append("a higher bitrate")
    cure.append("a lower rate")
    if force_hint:
        cure.append(force_hint)
    head = (f"{report.rate_hz:g} Hz needs {percent(report.load_worst, report.budget)} of "
            f"{format_bitrate(report.bitrate)} (worst case), over the {percent(report.budget)} budget")
    limit = f"max {max_hz} Hz" if max_hz > 0 else "no rate fits (the heartbeats alone exceed it)"
    use = cure[0] if len(cure) == 1 else f"{', '.join(cure[:-1])}, or {cure[-1]}"
    return f"{head}; {limit}; use {use}"


def require_fits(report: BusLoadReport, force: bool, *, shared_rpdo_hint: str | None = "--shared-rpdo",
                 force_hint: str | None = "--force") -> str | None:
    """Refuse a rate over the budget.

    Returns ``None`` when the report fits; when it does not, raises
    :class:`UserError` with :func:`over_budget_message`, unless ``force``, in
    which case that message is returned for the caller to print as a warning.
    """
    if report.fits:
        return None
    msg = over_budget_message(report, shared_rpdo_hint=shared_rpdo_hint, force_hint=force_hint)
    if not force:
        raise UserError(msg)
    return msg
