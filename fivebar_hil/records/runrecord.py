"""``run.json`` in a run directory: what is needed to replay or analyse a run without its process.

Written by the session once the devices' start-up is done (so the PDO layout is the one
read back from the devices), and read by ``fivebar-hil replay`` and ``fivebar-hil identify``:

* ``config``: the controller's resolved robot description (every key, SI units, as
  :func:`config_to_dict` gives it: :func:`fivebar_hil.config.config_from_dict` rebuilds it);
* ``plant_config``: the embedded plant's description when it differs (``run --plant-config``),
  else ``null``;
* ``trajectory``, ``damping``, ``estimator``, ``rate_hz``, ``seed``, ``embedded``;
* ``loop_start_sync``: SYNCs sent before the loop's first cycle (the start-up's power
  sequence); cycle k of ``cycles.csv`` is SYNC number ``loop_start_sync + k + 1`` in ``can.log``;
* ``layout``: per drive (joint order) its ``node_id`` and the ``tpdos``/``rpdos`` the cyclic
  path uses, and the gauge's ``tpdos``: each PDO as ``{"name", "cob_id", "transmission_type",
  "entries": [[index, subindex, bits, signed], ...]}``.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from drivers.objects import MapEntry, PdoSpec
from fivebar_hil.config import RobotConfig, config_from_dict
from fivebar_hil.errors import UserError

RUN_FILE = "run.json"


def config_to_dict(cfg: RobotConfig) -> dict[str, Any]:
    """``cfg`` as the parsed-TOML dict :func:`~fivebar_hil.config.config_from_dict` takes (``source`` left out)."""
    d = _lists(dataclasses.asdict(cfg))
    d.pop("source", None)
    ctl = d.pop("controller", None)
    if ctl is not None:
        table = {**({"name": ctl["name"]} if ctl.get("name") else {}), **(ctl.get("params") or {})}
        if table:
            d["controller"] = table
    return d


def _lists(v: Any) -> Any:
    """Tuples as lists, recursively (TOML arrays)."""
    if isinstance(v, dict):
        return {k: _lists(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_lists(x) for x in v]
    return v


def config_from_record(data: dict[str, Any], where: str) -> RobotConfig:
    """The robot description stored by :func:`config_to_dict` (``where`` names it in errors)."""
    return config_from_dict(data, where)


def pdo_to_dict(spec: PdoSpec) -> dict[str, Any]:
    d = {"name": spec.name, "cob_id": spec.cob_id, "transmission_type": spec.transmission_type,
         "entries": [[e.index, e.subindex, e.bits, bool(e.signed)] for e in spec.entries]}
    if spec.inhibit_100us or spec.event_timer_ms:       # an event-driven TPDO's timing (100 us, ms)
        d["inhibit_100us"], d["event_timer_ms"] = spec.inhibit_100us, spec.event_timer_ms
    return d


def pdo_from_dict(d: dict[str, Any]) -> PdoSpec:
    return PdoSpec(str(d["name"]), int(d["cob_id"]), int(d["transmission_type"]),
                   tuple(MapEntry(int(i), int(s), int(b), bool(sg)) for i, s, b, sg in d["entries"]),
                   int(d.get("inhibit_100us", 0)), int(d.get("event_timer_ms", 0)))


def layout_of(master) -> dict[str, Any]:
    """The cyclic PDO layout of a started :class:`drivers.master.Master` (as read back from the devices)."""
    out: dict[str, Any] = {"drives": [{"node_id": d.node_id, "tpdos": [pdo_to_dict(p) for p in d.tpdos],
                                       "rpdos": [pdo_to_dict(p) for p in d.rpdos]} for d in master.drives]}
    g = master.gauge
    out["gauge"] = None if g is None else {"node_id": g.node_id, "tpdos": [pdo_to_dict(p) for p in g.tpdos]}
    return out


def default_layout(cfg: RobotConfig) -> dict[str, Any]:
    """The layout the harness configures for ``cfg`` (what :func:`layout_of` gives after a normal start-up)."""
    from fivebar_hil.devices import drive_setup, gauge_setup

    drives = []
    for j in range(cfg.n_joints):
        tp, rp = drive_setup(cfg, j).layout()
        drives.append({"node_id": cfg.drives[j].node_id, "tpdos": [pdo_to_dict(p) for p in tp],
                       "rpdos": [pdo_to_dict(p) for p in rp]})
    gs = gauge_setup(cfg)
    return {"drives": drives, "gauge": {"node_id": cfg.gauge.node_id, "tpdos": [pdo_to_dict(p) for p in gs.layout()]}}


def write_record(directory: Path, record: dict[str, Any]) -> Path:
    """Write ``run.json`` atomically (a temporary file renamed)."""
    path = Path(directory) / RUN_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(path)
    return path


def read_record(directory: Path) -> dict[str, Any] | None:
    """``run.json`` of a run directory, ``None`` when there is none; a broken one is a :class:`UserError`."""
    path = Path(directory) / RUN_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not readable as JSON: {e}") from None
    if not isinstance(data, dict) or "config" not in data:
        raise UserError(f"{path}: not a run record (no 'config')")
    return data
