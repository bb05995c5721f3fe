"""The EDS files: readable by canopen, CiA 306 structure, defaults = the harness's default PDO layouts."""
from __future__ import annotations

import configparser

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes
from canopen_master import DRIVE_EDS, GAUGE_EDS

from drivers import objects as o

DRIVE_OBJECTS = [0x1000, 0x1001, 0x1005, 0x1006, 0x1007, 0x1016, 0x1017, 0x1018, 0x1400, 0x1401, 0x1600, 0x1601,
                 0x1800, 0x1801, 0x1A00, 0x1A01, 0x603F, 0x6007, 0x6040, 0x6041, 0x605A, 0x6060, 0x6061, 0x6064,
                 0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x6502]
GAUGE_OBJECTS = [0x1000, 0x1001, 0x1017, 0x1018, 0x1800, 0x1A00, 0x6401]


def _words(od, index):
    m = od[index]
    return [m[k].default for k in range(1, m[0].default + 1)]


#: the standard's values, written here (not taken from drivers.objects): CiA 402 objects and their data types
#: (CiA 402-2: 0x6040 controlword UNSIGNED16, 0x6041 statusword UNSIGNED16, 0x6064 position actual value
#: INTEGER32, 0x606C velocity actual value INTEGER32, 0x6071 target torque INTEGER16, 0x6077 torque actual
#: value INTEGER16); CiA 401: 0x6401 analogue input 16-bit INTEGER16
STANDARD_TYPES = {0x6040: datatypes.UNSIGNED16, 0x6041: datatypes.UNSIGNED16, 0x6064: datatypes.INTEGER32,
                  0x606C: datatypes.INTEGER32, 0x6071: datatypes.INTEGER16, 0x6077: datatypes.INTEGER16}
#: CiA 301 device type 0x1000: profile number in bits 0-15, additional information above (CiA 402: 0x02 servo
#: drive; CiA 401: bit 2 analogue inputs)
DRIVE_DEVICE_TYPE = 402 | 0x02 << 16
GAUGE_DEVICE_TYPE = 401 | 0x04 << 16


def standard_layout(node_id: int) -> dict:
    """The default PDOs of a drive, by the standard's rules: COB-IDs of the CiA 301 predefined connection set
    (RPDO1 0x200 + node ID, RPDO2 0x300 + ID, TPDO1 0x180 + ID, TPDO2 0x280 + ID), synchronous (transmission
    type 1) cyclic objects, each mapping word index << 16 | subindex << 8 | bits of the object's data type."""
    return {
        0x1400: (0x200 + node_id, 1, [0x6040_00_10, 0x6071_00_10]),          # controlword, target torque
        0x1800: (0x180 + node_id, 1, [0x6041_00_10, 0x6064_00_20, 0x6077_00_10]),   # statusword, position, torque
        0x1801: (0x280 + node_id, 1, [0x606C_00_20]),                        # velocity
    }


@pytest.mark.parametrize("node_id", [1, 3, 42])
def test_drive_eds_defaults_are_the_default_layout(node_id):
    # against the standard's values written above (a wrong COB-ID rule, size or type in drivers.objects and the
    # EDS alike fails here), then against the harness's own tables (the two agree)
    od = canopen.import_od(DRIVE_EDS, node_id)
    for index in DRIVE_OBJECTS:
        assert index in od, f"0x{index:04X} missing"
    assert od[0x1000].default == DRIVE_DEVICE_TYPE == o.DEVICE_TYPE_DRIVE
    assert od[0x1005].default == 0x80                    # CiA 301: COB-ID SYNC 0x080
    assert od[0x6502].default >> 9 & 1 == 1              # CiA 402: bit 9 cyclic synchronous torque mode
    for comm, (cob_id, trans, words) in standard_layout(node_id).items():
        assert od[comm][1].default == cob_id and od[comm][2].default == trans, hex(comm)
        assert _words(od, comm + 0x200) == words, hex(comm)
    for index, data_type in STANDARD_TYPES.items():
        assert od[index].data_type == data_type, hex(index)
    for i, spec in enumerate(o.drive_rpdos(node_id)):
        assert od[0x1400 + i][1].default == spec.cob_id
        assert od[0x1400 + i][2].default == spec.transmission_type
        assert _words(od, 0x1600 + i) == [e.word for e in spec.entries]
    # RPDO2 exists for the shared layout, disabled by default (bit 31 of its COB-ID), on the predefined ID
    assert od[0x1401][1].default & (1 << 31) and od[0x1401][1].default & 0x7FF == 0x300 + node_id
    for i, spec in enumerate(o.drive_tpdos(node_id)):
        assert od[0x1800 + i][1].default == spec.cob_id
        assert od[0x1800 + i][2].default == spec.transmission_type
        assert _words(od, 0x1A00 + i) == [e.word for e in spec.entries]
    # mapping parameters are writable (configured by the master in PRE-OPERATIONAL)
    for index in (0x1600, 0x1601, 0x1A00, 0x1A01):
        assert all(od[index][k].writable for k in range(0, 9))
    # every object the default PDOs map is PDO-mappable, with the size the mapping says
    for spec in o.drive_rpdos(node_id) + o.drive_tpdos(node_id):
        for e in spec.entries:
            var = od[e.index]
            assert var.pdo_mappable and len(var) == e.bits
            assert (var.data_type in datatypes.SIGNED_TYPES) == e.signed


def test_drive_eds_dummy_objects_for_the_shared_layout():
    od = canopen.import_od(DRIVE_EDS, 2)
    sizes = {0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}
    for index, bits in sizes.items():
        assert isinstance(od[index], ODVariable) and len(od[index]) == bits
    for e in o.drive_rpdos(2, shared=True)[0].entries:
        assert len(od[e.index]) == e.bits


def test_gauge_eds():
    od = canopen.import_od(GAUGE_EDS, 4)
    for index in GAUGE_OBJECTS:
        assert index in od
    assert od[0x1000].default == GAUGE_DEVICE_TYPE == o.DEVICE_TYPE_GAUGE
    spec = o.gauge_tpdos(4)[0]
    assert od[0x1800][1].default == spec.cob_id == 0x184
    assert _words(od, 0x1A00) == [e.word for e in spec.entries] == [0x64010110]
    assert isinstance(od[0x6401], ODArray)
    assert od[0x6401][1].data_type == datatypes.INTEGER16 and od[0x6401][1].pdo_mappable


@pytest.mark.parametrize("path", [DRIVE_EDS, GAUGE_EDS])
def test_cia306_sections(path):
    """Object lists agree with the object sections; records declare their sub-objects."""
    cp = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    cp.optionxform = str
    cp.read(path)
    for sec in ("FileInfo", "DeviceInfo", "MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        assert cp.has_section(sec)
    listed = []
    for sec in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        n = int(cp.get(sec, "SupportedObjects"))
        listed += [int(cp.get(sec, str(k)), 0) for k in range(1, n + 1)]
    sections = sorted(int(s, 16) for s in cp.sections() if len(s) == 4 and all(c in "0123456789ABCDEF" for c in s))
    assert sorted(listed) == sections
    assert sorted(int(cp.get("MandatoryObjects", str(k)), 0) for k in (1, 2, 3)) == [0x1000, 0x1001, 0x1018]
    od = canopen.import_od(path, 5)
    for index in sections:
        obj = od[index]
        if isinstance(obj, (ODRecord, ODArray)):
            assert int(cp.get(f"{index:04X}", "SubNumber")) == len(obj)
    assert od.device_information.vendor_number == od[0x1018][1].default
