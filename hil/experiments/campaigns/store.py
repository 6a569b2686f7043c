"""Where a campaign keeps its results: one small JSON per finished case under DIR/cases/, written
atomically (a temporary file renamed into place), so a case is either there whole or not at all.
The table (DIR/table.csv, and DIR/table.parquet with the 'parquet' extra) is rebuilt from those
files, one row per case of the plan, so a case computed twice (a worker lost after finishing) is
still one row."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from hil.experiments.campaigns.criteria import flatten
from hil.experiments.campaigns.schema import Case
from hil.extras import has

PARAM_COLUMNS = ("controller", "contour", "set", "period", "gains", "gain_scale", "pipeline", "plant",
                 "plant_index", "seed")
TAIL_COLUMNS = ("outcome", "error", "wall_s", "worker", "host")


def atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _clean(v):
    """JSON-safe: NaN and infinities become null, numpy scalars plain numbers."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class CaseStore:
    def __init__(self, out: Path):
        self.out = Path(out)
        self.dir = self.out / "cases"

    def path(self, case_id: str) -> Path:
        return self.dir / f"{case_id}.json"

    def trace_path(self, case_id: str) -> Path:
        return self.dir / f"{case_id}.trace.npz"

    def existing(self) -> list[Path]:
        return sorted(self.dir.glob("*.json")) if self.dir.is_dir() else []

    def write(self, case: Case, result: dict) -> dict:
        self.dir.mkdir(parents=True, exist_ok=True)
        trace = result.get("trace")
        if trace is not None:  # the trace first: a case's JSON is the mark that it is done
            import io

            buf = io.BytesIO()
            np.savez(buf, **trace)
            atomic_write(self.trace_path(case.id), buf.getvalue())
        record = {"id": case.id, "hash": case.hash, "params": case.params, "draw": case.draw,
                  "config": case.config, "kind": case.kind, "outcome": result["outcome"], "error": result["error"],
                  "indexes": result.get("indexes"), "fmu": result.get("fmu"), "has_trace": trace is not None,
                  "wall_s": result.get("compute_s"), "started": result.get("started"),
                  "finished": result.get("finished"), "worker": result.get("worker"), "host": result.get("host"),
                  "pid": result.get("pid")}
        atomic_write(self.path(case.id), (json.dumps(_clean(record), indent=1, sort_keys=True) + "\n").encode())
        return record

    def read(self, case_id: str) -> dict | None:
        try:
            return json.loads(self.path(case_id).read_text())
        except (OSError, ValueError):
            return None

    def done(self, case: Case) -> dict | None:
        """The stored record of a case, if it finished with this very configuration."""
        rec = self.read(case.id)
        if rec and rec.get("hash") == case.hash and rec.get("outcome") == "ok":
            return rec
        return None

    def trace(self, case_id: str) -> dict | None:
        try:
            with np.load(self.trace_path(case_id)) as z:
                return {k: z[k] for k in z.files}
        except OSError:
            return None


def row(case: Case, rec: dict) -> dict:
    r = {"id": case.id}
    r.update({k: case.params.get(k) for k in PARAM_COLUMNS})
    r.update({f"draw.{k}": v for k, v in sorted(case.draw.items())})
    r.update({f"param.{k}": v for k, v in sorted(case.config["plant_parameters"].items())})
    r.update(flatten(rec.get("indexes") or {}))
    r.update({k: rec.get(k) for k in TAIL_COLUMNS})
    return r


def table_rows(cases: list[Case], store: CaseStore) -> list[dict]:
    """One row per case of the plan that has a record (in plan order); every row has every column."""
    rows = []
    for case in cases:
        rec = store.read(case.id)
        if rec is not None and rec.get("hash") == case.hash:
            rows.append(row(case, rec))
    columns: dict[str, None] = {}
    for r in rows:
        for k in r:
            columns.setdefault(k, None)
    order = [c for c in columns if c not in TAIL_COLUMNS] + list(TAIL_COLUMNS)
    return [{c: r.get(c) for c in order} for r in rows]


def _column(values: list) -> list:
    """A column's values as the table holds them: a numeric column with a float in it all float."""
    if any(isinstance(v, float) for v in values) and all(isinstance(v, (int, float)) or v is None
                                                       for v in values if not isinstance(v, bool)):
        return [None if v is None else float(v) for v in values]
    return values


def write_table(out: Path, rows: list[dict]) -> list[Path]:
    """table.csv (the standard library's csv: an empty field for a missing value) and, where the
    'parquet' extra is installed, table.parquet with the same columns; the paths written."""
    if not rows:
        return []
    cols = list(rows[0])
    data = {c: _column([r[c] for r in rows]) for c in cols}
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(cols)
    for i in range(len(rows)):
        writer.writerow(["" if data[c][i] is None else data[c][i] for c in cols])
    paths = [out / "table.csv"]
    atomic_write(paths[0], text.getvalue().encode())
    if has("parquet"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        tmp = out / ".table.parquet.tmp"
        pq.write_table(pa.table(data), tmp)
        tmp.replace(out / "table.parquet")
        paths.append(out / "table.parquet")
    return paths
