"""The drivers' parameters from a robot description: the one place that maps the TOML onto ``drivers/``.

``drivers/`` knows nothing of :class:`~fivebar_hil.config.RobotConfig`; it takes
its own small dataclasses (:class:`~drivers.units.JointScaling`,
:class:`~drivers.cia402.DriveSetup`, :class:`~drivers.gauge.GaugeSetup`,
:class:`~drivers.master.MasterSetup`).  This module builds them from a
configuration: scaling from ``[[drives]]`` and ``[gauge]``, the cycle and the
heartbeats from ``[bus]``, and per drive the EDS, the expected identity, the
mapping mode (``write`` or ``verify``) and the PDO numbers and COB-IDs.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from drivers.units import GaugeScaling, JointScaling
from fivebar_hil.config import ConfigError, DriveParams, GaugeParams, RobotConfig

if TYPE_CHECKING:          # imported where used: the scaling alone does not need the CANopen stack (canopen)
    from drivers.cia402 import DriveSetup
    from drivers.gauge import GaugeSetup
    from drivers.master import MasterSetup


def joint_scaling(d: DriveParams) -> JointScaling:
    """SI <-> device units of one drive (gear ratio, encoder increments per motor turn, rated torque)."""
    return JointScaling(d.gear_ratio, d.encoder_increments, d.rated_torque, d.max_torque_permille,
                        d.velocity_increments_per_s)


def gauge_scaling(g: GaugeParams) -> GaugeScaling:
    """Strain <-> ADC counts of the gauge node's bridge chain (what the simulated gauge produces)."""
    return GaugeScaling(g.strain_per_count, g.adc_bits)


def gauge_value_scaling(g: GaugeParams) -> GaugeScaling:
    """Strain per unit of the value the gauge node sends (``unit``, ``scale``) and its saturation: the ADC's range
    for counts, ``full_scale`` otherwise."""
    return GaugeScaling(g.strain_per_unit, g.adc_bits, None if g.unit == "counts" else g.full_scale)


def cycle_period_us(cfg: RobotConfig) -> int:
    """0x1006: the SYNC period in us."""
    return int(round(1e6 / cfg.bus.rate_hz))


def _renumbered(cfg: RobotConfig, joint: int, kind: str, specs: tuple, numbers: Sequence[int],
                cob_ids: Sequence[int]) -> tuple:
    """The harness's PDOs of ``kind`` moved to the configured PDO numbers and COB-IDs (empty: as they are)."""
    where = f"{cfg.source}: [drives #{joint + 1}]"
    for key, values in ((f"{kind}_numbers", numbers), (f"{kind}_cob_ids", cob_ids)):
        if values and len(values) != len(specs):
            raise ConfigError(f"{where} {key} = {list(values)}: the layout has {len(specs)} {kind.upper()}"
                              f"{'s' if len(specs) != 1 else ''} ({', '.join(s.name for s in specs)}); give "
                              f"{len(specs)} value{'s' if len(specs) != 1 else ''}")
    out = []
    for k, s in enumerate(specs):
        name = f"{kind}{numbers[k]}" if numbers else s.name
        cob = cob_ids[k] if cob_ids else s.cob_id
        out.append(dataclasses.replace(s, name=name, cob_id=cob))
    return tuple(out)


def drive_setup(cfg: RobotConfig, joint: int, **overrides: Any) -> DriveSetup:
    """The set-up of the drive of joint ``joint`` (0-based); ``overrides``: fields of :class:`DriveSetup`."""
    from drivers.cia402 import DriveSetup
    from drivers.device import DRIVE_EDS

    d = cfg.drives[joint]
    b = cfg.bus
    base = DriveSetup(node_id=d.node_id, scaling=joint_scaling(d), cycle_period_us=cycle_period_us(cfg),
                      sync_window_us=b.sync_window_us, heartbeat_ms=b.heartbeat_ms, master_node_id=b.master_node_id,
                      master_heartbeat_timeout_ms=b.heartbeat_consumer_ms, shared_rpdo=b.shared_rpdo,
                      tpdo_layout=b.tpdo_layout, statusword_inhibit_us=b.statusword_inhibit_us,
                      statusword_event_ms=b.statusword_event_ms, slot=joint, n_drives=cfg.n_joints,
                      expected_vendor=d.vendor_id or None, expected_product=d.product_code or None,
                      eds=d.eds or DRIVE_EDS, mapping=d.mapping)
    setup = dataclasses.replace(base, **overrides) if overrides else base
    if d.tpdo_numbers or d.tpdo_cob_ids or d.rpdo_numbers or d.rpdo_cob_ids:
        tp, rp = setup.default_layout()
        setup = dataclasses.replace(
            setup, tpdos=_renumbered(cfg, joint, "tpdo", tp, d.tpdo_numbers, d.tpdo_cob_ids),
            rpdos=_renumbered(cfg, joint, "rpdo", rp, d.rpdo_numbers, d.rpdo_cob_ids))
    return setup


def gauge_setup(cfg: RobotConfig, **overrides: Any) -> GaugeSetup:
    """The set-up of the strain-gauge node; ``overrides``: fields of :class:`GaugeSetup`."""
    from drivers.device import GAUGE_EDS
    from drivers.gauge import GaugeSetup

    b = cfg.bus
    g = cfg.gauge
    base = GaugeSetup(node_id=g.node_id, scaling=gauge_value_scaling(g), profile=g.profile, value=g.value,
                      value_type=g.value_type, mapping=g.mapping,
                      cycle_period_us=cycle_period_us(cfg), heartbeat_ms=b.heartbeat_ms,
                      master_node_id=b.master_node_id, master_heartbeat_timeout_ms=b.heartbeat_consumer_ms,
                      expected_vendor=cfg.gauge.vendor_id or None, expected_product=cfg.gauge.product_code or None,
                      eds=cfg.gauge.eds or GAUGE_EDS)
    return dataclasses.replace(base, **overrides) if overrides else base


def master_setup(cfg: RobotConfig, *, drive_overrides: Sequence[Mapping[str, Any]] | None = None,
                 gauge_overrides: Mapping[str, Any] | None = None, with_gauge: bool = True) -> MasterSetup:
    """Everything the master runs for robot ``cfg``.

    ``drive_overrides[j]`` / ``gauge_overrides``: fields of :class:`DriveSetup` /
    :class:`GaugeSetup` to change (e.g. ``eds``, ``expected_vendor``); ``with_gauge=False``: no gauge node.
    """
    from drivers.master import MasterSetup

    n = cfg.n_joints
    ovr = list(drive_overrides) if drive_overrides is not None else [{}] * n
    if len(ovr) != n:
        raise ValueError(f"drive_overrides has {len(ovr)} entries for {n} drives")
    drives = tuple(drive_setup(cfg, j, **ovr[j]) for j in range(n))
    gauge = gauge_setup(cfg, **(gauge_overrides or {})) if with_gauge else None
    b = cfg.bus
    return MasterSetup(drives, gauge, b.period, b.master_node_id, b.heartbeat_ms, b.heartbeat_consumer_ms)
