"""Reading ``.rrd`` files back with rerun's own reader (``rerun.chunk.RrdReader``), for the tests."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


class Entity:
    """All rows of one entity: ``index[timeline]`` (int64: ns for durations) and ``data[component]``
    (one Python list per row) of its temporal chunks; ``static[component]`` of its static ones."""

    def __init__(self) -> None:
        self.index: dict[str, list] = defaultdict(list)
        self.data: dict[str, list] = defaultdict(list)
        self.static: dict[str, list] = defaultdict(list)

    @property
    def rows(self) -> int:
        """Temporal rows."""
        return len(next(iter(self.data.values()))) if self.data else 0

    def vectors(self, timeline: str) -> tuple[np.ndarray, np.ndarray]:
        """``(index, values (rows, k))`` of a Scalars entity with ``k`` values per row, sorted."""
        idx = np.asarray(self.index[timeline], dtype=np.int64)
        values = np.array(self.data["Scalars:scalars"], dtype=float)
        order = np.argsort(idx, kind="stable")
        return idx[order], values[order]

    def scalars(self, timeline: str) -> tuple[np.ndarray, np.ndarray]:
        """``(index, values)`` of a Scalars entity, sorted by the timeline."""
        idx = np.asarray(self.index[timeline], dtype=np.int64)
        values = np.array([v[0] for v in self.data["Scalars:scalars"]], dtype=float)
        order = np.argsort(idx, kind="stable")
        return idx[order], values[order]


def read_rrd(path: Path | str) -> dict[str, Entity]:
    """Every entity of the first recording in ``path`` (``/__properties`` excluded)."""
    out: dict[str, Entity] = defaultdict(Entity)
    store = RrdReader(path).stream().collect()
    for chunk in store.stream():
        if chunk.entity_path.startswith("/__"):
            continue
        ent = out[chunk.entity_path]
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            field = batch.schema.field(name)
            kind = (field.metadata or {}).get(b"rerun:kind", b"").decode()
            col = batch.column(name)
            if kind == "index":
                ent.index[name].extend(col.cast("int64").to_pylist())
            elif kind == "data":
                (ent.static if chunk.is_static else ent.data)[name].extend(col.to_pylist())
    return dict(out)


def blueprint_count(path: Path | str) -> int:
    return len(RrdReader(path).blueprints())


def blueprint_names(path: Path | str) -> set[str]:
    """The display names of the containers and views of the file's blueprint."""
    reader = RrdReader(path)
    names: set[str] = set()
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        for column in batch.schema.names:
            if column.endswith(":display_name"):
                names.update(v[0] for v in batch.column(column).to_pylist() if v)
    return names
