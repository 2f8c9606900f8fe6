"""Storage and interchange formats (SPEC §6).

The image set is the one on-disk format of slice sets and BTFs: a Zarr v3
group holding ``images`` (N, H, W, 3) and ``directions`` (N, 4) in degrees.

>>> import numpy as np, tempfile, os
>>> from btfscan.io import write_imageset, open_imageset
>>> d = tempfile.mkdtemp()
>>> dirs = np.array([[30.0, 0.0, 30.0, 180.0], [65.0, 90.0, 30.0, 0.0]])
>>> imgs = np.ones((2, 4, 5, 3), np.float32)
>>> path = write_imageset(os.path.join(d, "tiny.zarr"), imgs, dirs, kind="custom-test", sampling="custom")
Traceback (most recent call last):
...
btfscan._errors.BtfscanError: kind must be one of 'btf', 'slices', got 'custom-test'
>>> path = write_imageset(os.path.join(d, "tiny.zarr"), imgs, dirs, kind="btf", sampling="custom")
>>> ds = open_imageset(path)
>>> ds.shape, ds.image(1).dtype.name
((2, 4, 5, 3), 'float32')
"""

from btfscan.io._store import (
    FORMAT_NAME,
    FORMAT_VERSION,
    ImageSet,
    ImageSetWriter,
    create_imageset,
    open_imageset,
    write_imageset,
    write_region,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ImageSet",
    "ImageSetWriter",
    "create_imageset",
    "open_imageset",
    "write_imageset",
    "write_region",
]

# Capture folder and UTIA BRDF (engineer "simulator"; docs/capture-format.md)
from btfscan.io._capture import (  # noqa: E402
    Board,
    Calibration,
    Camera,
    Capture,
    Chart,
    ChartData,
    Gantry,
    Rig,
    SliceEntry,
    default_rig,
    load_capture,
    load_chart,
    load_rig,
    load_truth,
    recording_order,
    save_rig,
)
from btfscan.io._utia_brdf import UtiaBrdf, black_reference_brdf, read_utia_brdf, write_utia_brdf  # noqa: E402

__all__ += [
    "Board", "Calibration", "Camera", "Capture", "Chart", "ChartData", "Gantry", "Rig", "SliceEntry",
    "default_rig", "load_capture", "load_chart", "load_rig", "load_truth", "recording_order", "save_rig",
    "UtiaBrdf", "black_reference_brdf", "read_utia_brdf", "write_utia_brdf",
]
from btfscan.io._utia_btf import export_utia, import_utia, scan_utia, utia_names  # noqa: E402

__all__ += ["export_utia", "import_utia", "scan_utia", "utia_names"]
