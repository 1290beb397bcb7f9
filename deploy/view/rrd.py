"""Reading a saved view back with Rerun's own reader (``rerun.chunk.RrdReader``; rerun-sdk 0.46
has no ``rerun.dataframe``): what the tests check, and where ``plcsafe view --screenshot``
finds a recording's start."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deploy.view.log import TIMELINE


def entity_stamps(path: str | Path) -> dict[str, np.ndarray]:
    """Entity path -> the sorted times (ns) of its rows on the ``stamp`` timeline (empty when the
    entity is static only), for every entity of the file's first recording."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, list[int]] = {}
    for chunk in RrdReader(Path(path)).stream():
        batch = chunk.to_record_batch()
        stamps = out.setdefault(chunk.entity_path, [])
        if TIMELINE in batch.schema.names:
            stamps.extend(batch.column(TIMELINE).cast(pa.int64()).to_numpy().tolist())
    return {k: np.sort(np.array(v, dtype=np.int64)) for k, v in out.items()}
