"""Storage and interchange formats (``docs/conventions.md``, ``docs/formats.md``).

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
    cast_images,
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
    "cast_images",
    "create_imageset",
    "open_imageset",
    "write_imageset",
    "write_region",
]

# Capture folder and UTIA BRDF (docs/capture-format.md)
from btfscan.io._rig import (  # noqa: E402
    Board,
    Calibration,
    Camera,
    Chart,
    Gantry,
    LightCalibration,
    Rig,
    SliceEntry,
    default_rig,
    load_rig,
    recording_order,
    rig_from_dict,
    rig_to_dict,
    save_rig,
)
from btfscan.io._capture import (  # noqa: E402
    Capture,
    ChartData,
    default_chart_path,
    load_capture,
    load_chart,
)
from btfscan.io._truth import TRUTH_FRAME_COLUMNS, load_truth, write_truth_frames  # noqa: E402
from btfscan.io._utia_brdf import N_BYTES as UTIA_BRDF_BYTES  # noqa: E402
from btfscan.io._utia_brdf import SHAPE as UTIA_BRDF_SHAPE  # noqa: E402
from btfscan.io._utia_brdf import UtiaBrdf, black_reference_brdf, read_utia_brdf, write_utia_brdf  # noqa: E402

__all__ += [
    "Board", "Calibration", "Camera", "Capture", "Chart", "ChartData", "Gantry", "LightCalibration", "Rig", "SliceEntry",
    "TRUTH_FRAME_COLUMNS", "default_chart_path", "default_rig", "load_capture", "load_chart", "load_rig",
    "load_truth", "recording_order", "rig_from_dict", "rig_to_dict", "save_rig", "write_truth_frames",
    "UTIA_BRDF_BYTES", "UTIA_BRDF_SHAPE", "UtiaBrdf", "black_reference_brdf", "read_utia_brdf", "write_utia_brdf",
]
from btfscan.io._utia_btf import export_utia, import_utia, scan_utia, utia_names  # noqa: E402
from btfscan.io._outputs import (  # noqa: E402
    OUTPUT_KINDS,
    PARTIAL_SUFFIX,
    check_output,
    commit_output,
    is_btfscan_output,
    partial_path,
    prepare_output,
)

__all__ += ["export_utia", "import_utia", "scan_utia", "utia_names"]
__all__ += ["OUTPUT_KINDS", "PARTIAL_SUFFIX", "check_output", "commit_output", "is_btfscan_output",
            "partial_path", "prepare_output"]
from btfscan.io._markdown import read_markdown_block, write_markdown_block  # noqa: E402
from btfscan.io._schema import read_dataclass, setting, to_toml  # noqa: E402

__all__ += ["read_dataclass", "setting", "to_toml"]

__all__ += ["read_markdown_block", "write_markdown_block"]
from btfscan.io._factorised import (  # noqa: E402
    DEFAULT_COMPONENTS,
    OPPONENT,
    BtfFactors,
    FactorisedImageSet,
    compress_btf,
    factorise_btf,
    write_factorised,
)

__all__ += ["DEFAULT_COMPONENTS", "OPPONENT", "BtfFactors", "FactorisedImageSet", "compress_btf", "factorise_btf",
            "write_factorised"]
from btfscan.io._utia_btf import png_with_srgb_chunk  # noqa: E402

__all__ += ["png_with_srgb_chunk"]
from btfscan.io._ubo2014 import Ubo2014Btf, export_ubo2014, import_ubo2014, read_ubo2014, write_ubo2014  # noqa: E402

__all__ += ["Ubo2014Btf", "export_ubo2014", "import_ubo2014", "read_ubo2014", "write_ubo2014"]
