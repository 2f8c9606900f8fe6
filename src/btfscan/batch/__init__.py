"""Many captures at once on a Dask cluster (``btfscan batch``): each capture processed (paper
§IV-B, IV-C; docs/processing.md) and reconstructed (paper §III; docs/reconstruction.md) into its
own folder, resumable, with the same results as the single commands.

:func:`run_batch` (one :class:`BatchResult` per capture), :func:`capture_fingerprint`.
"""

from btfscan.batch._batch import BTF, RECORD, SLICES, BatchResult, capture_fingerprint, run_batch

__all__ = ["BTF", "RECORD", "SLICES", "BatchResult", "capture_fingerprint", "run_batch"]
