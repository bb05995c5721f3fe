"""A run directory opens in other tools: ``bus.dbc`` (cantools), ``cycles.mf4`` (asammdf), ``run.mcap`` (mcap).

Each file is read back with its own tool's reader and compared with independent references: the frames of
``can.log`` as python-can's ``LogReader`` reads them, and ``cycles.csv`` as ``csv`` reads it.

* the DBC: ``cantools decode bus.dbc`` (the command line, on the run's can.log) gives every PDO signal of every
  loop cycle; each equals the cycles.csv value of that cycle to a thousandth of the drivers' quantum (the
  position, speed, torque actual and strain measured, the statusword), the commanded torque to half its
  quantum (the RPDO carries it rounded), and the torque the plant applied in the next cycle exactly;
* the MDF: every cycles.csv column is a channel with its unit (docs/run-files.md's table) and the same array,
  on can.log's time base; the frames are an MDF bus-logging group that asammdf decodes with the DBC;
* the MCAP: per topic one message per cycle, on /can one per frame, in time order, the values and log times
  of cycles.csv.

Runs: the default robot (compact TPDOs, the shared RPDO) and ``fivebar_classic`` (statusword, position, torque
actual every SYNC; one RPDO per drive), lockstep, as ``fivebar-hil run`` makes them.
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import can
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "run-files.md"
TOPICS = ("/joints", "/tip", "/torques", "/timing", "/drives")


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fivebar_hil.cli", *args], capture_output=True, text=True,
                          env=_env(), cwd=ROOT, timeout=timeout)


@pytest.fixture(scope="module", params=["fivebar", "fivebar_classic"])
def run(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param) / "run"
    r = run_cli("run", "--config", request.param, "--duration", "1.2", "--log-dir", str(d), "--json", "--no-plots")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    with open(d / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    frames = list(can.LogReader(str(d / "can.log")))
    return d, summary, rows, frames, json.loads((d / "run.json").read_text())


def _f(text: str) -> float:
    return float(text) if text != "" else math.nan


def test_the_run_names_its_files(run):
    d, summary, *_ = run
    for role, name in (("dbc", "bus.dbc"), ("mf4", "cycles.mf4"), ("mcap", "run.mcap")):
        assert summary["files"][role] == str(d / name) and (d / name).is_file()
    assert json.loads((d / "summary.json").read_text())["files"] == summary["files"]
    assert not list(d.glob("*.part*"))


# ---------------------------------------------------------------------------------------------- the DBC
_FRAME = re.compile(r"^\((\d+\.\d+)\) \S+ ([0-9A-F]+)#")
_SIGNAL = re.compile(r"^\s+(\w+): (\S+)")


def _cantools_decode(d: Path) -> list[tuple[float, int, dict[str, str]]]:
    """``cantools decode bus.dbc < can.log``: per frame its timestamp, id and decoded signals (text)."""
    with open(d / "can.log") as f:
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(d / "bus.dbc")], stdin=f,
                           capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out: list[tuple[float, int, dict[str, str]]] = []
    for line in r.stdout.splitlines():
        m = _FRAME.match(line)
        if m:
            out.append((float(m.group(1)), int(m.group(2), 16), {}))
            continue
        m = _SIGNAL.match(line)
        if m and out:
            out[-1][2][m.group(1)] = m.group(2).rstrip(",")
    return out


def _by_cycle(decoded, loop_start_sync: int, n_cycles: int) -> dict[int, list[tuple[int, dict[str, str]]]]:
    """The decoded frames of each loop cycle: those after its SYNC (number loop_start_sync + k + 1) and before
    the next one; key -1: the frames before the loop."""
    cycles: dict[int, list] = defaultdict(list)
    syncs = 0
    for _, cob, sigs in decoded:
        if cob == 0x080:
            syncs += 1
            continue
        k = max(-1, syncs - loop_start_sync - 1)
        if k < n_cycles:
            cycles[k].append((cob, sigs))
    return cycles


def _quanta(record: dict) -> dict[str, float]:
    """The drivers' quantum of each quantity (from the run's own description, drivers/units.py)."""
    from fivebar_hil.config import config_from_dict
    from fivebar_hil.devices import gauge_scaling, joint_scaling

    cfg = config_from_dict(record["config"], "run.json")
    out = {"strain": gauge_scaling(cfg.gauge).strain_per_count}
    for j, dp in enumerate(cfg.drives[:cfg.n_joints], start=1):
        s = joint_scaling(dp)
        out |= {f"q{j}": s.rad_per_increment, f"qd{j}": s.velocity_divisor * s.rad_per_increment,
                f"tau{j}_actual": s.nm_per_permille, f"tau{j}": s.nm_per_permille}
    return out


def test_cantools_decodes_every_pdo_frame_to_the_values_of_cycles_csv(run):
    d, summary, rows, frames, record = run
    decoded = _cantools_decode(d)
    assert len(decoded) == len(frames)                        # every frame of can.log, named by the DBC
    nodes = {dr["node_id"]: j for j, dr in enumerate(record["layout"]["drives"], start=1)}
    gauge = record["layout"]["gauge"]["node_id"]
    pdo_ids = {p["cob_id"] for dr in record["layout"]["drives"] for p in dr["tpdos"] + dr["rpdos"]} | \
        {p["cob_id"] for p in record["layout"]["gauge"]["tpdos"]}
    cycles = _by_cycle(decoded, record["loop_start_sync"], len(rows))
    assert sorted(cycles) == list(range(-1, len(rows)))
    quantum = _quanta(record)
    column_of = {"position_actual": "q{j}", "velocity_actual": "qd{j}", "torque_actual": "tau{j}_actual"}
    compared: dict[str, int] = defaultdict(int)
    last_sw: dict[int, float] = {}
    for _, sigs in cycles[-1]:                 # the statuswords of the start-up
        for name, text in sigs.items():
            node, _, what = name.partition("_")
            if what == "statusword":
                last_sw[nodes[int(node.removeprefix("node"))]] = float(text)
    for k, row in enumerate(rows):
        seen_sw: dict[int, list[float]] = defaultdict(lambda: [])
        for j in nodes.values():
            if j in last_sw:
                seen_sw[j].append(last_sw[j])
        # each PDO's first frame after the cycle's SYNC (after the last cycle the safe stop sends its own RPDOs
        # before the next SYNC)
        first: dict[int, dict[str, str]] = {}
        for cob, sigs in cycles[k]:
            if cob in pdo_ids and cob not in first:
                first[cob] = sigs
        pdo = list(first.items())
        assert pdo, f"cycle {k}: no PDO"
        for cob, sigs in pdo:
            assert sigs, f"cycle {k}: PDO 0x{cob:03X} decoded without signals"
            for name, text in sigs.items():
                node, _, what = name.partition("_")
                n = int(node.removeprefix("node"))
                value = float(text)
                if n == gauge:
                    col = "strain"
                elif what == "statusword":
                    last_sw[nodes[n]] = value
                    seen_sw[nodes[n]].append(value)
                    continue
                elif what == "controlword":
                    continue
                elif what == "target_torque":
                    j = nodes[n]
                    tau = _f(row[f"tau{j}"])
                    assert abs(value - tau) <= quantum[f"tau{j}"] / 2 + 1e-12, (k, name, value, tau)
                    if k + 1 < len(rows) and row.get(f"tau{j}_plant") is not None:
                        nxt = _f(rows[k + 1][f"tau{j}_plant"])      # the plant applies it from the next SYNC
                        if not math.isnan(nxt):
                            assert value == pytest.approx(nxt, rel=1e-8, abs=1e-12), (k, name)
                    compared["target_torque"] += 1
                    continue
                else:
                    col = column_of[what].format(j=nodes[n])
                csv_value = _f(row[col])
                if not math.isnan(csv_value):          # a held cycle's stale values are not logged
                    assert abs(value - csv_value) <= quantum[col] / 1000, (k, name, value, csv_value)
                    compared[what] += 1
        for j in nodes.values():            # the cycle's statusword: the last one received up to its feedback
            sw = _f(row[f"statusword{j}"])
            if not math.isnan(sw):
                assert sw in seen_sw[j], (k, j, sw, seen_sw[j])
                compared["statusword"] += 1
    n = len(rows)
    assert compared["position_actual"] >= 3 * (n - summary["held_cycles"])
    assert compared["velocity_actual"] >= 3 * (n - summary["held_cycles"])
    assert compared["strain"] >= n - summary["held_cycles"]
    assert compared["target_torque"] == 3 * n
    assert compared["statusword"] >= 3 * (n - 10)
    if record["config"]["bus"]["tpdo_layout"] == "classic":
        assert compared["torque_actual"] >= 3 * (n - summary["held_cycles"])


def test_the_dbc_describes_sync_heartbeats_emcy_and_nmt(run):
    import cantools

    d, _, _, frames, record = run
    db = cantools.database.load_file(str(d / "bus.dbc"))
    names = {m.frame_id: m.name for m in db.messages}
    assert names[0x000] == "NMT" and names[0x080] == "SYNC" and names[0x77F] == "master_heartbeat"
    for n in (1, 2, 3, 4):
        assert names[0x080 + n] == f"node{n}_emcy" and names[0x700 + n] == f"node{n}_heartbeat"
        assert names[0x600 + n] == f"node{n}_sdo_request" and names[0x580 + n] == f"node{n}_sdo_response"
    # the start-up's NMT commands and the boot-up / operational heartbeats decode to their names
    nmt = [db.decode_message(m.arbitration_id, m.data, decode_choices=True) for m in frames
           if m.arbitration_id == 0x000]
    assert {"command": "RESET_NODE", "node": 1} in [{"command": str(x["nmt_command"]), "node": x["nmt_node_id"]}
                                                     for x in nmt]
    states = {str(db.decode_message(m.arbitration_id, m.data)["node1_nmt_state"]) for m in frames
              if m.arbitration_id == 0x701}
    assert {"BOOTUP", "OPERATIONAL"} <= states
    units = {s.name: s.unit for m in db.messages for s in m.signals}
    assert units["node1_position_actual"] == "rad" and units["node4_strain"] == "m/m"
    assert units["node2_velocity_actual"] == "rad/s"
    torque = [s for s in units if s.endswith("_target_torque")]
    assert len(torque) == 3 and all(units[s] == "N*m" for s in torque)


# ---------------------------------------------------------------------------------------------- the MDF
def _doc_units() -> dict[str, str]:
    """cycles.csv's units as docs/run-files.md's table gives them (per-joint columns with {j})."""
    out = {}
    table = DOC.read_text().split("## `cycles.csv`", 1)[1]
    for line in table.splitlines():
        m = re.match(r"^\| `([^`]+)` \| ([^|]+) \|", line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def test_cycles_mf4_holds_every_column_with_its_unit_on_the_time_base_of_can_log(run):
    import datetime

    from asammdf import MDF

    d, _, rows, frames, _ = run
    units = _doc_units()
    mdf = MDF(str(d / "cycles.mf4"))
    try:
        start = mdf.header.start_time.timestamp()
        assert start == pytest.approx(frames[0].timestamp, abs=1e-6)
        assert mdf.header.start_time.tzinfo is not None and mdf.header.start_time.utcoffset() == datetime.timedelta(0)
        epoch = np.array([_f(r["t_epoch"]) for r in rows])
        for col in rows[0]:
            sig = mdf.get(col, group=0)
            want = np.array([_f(r[col]) for r in rows])
            np.testing.assert_array_equal(sig.samples, want, err_msg=col)
            np.testing.assert_allclose(sig.timestamps + start, epoch, rtol=0, atol=2e-6, err_msg=col)
            key = re.sub(r"^([a-z_]*?)(\d)", lambda m: m.group(1) + "{j}", col)
            doc_unit = units.get(col, units.get(key))
            assert doc_unit is not None, col
            expected = {"-": "", "0/1": "", "1 (m/m)": "m/m", "s since 1970-01-01 UTC": "s"}.get(doc_unit, doc_unit)
            assert sig.unit == expected, (col, sig.unit, doc_unit)
            assert sig.comment, col
    finally:
        mdf.close()


def test_cycles_mf4_holds_the_frames_as_bus_logging_that_the_dbc_decodes(run):
    from asammdf import MDF

    d, _, rows, frames, _ = run
    mdf = MDF(str(d / "cycles.mf4"))
    try:
        start = mdf.header.start_time.timestamp()
        data = [m for m in frames if not m.is_remote_frame and not m.is_error_frame]
        ids = mdf.get("CAN_DataFrame.ID").samples
        assert ids.tolist() == [m.arbitration_id for m in data]
        t = mdf.get("CAN_DataFrame.ID").timestamps + start
        np.testing.assert_allclose(t, [m.timestamp for m in data], rtol=0, atol=2e-6)
        lengths = mdf.get("CAN_DataFrame.DataLength").samples
        assert lengths.tolist() == [len(m.data) for m in data]
        decoded = mdf.extract_bus_logging({"CAN": [(str(d / "bus.dbc"), 0)]})
        q1 = decoded.get("node1_position_actual")
        assert q1.unit == "rad"
        csv_q1 = np.array([_f(r["q1"]) for r in rows])
        csv_q1 = csv_q1[np.isfinite(csv_q1)]
        # every angle of cycles.csv is one the frames carried (to a thousandth of an increment)
        near = np.abs(np.asarray(q1.samples)[None, :] - csv_q1[:, None]).min(axis=1)
        assert near.max() < 4e-8, near.max()
    finally:
        mdf.close()


# ---------------------------------------------------------------------------------------------- the MCAP
def test_run_mcap_has_a_message_per_cycle_on_each_topic_and_every_frame(run):
    from mcap.reader import make_reader

    d, _, rows, frames, _ = run
    with open(d / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}
        assert counts == {**{t: len(rows) for t in TOPICS}, "/can": len(frames)}
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert schemas["/joints"].name == "fivebar_hil.Joints"
        joints, last = [], 0
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            assert msg.log_time >= last                   # written in time order
            last = msg.log_time
            if channel.topic == "/joints":
                joints.append((msg.log_time, json.loads(msg.data)))
        names = {a.name for a in reader.iter_attachments()}
        assert {"run.json", "bus.dbc"} <= names
    assert len(joints) == len(rows)
    for (ns, m), r in zip(joints, rows):
        assert ns == round(float(r["t_epoch"]) * 1e9)
        assert m["cycle"] == int(r["cycle"])
        for j in range(3):
            want = _f(r[f"q{j + 1}"])
            assert (m["q"][j] is None) if math.isnan(want) else m["q"][j] == want


def test_export_writes_the_files_of_a_run_that_did_not(tmp_path):
    d = tmp_path / "run"
    r = run_cli("run", "--duration", "0.3", "--log-dir", str(d), "--json", "--no-plots", "--no-extra-files")
    assert r.returncode == 0, r.stderr[-2000:]
    files = json.loads(r.stdout.strip().splitlines()[-1])["files"]
    assert not {"dbc", "mf4", "mcap"} & set(files)
    assert not any((d / n).exists() for n in ("bus.dbc", "cycles.mf4", "run.mcap"))
    r = run_cli("export", str(d), "--formats", "mcap,dbc", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["files"] == {"dbc": str(d / "bus.dbc"), "mcap": str(d / "run.mcap")}
    assert not (d / "cycles.mf4").exists()
