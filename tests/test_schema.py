"""The declarative TOML schema: field types, ranges and choices checked, errors naming file and field."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from btfscan import BtfscanError
from btfscan.io import default_rig, rig_from_dict, rig_to_dict
from btfscan.io import read_dataclass, setting, to_toml


@dataclass(frozen=True)
class _Lamp:
    name: str
    power_w: float = setting(5.0, lo=0, hi=100, lo_open=True)
    count: int = setting(1, lo=1, hi=4)
    on: bool = True
    size_mm: tuple[float, float] = setting((1.0, 2.0), lo=0, hi=10)
    colour: str = setting("white", choices=("white", "amber"))

    def _validate(self, fail):
        if self.count > 2 and not self.on:
            fail("count", "at most 2 for a lamp that is off", self.count)


@dataclass(frozen=True)
class _Room:
    lamp: _Lamp = field(default_factory=lambda: _Lamp("main"))
    spares: tuple[_Lamp, ...] = ()
    title: str = ""


def _read(d):
    return read_dataclass(_Room, d, source="room.toml")


def test_reads_types_defaults_and_nested_tables():
    r = _read({"lamp": {"name": "a", "power_w": 7, "size_mm": [3, 4]}, "spares": [{"name": "b", "count": 2}]})
    assert r.lamp == _Lamp("a", 7.0, 1, True, (3.0, 4.0), "white")
    assert isinstance(r.lamp.power_w, float) and isinstance(r.lamp.size_mm[0], float)
    assert r.spares == (_Lamp("b", count=2),) and r.title == ""
    assert to_toml(r)["spares"] == [{"name": "b", "power_w": 5.0, "count": 2, "on": True, "size_mm": [1.0, 2.0],
                                     "colour": "white"}]
    assert _read(to_toml(r)) == r  # round trip


@pytest.mark.parametrize(
    "d, message",
    [
        ({"lamp": {"name": "a", "power_w": 0}}, "room.toml: field 'lamp.power_w': expected a number in (0, 100], got 0"),
        ({"lamp": {"name": "a", "power_w": math.inf}}, "field 'lamp.power_w': expected a number in (0, 100], got inf"),
        ({"lamp": {"name": "a", "power_w": True}}, "field 'lamp.power_w': expected a number in (0, 100], got True"),
        ({"lamp": {"name": "a", "count": 1.5}}, "field 'lamp.count': expected an integer in [1, 4], got 1.5"),
        ({"lamp": {"name": "a", "on": 1}}, "field 'lamp.on': expected true or false, got 1"),
        ({"lamp": {"name": "a", "size_mm": [1]}}, "field 'lamp.size_mm': expected a list of 2 numbers in [0, 10], got [1]"),
        ({"lamp": {"name": "a", "colour": "red"}}, "field 'lamp.colour': expected one of 'white', 'amber', got 'red'"),
        ({"lamp": {"power_w": 3}}, "room.toml: field 'lamp.name': expected a string, missing"),
        ({"lamp": {"name": ""}}, "field 'lamp.name': expected a string, got ''"),
        ({"lamp": {"name": "a", "watts": 3}}, "field 'lamp.watts': unknown field (expected one of colour, count, name,"),
        ({"lamp": [1]}, "room.toml: lamp: expected a table, got list"),
        ({"spares": [{"name": "b"}, {"name": "c", "count": 9}]}, "field 'spares[1].count': expected an integer in [1, 4]"),
        ({"spares": []}, "field 'spares': expected a non-empty array of [[spares]] tables, got []"),
        ({"lamp": {"name": "a", "count": 3, "on": False}}, "field 'lamp.count': expected at most 2 for a lamp that is off, got 3"),
    ],
)
def test_errors_name_the_file_and_the_field(d, message):
    d = {"lamp": {"name": "m"}, "spares": [{"name": "s"}], **d}
    with pytest.raises(BtfscanError) as exc:
        _read(d)
    assert message in str(exc.value)


def test_rig_schema_wording():
    d = rig_to_dict(default_rig())
    d["camera"]["codec"] = "vp9"
    with pytest.raises(BtfscanError) as exc:
        rig_from_dict(d, source="rig.toml")
    assert str(exc.value) == "rig.toml: field 'camera.codec': expected one of 'mjpeg', 'h264', 'hevc', got 'vp9'"
    d = rig_to_dict(default_rig())
    d["slices"][4]["camera_elevation_deg"] = 50.0
    with pytest.raises(BtfscanError, match=r"field 'slices\[4\]\.camera_elevation_deg': expected one of "
                                           r"gantry\.camera_elevations_deg \[30\.0, 65\.0\], got 50\.0"):
        rig_from_dict(d)
    d = rig_to_dict(default_rig())
    d["slices"][5]["name"] = d["slices"][0]["name"]
    with pytest.raises(BtfscanError, match=r"'slices\[5\]\.name': expected a name not used by another slice"):
        rig_from_dict(d)
    assert rig_from_dict(rig_to_dict(default_rig())) == default_rig()


def test_unknown_field_type_is_a_programming_error():
    @dataclass(frozen=True)
    class Odd:
        x: complex = 1j

    with pytest.raises(TypeError, match="cannot read"):
        read_dataclass(Odd, {}, source="odd.toml")
