"""``fivebar-hil check``: a read-only pre-flight against the embedded plant's devices and against fake drives of
another make (vcan_tests/drivers/vendor_drive.eds), driven by a TOML file alone; what it sends on the bus."""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import can
import canopen
import pytest

from fivebar_hil.analysis.busload import check_rate
from fivebar_hil.cli import main
from fivebar_hil.config import ConfigError, load_config
from fivebar_hil.devices import master_setup
from fivebar_hil.plant.simulator import PlantSimulator
from vcan_tests.emulation import consumer_ms, timeout_s

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}

VENDOR_EDS = Path(__file__).with_name("vendor_drive.eds")
PLANT_EDS = Path(__file__).resolve().parents[2] / "drivers" / "eds"


def check(capsys, *args):
    rc = main(["check", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def sdo_requests_are_uploads_only(frames, nodes):
    """Every frame the check sent: SDO client requests of the upload kind (CiA 301 ccs 2 or 3), nothing else."""
    sent = [m for m in frames if not (0x580 < m.arbitration_id <= 0x5FF or 0x700 < m.arbitration_id <= 0x77F
                                      or 0x80 < m.arbitration_id <= 0xFF)]
    assert sent, "the check sent nothing"
    for m in sent:
        assert 0x600 < m.arbitration_id <= 0x67F and m.arbitration_id - 0x600 in nodes, hex(m.arbitration_id)
        ccs = m.data[0] >> 5
        assert ccs in (2, 3), f"SDO request 0x{m.data[0]:02X} on 0x{m.arbitration_id:03X} is not an upload"
    return sent


def power_on(rig, nodes):
    """The fake devices ``nodes`` as after power-up: boot-up, then their heartbeats (an NMT reset node each, sent
    before the check)."""
    for n in nodes:
        rig.network.send_message(0x000, bytes([0x81, n]))
    for n in nodes:
        assert rig.sniffer.wait(0x700 + n, 2), f"node {n} sent no heartbeat after its boot-up"
    rig.sniffer.clear()


@pytest.fixture
def plant(rig):
    """The embedded plant's simulator on the rig's bus, in this process (its four devices: drives 1-3, gauge 4)."""
    bus = can.Bus(interface=rig.interface, channel=rig.channel)
    sim = PlantSimulator(bus, load_config(None))
    sim.start()
    yield sim
    sim.stop()
    bus.shutdown()


def test_embedded_plant_matches_and_nothing_is_written(rig, plant, capsys):
    rig.sniffer.clear()
    rc, out, err = check(capsys, "-i", rig.interface, "-c", rig.channel, "--json")
    assert rc == 0, out + err
    res = json.loads(out)
    # the object, and (as every --json output) the files written: none
    assert set(res) == {"ok", "nodes", "busload", "files"} and res["ok"] is True and res["files"] == {}
    assert [(n["node"], n["role"], n["ok"], n["problems"]) for n in res["nodes"]] == [
        (1, "drive 1", True, []), (2, "drive 2", True, []), (3, "drive 3", True, []), (4, "gauge", True, [])]
    # identities as the plant's EDS files state them (read here with canopen, independently of the drivers)
    for n in res["nodes"]:
        eds = PLANT_EDS / ("fivebar_drive.eds" if n["role"] != "gauge" else "strain_gauge.eds")
        od = canopen.import_od(str(eds), node_id=n["node"])
        assert n["identity"]["vendor_id"] == f"0x{od[0x1018][1].default:08X}"
        assert n["identity"]["product_code"] == f"0x{od[0x1018][2].default:08X}"
        assert n["device_type"] == f"0x{od[0x1000].default:08X}"
        assert n["identity"]["serial"] == n["node"]          # the plant numbers its devices by node ID
    drive = res["nodes"][0]
    assert drive["cst_supported"] is True
    assert drive["rated_torque_mnm"] == {"found": 500, "expected": 500}          # 0.5 N*m in the config
    assert drive["heartbeat_ms"]["expected"] == 100 and drive["sync_window_us"]["expected"] == 1800
    assert all(n["nmt_state"] == "PRE-OPERATIONAL" for n in res["nodes"])   # from their heartbeats
    assert drive["mapping"]["mode"] == "write"
    tp = drive["mapping"]["expected"]["tpdo"]                                      # the compact layout
    assert tp[0] == "tpdo1: COB-ID 0x181, type 255, inhibit 5000 us, event timer 100 ms, [6041:00/16]"
    assert drive["mapping"]["expected"]["tpdo"][1] == "tpdo2: COB-ID 0x281, type 1, [6064:00/32 606C:00/32]"
    # the bus load of the configured layout: the same report as `fivebar-hil busload --json`
    assert res["busload"] == json.loads(json.dumps(check_rate(load_config(None)).as_dict()))
    rig.sniffer.barrier()
    frames = rig.sniffer.frames()
    assert not [m for m in frames if m.arbitration_id in (0x000, 0x080) or 0x180 < m.arbitration_id < 0x580
                or m.arbitration_id == 0x77F], "NMT, SYNC, PDO or master heartbeat frames on the bus"
    sdo_requests_are_uploads_only(frames, {1, 2, 3, 4})
    assert plant.counters().syncs == 0
    assert all(d.nmt_state_name == "PRE-OPERATIONAL" for d in plant.drives)


def test_table_and_bitrate_over_budget(rig, plant, capsys):
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel)
    assert rc == 0 and "verdict: everything matches" in out and out.count(" ok\n") == 4
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "-b", "250000", "--json")
    res = json.loads(out)
    assert rc == 1 and res["ok"] is False and all(n["ok"] for n in res["nodes"])
    assert res["busload"]["bitrate"] == 250000 and res["busload"]["fits"] is False


