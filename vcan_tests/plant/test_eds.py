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


@pytest.mark.parametrize("node_id", [1, 3, 42])
def test_drive_eds_defaults_are_the_default_layout(node_id):
    od = canopen.import_od(DRIVE_EDS, node_id)
    for index in DRIVE_OBJECTS:
        assert index in od, f"0x{index:04X} missing"
    assert od[0x1000].default == 0x00020192 == o.DEVICE_TYPE_DRIVE
    assert od[0x1005].default == 0x80
    assert od[0x6502].default >> 9 & 1 == 1
    for i, spec in enumerate(o.drive_rpdos(node_id)):
        assert od[0x1400 + i][1].default == spec.cob_id
        assert od[0x1400 + i][2].default == spec.transmission_type
        assert _words(od, 0x1600 + i) == [e.word for e in spec.entries]
    # RPDO2 exists for the shared layout, disabled by default
    assert od[0x1401][1].default & (1 << 31)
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
    assert od[0x1000].default == 0x00040191 == o.DEVICE_TYPE_GAUGE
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
