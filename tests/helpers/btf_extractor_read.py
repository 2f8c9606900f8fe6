"""Read UBO2014 files with the PyPI reader btf-extractor, for tests/test_ubo2014.py.

Runs in the separate environment ``.venv-ubo`` (``make ubo-venv``: btf-extractor needs numpy<2),
never in btfscan's own: ``python btf_extractor_read.py JOBS.json``. Each job names a ``.btf`` file,
an ``.npy`` of (N, 4) directions (θi, φi, θv, φv in degrees) and the texels (row, column) to read;
the values at those texels for every direction, as RGB, go to the job's ``out`` ``.npy`` (N, T, 3),
and the reader's image shape and direction count to ``out`` + ``.json``.
"""

import json
import sys


def main() -> int:
    import numpy as np
    from btf_extractor import Ubo2014

    with open(sys.argv[1]) as fh:
        jobs = json.load(fh)
    for job in jobs:
        btf = Ubo2014(job["path"])
        dirs = np.load(job["directions"])
        rows = np.array([t[0] for t in job["texels"]])
        cols = np.array([t[1] for t in job["texels"]])
        out = np.empty((len(dirs), len(rows), 3), np.float32)
        for n, d in enumerate(dirs):
            # the reader keys its images by angles rounded to 0.1 degree
            img = btf.angles_to_image(*(round(float(a), 1) for a in d))
            out[n] = img[rows, cols, ::-1]  # the reader gives B, G, R
        np.save(job["out"], out)
        with open(job["out"] + ".json", "w") as fh:
            json.dump({"img_shape": list(btf.img_shape), "n_directions": len(btf.angles_set)}, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
