"""A run's samples as JSON, CSV, NumPy ``.npz``, Parquet or Arrow IPC; windowed, decimated.

The work happens in :mod:`server.export`: this route validates the request and plans
the export in a thread, then awaits the export worker processes slice by slice, so the
event loop and the other requests never wait for formatting. JSON, CSV and Arrow are
streamed as the slices are encoded; Parquet and NPZ are sent as a file once written.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from collections import deque
from collections.abc import AsyncIterator
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, Response, StreamingResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from server.deps import AppContext, CtxDep, ViewerDep
from server.export import (
    FILE_FORMATS,
    MEDIA_TYPES,
    Exporter,
    ExportError,
    ExportPlan,
    Framer,
    encode_slice,
    encode_whole,
    plan_export,
)
from server.schemas import DbId

router = APIRouter(prefix="/runs", tags=["samples"])


def exporter(ctx: AppContext) -> Exporter:
    """The app's export pool (created on first use, closed by the app's lifespan)."""
    ex = ctx.extra.get("exporter")
    if ex is None:
        s = ctx.settings
        ex = ctx.extra.setdefault("exporter", Exporter(s.export_workers, nice=s.export_nice))
    return ex  # type: ignore[no-any-return]


def _plan(ctx: AppContext, run_id: int, **kw: object) -> ExportPlan:
    s = ctx.settings
    with ctx.storage.reader() as db:
        return plan_export(db, ctx.storage.path, run_id,
                           chunk_bytes=s.export_chunk_bytes, max_bytes=s.export_max_bytes,
                           **kw)  # type: ignore[arg-type]


async def _stream(ex: Exporter, plan: ExportPlan) -> AsyncIterator[bytes | memoryview]:
    # at most ex.workers tasks of this request in flight: one export keeps every worker
    # busy, its memory stays bounded, and concurrent exports share the pool fairly
    f = Framer(plan)
    yield f.head()
    if plan.buckets is not None:  # the envelope is small: one task builds and encodes it
        body = await asyncio.wrap_future(ex.submit(encode_whole, plan, None))
        for part in f.body(body):
            yield part
    else:
        pending: deque[asyncio.Future[bytes]] = deque()
        try:
            for s in plan.slices:
                pending.append(asyncio.wrap_future(
                    ex.submit(encode_slice, s, plan.format, plan.columns, plan.metadata)))
                if len(pending) < ex.workers:
                    continue
                body = await pending.popleft()
                for part in f.body(body):
                    yield part
            while pending:
                body = await pending.popleft()
                for part in f.body(body):
                    yield part
        finally:  # client gone or an error: do not encode the queued slices
            for fut in pending:
                fut.cancel()
    tail = f.tail()
    if tail:
        yield tail


class SpoolResponse(FileResponse):
    """A spooled export file sent in 1 MiB reads (Starlette's 64 KiB default costs a
    thread hop and an event-loop turn per 64 KiB: 4000 of them for a 250 MB Parquet)."""

    chunk_size = 1 << 20


def _unlink(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@router.get("/{run_id}/samples", response_model=None)
async def get_samples(
    run_id: DbId,
    ctx: CtxDep,
    _: ViewerDep,
    format: Literal["json", "csv", "npz", "parquet", "arrow"] = "json",
    t0: Annotated[float | None, Query(description="window start, s")] = None,
    t1: Annotated[float | None, Query(description="window end, s")] = None,
    every: Annotated[int, Query(ge=1, le=1_000_000, description="keep every n-th step")] = 1,
    buckets: Annotated[int | None, Query(ge=1, le=100_000,
                                         description="min/max per time bucket")] = None,
    columns: Annotated[str | None, Query(max_length=2000,
                                         description="comma-separated subset")] = None,
) -> Response:
    """Samples of a run (``format`` = json | csv | npz | parquet | arrow).

    Parquet and Arrow carry the run's config, outcome and column units in the schema
    metadata (``encbilat.*`` keys).
    """
    wanted = [c.strip() for c in columns.split(",") if c.strip()] if columns else None
    try:
        plan = await run_in_threadpool(_plan, ctx, run_id, format=format, t0=t0, t1=t1,
                                       every=every, buckets=buckets, columns=wanted)
    except ExportError as e:
        raise HTTPException(e.status, detail=e.detail) from None
    ex = exporter(ctx)
    if plan.format in FILE_FORMATS:
        path = ex.spool_path("." + plan.format)
        try:
            await asyncio.wrap_future(ex.submit(encode_whole, plan, path))
        except BaseException:
            _unlink(path)
            raise
        # removed once sent; if the client leaves early, Exporter.close removes it
        return SpoolResponse(path, media_type=MEDIA_TYPES[plan.format],
                             filename=plan.filename, headers=_meta_headers(plan),
                             background=BackgroundTask(_unlink, path))
    # The archive's verdict travels with every format (Parquet/Arrow also carry it in
    # their schema metadata, NPZ in __run__).
    headers = _meta_headers(plan)
    if plan.format != "json":
        headers["Content-Disposition"] = f'attachment; filename="{plan.filename}"'
    return StreamingResponse(_stream(ex, plan), media_type=MEDIA_TYPES[plan.format],
                             headers=headers)


def _meta_headers(plan: ExportPlan) -> dict[str, str]:
    """``X-Run-Status`` / ``X-Run-Outcome`` from the plan's run summary."""
    run = json.loads(plan.metadata.get("encbilat.run", "{}"))
    return {"X-Run-Status": str(run.get("status") or ""),
            "X-Run-Outcome": str(run.get("outcome") or "")}
