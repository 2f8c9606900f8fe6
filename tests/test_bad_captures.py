"""Bad captures end to end: ``process_capture`` on copies of the session's processed capture with
one thing spoilt stops with an error that names the slice and its video (docs/errors.md), never a
silent wrong result.

Each copy links the original files (a symbolic link per file, so the stage cache, keyed by the
resolved files, still holds the good slices' scans and selections: only what was spoilt is
processed again) and starts from a copy of the original run's stage cache.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from btfscan import BtfscanError
from tests.helpers.captures import linked_capture

pytestmark = pytest.mark.xdist_group("processed-capture")

SLICE = "diagonal_30_65"  # the slice spoilt in each case


def _settings():
    from btfscan.process import ProcessSettings

    return ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48)  # as the session's processed capture


def _variant(processed_capture, tmp: Path) -> tuple[Path, Path]:
    """(capture folder, output) of a copy of the processed capture: every file a link to the
    original, the output's stage cache a copy of the original run's."""
    cap0, out0 = processed_capture
    cap = linked_capture(cap0, tmp / "cap")
    out = tmp / "s.zarr"
    work0, work = Path(str(out0) + ".work"), Path(str(out) + ".work")
    work.mkdir()
    for entry in sorted(work0.iterdir()) if work0.is_dir() else []:  # the stages before the plane
        if entry.name.split("-")[0] in ("calibrate", "lights", "scan", "select"):
            (shutil.copytree if entry.is_dir() else shutil.copy2)(entry, work / entry.name)
    return cap, out


def _own_copy(link: Path) -> Path:
    """Replace a link of the copy by a copy of the file it points to (edits stay in the copy)."""
    target = link.resolve()
    link.unlink()
    shutil.copyfile(target, link)
    return link


def _reencode(src: Path, dst: Path, *, fps: float | None = None,
              edit: Callable[[int, np.ndarray], np.ndarray] | None = None) -> Path:
    """``dst``: the M-JPEG video ``src`` decoded, each RGB frame passed through ``edit(k, frame)``,
    encoded again (at ``fps`` if given)."""
    import av

    with av.open(str(src)) as c:
        st = c.streams.video[0]
        rate = st.average_rate
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(st)]
    if dst.is_symlink() or dst.exists():
        dst.unlink()  # never write through the link into the original capture
    with av.open(str(dst), "w", format="avi") as out:
        s = out.add_stream("mjpeg", rate=int(round(fps)) if fps else rate)
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "yuvj420p"
        for k, img in enumerate(frames):
            img = img if edit is None else np.clip(edit(k, img), 0, 255).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return dst


def _process(cap: Path, out: Path):
    from btfscan.process import process_capture

    return process_capture(cap, out, settings=_settings(), progress=False, workers=1)


def test_overexposed_slice_is_named(processed_capture, tmp_path):
    """A slice recorded overexposed throughout (×8): no frame is usable; the error names the slice,
    its video and the frames (not a slice set of clipped images)."""
    cap, out = _variant(processed_capture, tmp_path)
    _reencode(cap / "videos" / f"{SLICE}.avi", cap / "videos" / f"{SLICE}.avi",
              edit=lambda k, img: img.astype(np.float32) * 8.0)
    with pytest.raises(BtfscanError, match=rf"slice {SLICE} \({SLICE}\.avi\): no usable frame for azimuth .*"
                                           r"too dark .* or saturated"):
        _process(cap, out)
    assert not out.exists()


def test_slice_whose_border_is_lost_is_named(processed_capture, tmp_path):
    """A slice whose board is out of the picture (all but the frame's centre black): the sample's
    border is not found; the error names the slice, its video and the frame."""
    cap, out = _variant(processed_capture, tmp_path)

    def hide_border(k, img):
        h, w = img.shape[:2]
        keep = np.zeros_like(img)
        keep[h // 3: 2 * h // 3, w // 3: 2 * w // 3] = img[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
        return keep

    _reencode(cap / "videos" / f"{SLICE}.avi", cap / "videos" / f"{SLICE}.avi", edit=hide_border)
    with pytest.raises(BtfscanError, match=rf"slice {SLICE} \({SLICE}\.avi\)( frame \d+)?: the (white )?border "
                                           r"(could not be|was) found"):
        _process(cap, out)
    assert not out.exists()


def test_slice_recorded_at_another_frame_rate_is_named(processed_capture, tmp_path):
    """One slice at 10 fps where the rig file and the other slices say 15: refused (a frame's
    azimuth follows from the rate, paper §IV-B), naming the video."""
    cap, out = _variant(processed_capture, tmp_path)
    _reencode(cap / "videos" / f"{SLICE}.avi", cap / "videos" / f"{SLICE}.avi", fps=10)
    with pytest.raises(BtfscanError, match=rf"{SLICE}\.avi: slice {SLICE}: video runs at 10 fps, rig\.toml camera\.fps says 15"):
        _process(cap, out)


def test_rig_file_whose_slices_do_not_match_the_videos_is_named(processed_capture, tmp_path):
    """A rig file that names one slice's video for another (a slice listed twice, one missing),
    and a video that no slice names: each refused naming the file or field."""
    cap, out = _variant(processed_capture, tmp_path)
    rig = _own_copy(cap / "rig.toml")
    text = rig.read_text()
    _own_copy(cap / "videos" / f"{SLICE}.avi")
    rig.write_text(text.replace(f'"videos/{SLICE}.avi"', '"videos/axial_30_30.avi"', 1))
    with pytest.raises(BtfscanError, match=rf"{SLICE}\.avi: video not listed in rig\.toml \[\[slices\]\]"):
        _process(cap, out)
    rig.write_text(text)
    shutil.copyfile(cap / "videos" / f"{SLICE}.avi", cap / "videos" / "spare.avi")
    with pytest.raises(BtfscanError, match=r"spare\.avi: video not listed in rig\.toml \[\[slices\]\]"):
        _process(cap, out)
