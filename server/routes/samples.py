"""A run's samples as JSON, CSV or NumPy ``.npz``, windowed and decimated, streamed.

Decimation: ``every=n`` keeps every n-th step (counted from the run's first step, so
windows line up); ``buckets=N`` splits the window into N equal time buckets and gives
two rows per non-empty bucket — first the bucket's first time with each column's
minimum, then its last time with each column's maximum (envelope for plotting).
JSON and CSV are streamed chunk by chunk; NPZ is built in memory (zip needs the size).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, status
from fastapi.responses import Response, StreamingResponse

from server import crud
from server.deps import CtxDep, ViewerDep
from server.schemas import DbId
from server.storage import Storage

router = APIRouter(prefix="/runs", tags=["samples"])


def _pick_columns(cols: list[str], wanted: list[str] | None) -> list[int]:
    if not wanted:
        return list(range(len(cols)))
    missing = [w for w in wanted if w not in cols]
    if missing:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"unknown columns {missing}; this run has {cols}")
    if "t" not in wanted:
        wanted = ["t", *wanted]
    return [cols.index(w) for w in wanted]


def _minmax(arr: np.ndarray, ti: int, buckets: int) -> np.ndarray:
    if arr.shape[0] <= 2 * buckets:
        return arr
    t = arr[:, ti]
    edges = np.linspace(t[0], t[-1], buckets + 1)
    idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, buckets - 1)
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    ends = np.r_[starts[1:], arr.shape[0]]
    out = np.empty((2 * len(starts), arr.shape[1]))
    with np.errstate(invalid="ignore"):
        mins = np.fmin.reduceat(arr, starts, axis=0)
        maxs = np.fmax.reduceat(arr, starts, axis=0)
    out[0::2], out[1::2] = mins, maxs
    out[0::2, ti] = t[starts]
    out[1::2, ti] = t[ends - 1]
    return out


def _iter_selected(storage: Storage, run_id: int, *, t0: float | None, t1: float | None,
                   every: int, buckets: int | None, columns: list[str] | None
                   ) -> tuple[list[str], Iterator[np.ndarray]]:
    with storage.reader() as db:
        run = crud.get_run(db, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"run {run_id} not found")
    all_cols = list(run["sample_columns"])
    if not all_cols:
        return list(columns or ["t"]), iter(())
    sel = _pick_columns(all_cols, columns)
    out_cols = [all_cols[i] for i in sel]
    ti = all_cols.index("t")

    def gen() -> Iterator[np.ndarray]:
        with storage.reader() as db:
            if buckets is not None:
                _, arr = crud.read_samples(db, run_id, t0=t0, t1=t1)
                if arr.shape[0]:
                    yield _minmax(arr, ti, buckets)[:, sel]
                return
            seen = 0
            for _, arr in crud.iter_sample_chunks(db, run_id, t0=t0, t1=t1):
                if every > 1:
                    first = (-seen) % every
                    part = arr[first::every]
                    seen += arr.shape[0]
                    arr = part
                if arr.shape[0]:
                    yield arr[:, sel]

    return out_cols, gen()


def _fmt(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ("nan" if math.isnan(v) else
                                                     ("inf" if v > 0 else "-inf"))


@router.get("/{run_id}/samples", response_model=None)
def get_samples(
    run_id: DbId,
    ctx: CtxDep,
    _: ViewerDep,
    format: Literal["json", "csv", "npz"] = "json",
    t0: Annotated[float | None, Query(description="window start, s")] = None,
    t1: Annotated[float | None, Query(description="window end, s")] = None,
    every: Annotated[int, Query(ge=1, le=1_000_000, description="keep every n-th step")] = 1,
    buckets: Annotated[int | None, Query(ge=1, le=100_000,
                                         description="min/max per time bucket")] = None,
    columns: Annotated[str | None, Query(max_length=2000,
                                         description="comma-separated subset")] = None,
) -> Response:
    """Samples of a run (``format`` = json | csv | npz)."""
    if t0 is not None and t1 is not None and t1 < t0:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"t1={t1} is before t0={t0}; expected t0 <= t1")
    if buckets is not None and every != 1:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail="use either every=n or buckets=N, not both")
    wanted = [c.strip() for c in columns.split(",") if c.strip()] if columns else None
    cols, chunks = _iter_selected(ctx.storage, run_id, t0=t0, t1=t1, every=every,
                                  buckets=buckets, columns=wanted)
    fname = f"run-{run_id}"
    with ctx.storage.reader() as db:
        meta_run = crud.get_run(db, run_id) or {}
    # The archive's verdict travels with the data (headers for CSV, __run__ in NPZ).
    run_meta = {k: meta_run.get(k) for k in ("id", "status", "outcome", "incomplete_reason",
                                             "fault_summary", "n_samples", "period_s")}
    meta_headers = {"X-Run-Status": str(run_meta["status"]),
                    "X-Run-Outcome": str(run_meta["outcome"] or "")}
    if format == "npz":
        parts = list(chunks)
        arr = np.concatenate(parts) if parts else np.empty((0, len(cols)))
        buf = io.BytesIO()
        np.savez(buf, columns=np.array(cols, dtype=str),
                 __run__=np.array(json.dumps(crud.clean_json(run_meta))),
                 **{c: arr[:, i] for i, c in enumerate(cols)})
        return Response(buf.getvalue(), media_type="application/octet-stream",
                        headers={"Content-Disposition": f'attachment; filename="{fname}.npz"',
                                 **meta_headers})
    if format == "csv":
        def csv_gen() -> Iterator[bytes]:
            yield (",".join(cols) + "\n").encode()
            for arr in chunks:
                # repr of a Python float is _fmt's output (shortest round-trip, nan, inf,
                # -inf), without a Python call per value.
                yield "".join(",".join(map(repr, row)) + "\n"
                              for row in arr.tolist()).encode()
        return StreamingResponse(csv_gen(), media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="{fname}.csv"', **meta_headers})

    def json_gen() -> Iterator[bytes]:
        yield (f'{{"run_id":{run_id},"columns":{json.dumps(cols)},"rows":[').encode()
        first = True
        for arr in chunks:
            rows = [[v if math.isfinite(v) else None for v in row] for row in arr.tolist()]
            body = json.dumps(rows, separators=(",", ":"))[1:-1]
            if body:
                yield (("" if first else ",") + body).encode()
                first = False
        yield b"]}"
    return StreamingResponse(json_gen(), media_type="application/json")