def vendor_toml(tmp_path, **drive) -> Path:
    # the start-up's wait for each power transition as the emulated VM needs it (the test's devices answer late),
    # and there the drives' heartbeat consumer time outlasts a stall of the emulator (a run may start the master's
    # heartbeat in another process than the drives')
    consumer = consumer_ms()
    lines = ['base = "single_link"', "[bus]", f"transition_timeout_ms = {round(timeout_s(0.5) * 1000)}",
             *([f"heartbeat_consumer_ms = {consumer}"] if consumer else []),
             "[[drives]]", f'eds = "{VENDOR_EDS.name}"']
    lines += [f"{k} = {json.dumps(v) if isinstance(v, str) else v}" for k, v in drive.items()]
    (tmp_path / VENDOR_EDS.name).write_bytes(VENDOR_EDS.read_bytes())   # found next to the TOML file
    p = tmp_path / "vendor.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_vendor_drive_from_the_toml_alone_matches(rig, tmp_path, capsys):
    rig.drive(1, eds=VENDOR_EDS)
    rig.gauge(4)
    power_on(rig, (1, 4))
    toml = vendor_toml(tmp_path, vendor_id=0xACED, product_code=0x00A20200, mapping="write")
    rc, out, err = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", str(toml), "--json")
    res = json.loads(out)
    assert rc == 0, res
    d = res["nodes"][0]
    assert d["identity"] == {"vendor_id": "0x0000ACED", "product_code": "0x00A20200", "revision": "0x00020003",
                             "serial": 1234567}
    # its own default mapping differs from the harness's layout, which the start-up writes: a note, no problem
    assert any("tpdo1 (0x1800/0x1A00) is COB-ID 0x181, type 1, [6041:00/16 6061:00/8 6077:00/16]" in n
               for n in d["notes"])


def test_vendor_drive_of_another_identity_and_mapping(rig, tmp_path, capsys):
    rig.drive(1, eds=VENDOR_EDS)
    rig.gauge(4)
    power_on(rig, (1, 4))
    toml = vendor_toml(tmp_path, vendor_id=0xFB5, product_code=0x10402, mapping="verify")
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", str(toml), "--json")
    res = json.loads(out)
    assert rc == 1 and res["ok"] is False
    d, g = res["nodes"]
    assert g["ok"] is True
    # the drive's own mapping is what the start-up accepts (statusword, position, velocity every SYNC; controlword,
    # target torque and modes of operation in RPDO1): OK, as `run` has it; only the identity differs
    assert d["problems"] == [
        "node 1 (drive 1): vendor ID 0x1018:01: expected 0x00000FB5, found 0x0000ACED",
        "node 1 (drive 1): product code 0x1018:02: expected 0x00010402, found 0x00A20200",
    ]
    assert d["mapping"]["used"]["rpdo"] == ["rpdo1: COB-ID 0x201, type 1, [6040:00/16 6071:00/16 6060:00/8]"]
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", str(toml))
    assert rc == 1 and out.count("problem: node 1 (drive 1): ") == 2
    rig.sniffer.barrier()
    sdo_requests_are_uploads_only(rig.sniffer.frames(), {1, 4})
    assert not rig.sniffer.frames(0x000)


def test_drive_of_the_wrong_rated_torque_and_without_cst(rig, capsys):
    rig.drive(1, hardware={(0x6076, 0): 450, (0x6502, 0): 0x00000001})
    rig.gauge(4)
    power_on(rig, (1, 4))
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", "single_link", "--json")
    d = json.loads(out)["nodes"][0]
    assert rc == 1
    assert "node 1 (drive 1): supported drive modes 0x6502:00: expected bit 9 (cyclic synchronous torque) set, " \
           "found 0x00000001" in d["problems"]
    assert "node 1 (drive 1): motor rated torque 0x6076:00: expected 300 mN*m (rated_torque = 0.3), found 450 mN*m" \
           in d["problems"]


