"""The simulated strain-gauge node (CiA 401 analogue input): bridge counts in 0x6401:01.

At every SYNC the node converts the true surface strain at the gauge into signed ADC
counts (:class:`.sensors.StrainGauge`: noise, rounding, saturation) and, in
OPERATIONAL, sends them in TPDO1 (default: 0x6401:01 on every SYNC).
"""
from __future__ import annotations

import threading

import canopen
import numpy as np

from drivers.objects import Obj
from fivebar_hil.config import ConfigError, GaugeParams
from fivebar_hil.devices import gauge_scaling
from fivebar_hil.plant.node import SimulatedNode
from fivebar_hil.plant.sensors import StrainGauge

__all__ = ["SimulatedGauge", "COUNTS"]

#: the analogue input that carries the strain (index, subindex)
COUNTS = (Obj.ANALOG_INPUT_16, 1)
_INPUT_BITS = 16


class SimulatedGauge(SimulatedNode):
    """The gauge node ``params.node_id``; ``rng`` draws its noise (seeded by the simulator)."""

    EDS = "strain_gauge.eds"

    def __init__(self, params: GaugeParams, network: canopen.Network, lock: threading.RLock,
                 rng: np.random.Generator, *, heartbeat_ms: int, serial: int = 0) -> None:
        if params.adc_bits > _INPUT_BITS:
            raise ConfigError(f"[gauge] adc_bits = {params.adc_bits}: the simulated node's analogue input "
                              f"0x{Obj.ANALOG_INPUT_16:04X} holds {_INPUT_BITS} bits")
        self.params = params
        self.sensor = StrainGauge(gauge_scaling(params), params.noise_std, rng)
        commissioning: dict[tuple[int, int], int] = {(Obj.PRODUCER_HEARTBEAT, 0): int(heartbeat_ms),
                                                     (Obj.IDENTITY, 4): int(serial)}
        super().__init__(params.node_id, network, lock, commissioning)

    @property
    def counts(self) -> int:
        """The last conversion (ADC counts)."""
        return self.values[COUNTS]

    def sample(self, strain: float) -> None:
        """One conversion of the true surface strain (-) at the SYNC instant."""
        self.values[COUNTS] = self.sensor.sample(strain)

    def set_counts(self, counts: int) -> None:
        """The SYNC's conversion, made ahead of it (``sensor.sample`` of the strain it will see), as the sample."""
        self.values[COUNTS] = counts
