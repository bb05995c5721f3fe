"""Sensor and actuator models of the simulated devices: SI quantities in, device units out.

Every conversion goes through :mod:`drivers.units`; what is modelled here is what a
real device adds on top of the scaling:

* :class:`Encoder`: the motor encoder's quantisation.  Position actual 0x6064 is the
  joint angle in whole increments (absolute encoder, joint zero = count zero);
  velocity actual 0x606C the joint velocity quantised to the drive's velocity unit
  (increments/s divided by ``velocity_increments_per_s``), taken from the true
  velocity (not a difference of counts).
* :class:`TorqueStage`: the current loop's view of the target torque 0x6071: whole
  per-mille of the rated torque, saturated at +/- max torque 0x6072 (and int16).
* :class:`StrainGauge`: gauge + bridge + amplifier + ADC: the surface strain plus
  Gaussian noise of std ``noise_std`` (strain) from a seeded
  ``numpy.random.Generator``, rounded to ADC counts and saturated at the ADC range
  (:class:`drivers.units.GaugeScaling`).  One noise sample is drawn per conversion, so
  a seeded run repeats bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.units import INT16_MAX, GaugeScaling, JointScaling

__all__ = ["Encoder", "TorqueStage", "StrainGauge"]


@dataclass(frozen=True)
class Encoder:
    """Position and velocity feedback of one drive."""

    scaling: JointScaling

    def position(self, q: float) -> int:
        """Joint angle ``q`` (rad) -> position actual (increments)."""
        return self.scaling.position_to_device(q)

    def velocity(self, qd: float) -> int:
        """Joint velocity ``qd`` (rad/s) -> velocity actual (device velocity units)."""
        return self.scaling.velocity_to_device(qd)


@dataclass(frozen=True)
class TorqueStage:
    """Torque command of one drive in per-mille of its rated torque."""

    scaling: JointScaling

    @staticmethod
    def command(target_permille: int, limit_permille: int) -> tuple[int, bool]:
        """(applied torque in per-mille, saturated?) for a target and the limit 0x6072 (per-mille)."""
        lim = min(int(limit_permille), INT16_MAX)
        t = int(target_permille)
        applied = -lim if t < -lim else lim if t > lim else t
        return applied, applied != t

    def to_si(self, permille: int) -> float:
        """Per-mille -> joint torque (N*m)."""
        return self.scaling.torque_to_si(permille)


class StrainGauge:
    """The strain-gauge chain of the gauge node (see module docstring)."""

    def __init__(self, scaling: GaugeScaling, noise_std: float, rng: np.random.Generator) -> None:
        if not noise_std >= 0:
            raise ValueError(f"noise std must be >= 0 (strain), got {noise_std!r}")
        self.scaling = scaling
        self.noise_std = float(noise_std)
        self.rng = rng

    def sample(self, strain: float) -> int:
        """One conversion: true surface strain (-) -> signed ADC counts (noisy, saturated)."""
        noisy = strain + self.noise_std * float(self.rng.standard_normal())
        return self.scaling.strain_to_device(noisy)

    def saturated(self, counts: int) -> bool:
        return self.scaling.is_saturated(counts)
