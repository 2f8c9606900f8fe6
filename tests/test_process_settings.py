"""Processing settings check themselves; every stage keys its cache the same way."""

from __future__ import annotations

import dataclasses
import os

import pytest

from btfscan import BtfscanError
from btfscan.process import ProcessSettings
from btfscan.process import StageCache, file_fingerprint, stage_key


@pytest.mark.parametrize(
    "change, words",
    [
        ({"dtype": "float64"}, "dtype"),
        ({"black_degree": 3}, "black_degree"),
        ({"flatten_degree": 5}, "flatten_degree"),
        ({"window": -1}, "window"),
        ({"scan_reduce": 0}, "scan_reduce"),
        ({"plane_fit_size": 2.5}, "plane_fit_size"),
        ({"step_deg": 0.0}, "step_deg"),
        ({"plane_height_range_mm": (1.0, 0.5)}, "plane_height_range_mm"),
        ({"warp_interpolation": "nearest"}, "warp_interpolation"),
        ({"grid_average_deg": -0.1}, "grid_average_deg"),
    ],
)
def test_settings_refuse_bad_values(change, words):
    with pytest.raises(BtfscanError, match=words):
        ProcessSettings(**change)
    with pytest.raises(BtfscanError, match=words):  # replace() checks too
        dataclasses.replace(ProcessSettings(), **change)


def test_default_settings_and_subsets():
    s = ProcessSettings()
    d = s.to_dict()
    assert d["plane_height_range_mm"] == [0.0, 1.0]
    assert set(s.subset(("plane_",))) == {k for k in d if k.startswith("plane_")}
    assert ProcessSettings(window=0).window == 0 and ProcessSettings(window=None).window is None


def test_stage_key_depends_on_exactly_its_inputs(tmp_path):
    f = tmp_path / "a.bin"
    f.write_bytes(b"1234")
    k = stage_key("scan", files={"video": f}, reduce=4)
    # the same as the cache's key of the equivalent dict (files entered by their fingerprint)
    assert k == StageCache.key("scan", {"video": file_fingerprint(f), "reduce": 4})
    assert k.startswith("scan-")
    assert stage_key("scan", files={"video": f}, reduce=2) != k
    assert stage_key("select", files={"video": f}, reduce=4) != k
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a touched input file is a new input
    assert stage_key("scan", files={"video": f}, reduce=4) != k
    lists = stage_key("calibrate", files={"files": [f, f]}, square=5.0)
    assert lists == StageCache.key("calibrate", {"files": [file_fingerprint(f)] * 2, "square": 5.0})
    s = ProcessSettings()
    a = stage_key("plane", settings=s.subset(("plane_",)), select=["x"])
    assert a == stage_key("plane", settings=dataclasses.replace(s, black_degree=0).subset(("plane_",)), select=["x"])
    assert a != stage_key("plane", settings=dataclasses.replace(s, plane_pca_k=3).subset(("plane_",)), select=["x"])
