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
from concurrent.futures import Future
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, Response, StreamingResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from server.deps import AppContext, CtxDep, ViewerDep
from server.export import (
    FILE_FORMATS,
    MEDIA_TYPES,
    SEND_PIECE,
    Exporter,
    ExportError,
    ExportPlan,
    Framer,
    Slice,
    encode_slice_to,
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
    # busy, its memory stays bounded, and concurrent exports share the pool fairly.
    # Each task writes its body to a spool file, sent in SEND_PIECE reads: the event
    # loop never copies a whole 20 MB body in one step (GET /runs waits behind it).
    f = Framer(plan)
    yield f.head()
    if plan.buckets is not None:  # the envelope is small: one task builds and encodes it
        body = await asyncio.wrap_future(ex.submit(encode_whole, plan, None))
        for part in f.body(body):
            yield part
    else:
        pending: deque[tuple[str, asyncio.Future[int]]] = deque()
        tasks: list[tuple[str, Future[int]]] = []

        def start(s: Slice) -> None:
            path = ex.spool_path("." + plan.format, small=True)
            cf = ex.submit(encode_slice_to, path, s, plan.format, plan.columns, plan.metadata)
            tasks.append((path, cf))
            pending.append((path, asyncio.wrap_future(cf)))

        try:
            for s in plan.slices:
                start(s)
                if len(pending) < ex.workers:
                    continue
                async for part in _send_body(ex, f, *pending.popleft()):
                    yield part
            while pending:
                async for part in _send_body(ex, f, *pending.popleft()):
                    yield part
        finally:  # client gone or an error: do not encode the queued slices
            for _, fut in pending:
                fut.cancel()
            for path, cf in tasks:
                # a task already running still writes its file: remove it once done
                cf.add_done_callback(lambda _f, p=path: _unlink(p))
    tail = f.tail()
    if tail:
        yield tail


async def _send_body(ex: Exporter, f: Framer, path: str, fut: asyncio.Future[int]
                     ) -> AsyncIterator[bytes]:
    """One spooled body, in pieces read off the event loop; the file is removed after."""
    try:
        if not await fut:
            return
        loop = asyncio.get_running_loop()
        with open(path, "rb", buffering=0) as fh:
            for sep in f.separator():
                yield sep
            while piece := await loop.run_in_executor(ex.io(), fh.read, SEND_PIECE):
                yield piece
    finally:
        _unlink(path)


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
    units: Annotated[bool, Query(description="CSV header names carry units, "
                                 "e.g. 't [s]' (false: bare names)")] = True,
) -> Response:
    """Samples of a run (``format`` = json | csv | npz | parquet | arrow).

    Parquet and Arrow carry the run's config, outcome and column units in the schema
    metadata (``encbilat.*`` keys); the CSV header names carry units (``t [s]``,
    ``theta_l_yaw [rad]``, bare ``step``) unless ``units=false``.
    """
    wanted = [c.strip() for c in columns.split(",") if c.strip()] if columns else None
    try:
        plan = await run_in_threadpool(_plan, ctx, run_id, format=format, t0=t0, t1=t1,
                                       every=every, buckets=buckets, columns=wanted,
                                       units=units)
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