def test_silent_node_is_a_problem(rig, capsys):
    rig.drive(1, hardware={(0x6076, 0): 300})            # no gauge on the bus
    power_on(rig, (1,))
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", "single_link", "--json",
                       "--sdo-timeout", "0.1")
    d, g = json.loads(out)["nodes"]
    assert rc == 1 and d["ok"] and not g["ok"]
    assert g["problems"][0].startswith("node 4 (gauge): reading device type 0x1000:00: no valid SDO response within "
                                       "0.1 s")


@pytest.mark.parametrize("args,words", [
    ([], "no CAN interface given"),
    (["-i", "no-such-interface", "-c", "x"], "no-such-interface"),
    (["-i", "virtual", "-c", "x", "--config", "missing.toml"], "missing.toml"),
    (["-c", "vcan0"], "channel vcan0 given without an interface"),
    (["-i", "virtual", "-c", "x", "-b", "0"], "bitrate 0"),
])
def test_bad_input_or_no_bus_is_one_line_and_status_2(capsys, args, words):
    rc, out, err = check(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1, err
    assert lines[0].startswith("fivebar-hil check: error: ") and words in lines[0]


@pytest.mark.parametrize("key,value,words", [
    ("vendor_id", "-1", "vendor_id = -1: must be >= 0"),
    ("mapping", '"copy"', "mapping = 'copy': must be one of 'write', 'verify'"),
    ("tpdo_numbers", "[1, 1]", "tpdo_numbers = [1, 1]: must not repeat a value"),
    ("rpdo_cob_ids", "[0x900]", "rpdo_cob_ids = [2304]: 2304 is outside [1, 2047]"),
    ("eds", '"nowhere.eds"', "eds = 'nowhere.eds': file not found"),
])
def test_bad_drive_keys_are_one_line_config_errors(tmp_path, key, value, words):
    p = tmp_path / "bad.toml"
    p.write_text(f'base = "single_link"\n[[drives]]\n{key} = {value}\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}: [drives #1] ") and words in str(e.value) and "\n" not in str(e.value)


def test_pdo_numbers_and_cob_ids_from_the_toml(tmp_path):
    p = tmp_path / "moved.toml"
    p.write_text('base = "single_link"\n[[drives]]\ntpdo_numbers = [3, 4]\ntpdo_cob_ids = [0x191, 0x291]\n'
                 "rpdo_numbers = [2]\n")
    setup = master_setup(load_config(p)).drives[0]
    tp, rp = setup.layout()
    assert [(s.name, s.cob_id) for s in tp] == [("tpdo3", 0x191), ("tpdo4", 0x291)]
    assert [(s.name, s.cob_id) for s in rp] == [("rpdo2", 0x201)]
    p.write_text('base = "single_link"\n[[drives]]\ntpdo_numbers = [3]\n')
    with pytest.raises(ConfigError, match=r"\[drives #1\] tpdo_numbers = \[3\]: the layout has 2 TPDOs"):
        master_setup(load_config(p))


def test_vendor_drive_runs_from_the_toml_alone(rig, tmp_path, capsys):
    """`run` against the vendor drive on the bus, configured by the TOML file only (EDS, identity, verify).

    On a bus that reaches other processes (SocketCAN in the VM stage) the run is a process of its own, as a user's
    is: the fake devices keep this process's interpreter (under emulation, the real-time run beside them in one
    interpreter left the drive in READY TO SWITCH ON with controlword 0x0007 sent for 10 s)."""
    fake = rig.drive(1, eds=VENDOR_EDS)
    rig.gauge(4)
    toml = vendor_toml(tmp_path, vendor_id=0xACED, product_code=0x00A20200, mapping="verify")
    rig.sniffer.clear()
    args = ["run", "-i", rig.interface, "-c", rig.channel, "--config", str(toml), "--trajectory", "hold",
            # 50 Hz: a loaded machine keeps its 20 ms slots; feedback late in every cycle would still not stop it
            "--duration", "0.4", "--rate", "50", "--max-missing-cycles", "50", "--json", "--no-plots",
            "--no-extra-files", "--log-dir", str(tmp_path / "run")]
    if rig.interface == "virtual":          # python-can's in-process bus: the run in this process
        rc = main(args)
        out = capsys.readouterr()
        stdout, stderr = out.out, out.err
    else:
        r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", *args], capture_output=True, text=True,
                           timeout=timeout_s(120), cwd=ROOT, env=ENV)
        rc, stdout, stderr = r.returncode, r.stdout, r.stderr
    assert rc == 0, stderr[-3000:]
    s = json.loads(stdout.strip().splitlines()[-1])
    assert s["stopped_by"] == "completed" and s["cycles"] == 20
    rig.sniffer.barrier()
    # the vendor's own RPDO1 (controlword, target torque, modes of operation = 10) carried the commands
    rpdo = [bytes(m.data) for m in rig.sniffer.frames(0x201)]
    assert rpdo and all(len(b) == 5 and b[4] == 10 for b in rpdo)
    assert 0x000F in [struct.unpack_from("<H", b)[0] for b in rpdo]      # enable operation reached
    # no PDO mapping object was written (verify): SDO downloads to 0x1400-0x1BFF absent
    writes = [m for m in rig.sniffer.frames(0x601) if m.data[0] >> 5 == 1
              and 0x1400 <= struct.unpack_from("<H", m.data, 1)[0] <= 0x1BFF]
    assert writes == []
    assert fake.get(0x6060) == 10


def test_node_promising_heartbeats_but_silent_is_a_problem(rig, capsys):
    rig.drive(1, hardware={(0x6076, 0): 300, (0x1017, 0): 50})   # 0x1017 = 50 ms, but never reset: no heartbeat
    rig.gauge(4)
    power_on(rig, (4,))
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", "single_link", "--json")
    d, g = json.loads(out)["nodes"]
    assert rc == 1 and g["ok"] and d["nmt_state"] is None
    assert d["problems"] == ["node 1 (drive 1): heartbeat 0x701: expected every 50 ms (0x1017:00), found none within "
                             "0.2 s"]


def test_gauge_node_identity_from_the_toml(rig, tmp_path, capsys):
    rig.drive(1, hardware={(0x6076, 0): 300})
    rig.gauge(4)
    power_on(rig, (1, 4))
    p = tmp_path / "gauge.toml"
    p.write_text('base = "single_link"\n[gauge]\nvendor_id = 0x1234\nproduct_code = 0x00010401\n')
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", str(p), "--json")
    d, g = json.loads(out)["nodes"]
    assert rc == 1 and d["ok"]
    assert g["problems"] == ["node 4 (gauge): vendor ID 0x1018:01: expected 0x00001234, found 0x00000FB5"]


def _ratio_record(index: int, name: str, num: int, den: int) -> str:
    """An EDS record ``index`` of two UNSIGNED32 subindices (CiA 402 0x608F/0x6091 shape) holding num/den."""
    out = [f"[{index:04X}]", f"ParameterName={name}", "ObjectType=0x9", "SubNumber=3", "",
           f"[{index:04X}sub0]", "ParameterName=Highest sub-index supported", "ObjectType=0x7", "DataType=0x0005",
           "AccessType=const", "DefaultValue=0x02", "PDOMapping=0", ""]
    for sub, value in ((1, num), (2, den)):
        out += [f"[{index:04X}sub{sub}]", f"ParameterName={name} {sub}", "ObjectType=0x7", "DataType=0x0007",
                "AccessType=rw", f"DefaultValue={value}", "PDOMapping=0", ""]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("increments, ratio, problems", [
    ((16384, 1), (10, 1), []),
    ((32768, 2), (50, 5), []),                          # the same ratios as two other numbers
    ((4096, 1), (25, 2), ["node 1 (drive 1): position encoder resolution 0x608F: expected 16384 increments per "
                          "motor turn (encoder_increments), found 4096/1",
                          "node 1 (drive 1): gear ratio 0x6091: expected 10 motor turns per joint turn "
                          "(gear_ratio), found 25/2"]),
])
def test_encoder_resolution_and_gear_ratio_against_the_toml(rig, tmp_path, capsys, increments, ratio, problems):
    motor, shaft = ratio
    eds = tmp_path / "scaled_drive.eds"
    eds.write_text(VENDOR_EDS.read_text() + "\n" + _ratio_record(0x608F, "Position encoder resolution", *increments)
                   + _ratio_record(0x6091, "Gear ratio", motor, shaft))
    rig.drive(1, eds=eds)
    rig.gauge(4)
    power_on(rig, (1, 4))
    toml = tmp_path / "scaled.toml"
    toml.write_text('base = "single_link"\n[[drives]]\neds = "scaled_drive.eds"\nvendor_id = 0xACED\n'
                    'product_code = 0x00A20200\nmapping = "write"\n')
    rc, out, _ = check(capsys, "-i", rig.interface, "-c", rig.channel, "--config", str(toml), "--json")
    d = json.loads(out)["nodes"][0]
    assert d["problems"] == problems and rc == (1 if problems else 0), d
    assert d["scaling"]["encoder_found"] == increments[0] / increments[1]
    assert d["scaling"]["gear_ratio_found"] == motor / shaft
    assert not any("0x608F" in n or "0x6091" in n for n in d["notes"])
