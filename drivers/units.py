"""Conversions between SI quantities and device units: the only place that knows them.

Joint side (SI): rad, rad/s, N*m at the joint (after the gearbox).
Device side: motor encoder increments, increments/s, per-mille of the motor's
rated torque (object 0x6076, mN*m), and the strain gauge's signed ADC counts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


def _clip(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else hi if v > hi else v


@dataclass(frozen=True)
class JointScaling:
    """Scaling of one drive: joint SI units <-> device units.

    ``gear_ratio`` motor turns per joint turn; ``encoder_increments`` per motor
    turn; ``rated_torque`` of the motor in N*m (0x6076 holds it in mN*m).
    """

    gear_ratio: float
    encoder_increments: int
    rated_torque: float
    max_torque_permille: int = 1000
    velocity_divisor: int = 1

    @cached_property                   # read on every conversion: computed once (the dataclass is frozen)
    def rad_per_increment(self) -> float:
        """Joint angle of one encoder increment (rad)."""
        return 2.0 * math.pi / (self.encoder_increments * self.gear_ratio)

    @cached_property
    def rad_s_per_velocity_unit(self) -> float:
        """Joint speed of one unit of the velocity actual value 0x606C (rad/s): the factor the cyclic decoding and
        a CAN database of the bus apply."""
        return self.velocity_divisor * self.rad_per_increment

    @cached_property
    def nm_per_permille(self) -> float:
        """Joint torque of one per-mille of rated motor torque (N*m)."""
        return self.rated_torque * self.gear_ratio / 1000.0

    @property
    def max_torque(self) -> float:
        """The torque limit 0x6072 as joint torque (N*m)."""
        return self.max_torque_permille * self.nm_per_permille

    @property
    def rated_torque_mnm(self) -> int:
        """Object 0x6076: rated motor torque in mN*m."""
        return int(round(self.rated_torque * 1000.0))

    def position_to_si(self, increments: int) -> float:
        return increments * self.rad_per_increment

    def position_to_device(self, rad: float) -> int:
        return _clip(int(round(rad / self.rad_per_increment)), INT32_MIN, INT32_MAX)

    def velocity_to_si(self, value: int) -> float:
        return value * self.velocity_divisor * self.rad_per_increment

    def velocity_to_device(self, rad_s: float) -> int:
        return _clip(int(round(rad_s / self.rad_per_increment / self.velocity_divisor)), INT32_MIN, INT32_MAX)

    def torque_to_si(self, permille: int) -> float:
        return permille * self.nm_per_permille

    def torque_to_device(self, nm: float) -> int:
        """Joint torque -> per-mille, rounded and clipped to +-max torque (never outside int16)."""
        if not math.isfinite(nm):
            raise ValueError(f"torque {nm!r} N*m is not finite")
        lim = min(self.max_torque_permille, INT16_MAX)
        return _clip(int(round(nm / self.nm_per_permille)), -lim, lim)


@dataclass(frozen=True)
class GaugeScaling:
    """Strain gauge chain: surface strain <-> signed ADC counts.

    ``strain_per_count``: surface strain of one ADC count (gauge factor, bridge,
    amplifier and ADC together), or of one unit of whatever the node sends (mV/V, microstrain, a CiA 404
    process value); ``adc_bits``: signed ADC resolution.  ``full_scale``: the value (in the node's units) at
    which the node saturates, in place of the ADC's range (0: never; None: the ADC's range).
    """

    strain_per_count: float
    adc_bits: int = 16
    full_scale: float | None = None

    @property
    def count_min(self) -> int:
        return -(1 << (self.adc_bits - 1))

    @property
    def count_max(self) -> int:
        return (1 << (self.adc_bits - 1)) - 1

    def strain_to_si(self, counts: int) -> float:
        return counts * self.strain_per_count

    def strain_to_device(self, strain: float) -> int:
        """Strain -> ADC counts, rounded and saturated at the ADC's range."""
        return _clip(int(round(strain / self.strain_per_count)), self.count_min, self.count_max)

    def is_saturated(self, counts: float) -> bool:
        fs = self.full_scale
        if fs is not None:
            return fs > 0 and abs(counts) >= fs
        return counts <= self.count_min or counts >= self.count_max
