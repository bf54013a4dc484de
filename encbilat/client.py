"""Python client of the lab server's REST API, for experiment scripts.

The only module of :mod:`encbilat` that uses httpx, imported lazily (``import encbilat``
stays free of web libraries).

Example::

    from encbilat.client import Lab

    with Lab("http://127.0.0.1:8000", token) as lab:
        run = lab.start_trial(scenario="free-motion", mode="encrypted", group="safe-128",
                              period_s=0.005, duration_s=4)
        run = lab.wait(run["id"], progress=lambda f: print(f"{f:.0%}", end="\\r"))
        data = lab.samples(run["id"], every=5)        # dict[str, ndarray]
        df = lab.samples(run["id"], as_="pandas")      # or "polars", "arrow"
        print(run["metrics"], data["theta_f_yaw"].max())
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from encbilat.errors import EncbilatError

__all__ = ["FINAL_STATUSES", "SAMPLE_KINDS", "Lab", "LabError"]

FINAL_STATUSES = frozenset({"completed", "stopped", "failed", "aborted", "cancelled"})
#: what :meth:`Lab.samples` can return (``as_=``)
SAMPLE_KINDS = ("numpy", "arrow", "pandas", "polars")


def _need(module: str, extra: str) -> Any:
    """Import an optional dependency or say which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"Lab.samples(as_={extra!r}) needs {module}, which is not "
                          f"installed; install the extra: pip install 'encbilat[{extra}]'"
                          ) from e


def _arrow_meta(table: Any) -> dict[str, Any]:
    """The ``encbilat.*`` schema metadata of an export, JSON-decoded, without the prefix."""
    import json

    meta = table.schema.metadata or {}
    out: dict[str, Any] = {}
    for k, v in meta.items():
        key = k.decode()
        if key.startswith("encbilat."):
            out[key.removeprefix("encbilat.")] = json.loads(v)
    return out


class LabError(EncbilatError, RuntimeError):
    """The server refused a request; ``status`` is the HTTP code, ``detail`` its reason."""

    def __init__(self, status: int, detail: Any, method: str = "", path: str = "") -> None:
        self.status, self.detail = status, detail
        super().__init__(f"{method} {path} -> HTTP {status}: {detail}")


class Lab:
    """A connection to one lab server.

    Args:
        url: server base URL, e.g. ``http://127.0.0.1:8000``.
        token: an API token (``encbilat token create --role operator``).
        timeout: per-request timeout in s.
    """

    def __init__(self, url: str, token: str, *, timeout: float = 30.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url + "/api/v1", timeout=timeout,
                                  headers={"Authorization": f"Bearer {token}"})

    def __repr__(self) -> str:  # never show the token
        return f"Lab({self.url!r})"

    def close(self) -> None:
        """Close the HTTP connection pool."""
        self._http.close()

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, **kw: Any) -> Any:
        r = self._http.request(method, path, **kw)
        if r.status_code >= 400:
            try:
                body = r.json()
                detail = body.get("message") or body.get("detail", body)
            except ValueError:
                detail = r.text
            raise LabError(r.status_code, detail, method, path)
        ctype = r.headers.get("content-type", "")
        return r.json() if ctype.startswith("application/json") else r.content

    # -- trials ------------------------------------------------------------------------
    def start_trial(self, scenario: str, *, tags: Iterable[str] = (), notes: str = "",
                    **config: Any) -> dict[str, Any]:
        """Queue a trial; ``config`` = mode, group, period_s, duration_s, seed, gamma_c,
        gamma_p, overrides, kind, model_id... Returns the new run."""
        body = {"scenario": scenario, "tags": list(tags), "notes": notes, **config}
        return self._request("POST", "/runs", json=body)  # type: ignore[no-any-return]

    def run(self, run_id: int) -> dict[str, Any]:
        """One run with config, metrics and events."""
        return self._request("GET", f"/runs/{run_id}")  # type: ignore[no-any-return]

    def wait(self, run_id: int, *, progress: Callable[[float], None] | None = None,
             timeout: float | None = None, poll_s: float = 0.2) -> dict[str, Any]:
        """Poll until the run ends; calls ``progress(fraction)`` when it changes.

        Raises:
            TimeoutError: the run did not end within ``timeout`` seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        last = -1.0
        while True:
            run = self.run(run_id)
            frac = float(run.get("progress") or 0.0)
            if progress is not None and frac != last:
                last = frac
                progress(frac)
            if run["status"] in FINAL_STATUSES:
                return run
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"run {run_id} is still {run['status']} after {timeout} s")
            time.sleep(poll_s)

    @staticmethod
    def outcome(run: dict[str, Any]) -> str:
        """A run's honest verdict: ``run["outcome"]`` (completed, completed_with_faults,
        estopped, degraded, stopped, failed, aborted), else its status (queued, running,
        cancelled)."""
        return str(run.get("outcome") or run["status"])

    def preflight(self, *, mode: str = "encrypted", group: str = "ffdhe2048",
                  period_s: float | None = None) -> dict[str, Any]:
        """Would a real-time trial keep its period on the server? (estimated crypto cost,
        ``feasible``, ``shortest_feasible_period_s``)."""
        params: dict[str, Any] = {"mode": mode, "group": group}
        if period_s is not None:
            params["period_s"] = period_s
        return self._request("GET", "/preflight", params=params)  # type: ignore[no-any-return]

    def stop(self, run_id: int) -> dict[str, Any]:
        """Stop a queued or running trial."""
        return self._request("POST", f"/runs/{run_id}/stop")  # type: ignore[no-any-return]

    def runs(self, **filters: Any) -> list[dict[str, Any]]:
        """List runs (filters: scenario, mode, group, status, outcome, tag, since, until,
        q, limit, offset); each run carries ``outcome`` (see :meth:`outcome`)."""
        return self._request("GET", "/runs", params=filters)["items"]  # type: ignore[no-any-return]

    def annotate(self, run_id: int, *, add_tags: Iterable[str] = (),
                 notes: str | None = None) -> dict[str, Any]:
        """Add tags and/or set notes."""
        body: dict[str, Any] = {"add_tags": list(add_tags)}
        if notes is not None:
            body["notes"] = notes
        return self._request("PATCH", f"/runs/{run_id}", json=body)  # type: ignore[no-any-return]

    def compare(self, run_ids: Iterable[int]) -> dict[str, Any]:
        """Metrics of 2-4 runs side by side (``metrics``: key -> one value per run)."""
        ids = ",".join(str(int(i)) for i in run_ids)
        return self._request("GET", "/compare", params={"ids": ids})  # type: ignore[no-any-return]

    def samples(self, run_id: int, *, t0: float | None = None, t1: float | None = None,
                every: int = 1, buckets: int | None = None,
                columns: Iterable[str] | None = None, as_: str = "numpy") -> Any:
        """A run's samples, windowed (``t0``/``t1``, s), decimated (``every`` or ``buckets``).

        ``as_`` picks the result: ``"numpy"`` (default) ``{column: 1-D float64 array}``;
        ``"arrow"`` a ``pyarrow.Table``; ``"pandas"`` a ``DataFrame``; ``"polars"`` a
        polars ``DataFrame``. The last three carry the run's metadata (config, outcome,
        units): Arrow in ``table.schema.metadata`` (``encbilat.*`` keys, JSON), pandas
        in ``df.attrs`` (``run``, ``config``, ``outcome``, ``units``). Data comes as an
        Arrow IPC stream (NumPy falls back to ``.npz`` if pyarrow is not installed).

        Raises:
            ValueError: ``as_`` is not one of the four kinds.
            ImportError: the kind needs an extra that is not installed (the message
                names it, e.g. ``pip install 'encbilat[pandas]'``).
        """
        if as_ not in SAMPLE_KINDS:
            raise ValueError(f"as_={as_!r}; expected one of {list(SAMPLE_KINDS)}")
        params: dict[str, Any] = {"every": every}
        for k, v in (("t0", t0), ("t1", t1), ("buckets", buckets)):
            if v is not None:
                params[k] = v
        if columns is not None:
            params["columns"] = ",".join(columns)
        path = f"/runs/{run_id}/samples"
        if as_ == "numpy":
            try:
                import pyarrow  # noqa: F401
            except ImportError:  # the library's own dependencies suffice for NumPy
                raw = self._request("GET", path, params={**params, "format": "npz"})
                with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                    return {str(c): np.asarray(z[str(c)]) for c in z["columns"]}
        pa = _need("pyarrow", "arrow" if as_ in ("numpy", "arrow") else as_)
        raw = self._request("GET", path, params={**params, "format": "arrow"})
        table = pa.ipc.open_stream(raw).read_all()
        if as_ == "numpy":
            return {c: table.column(c).to_numpy() for c in table.column_names}
        if as_ == "arrow":
            return table
        if as_ == "pandas":
            _need("pandas", "pandas")
            df = table.to_pandas()
            df.attrs.update(_arrow_meta(table))
            return df
        pl = _need("polars", "polars")
        return pl.from_arrow(table)

    # -- sweeps ------------------------------------------------------------------------
    def sweep(self, base: dict[str, Any], grid: Mapping[str, Iterable[Any]], *,
              combine: str = "product", name: str = "", tags: Iterable[str] = (),
              notes: str = "") -> dict[str, Any]:
        """Start a sweep: one batch run per grid point (``combine``: product or zip).

        ``base`` is a run request (scenario, mode, group, period_s, duration_s, ...);
        ``grid`` maps a field (or ``"overrides.<scenario field>"``) to its values.
        Returns the sweep with its points and run ids.
        """
        body = {"base": dict(base), "grid": {k: list(v) for k, v in grid.items()},
                "combine": combine, "name": name, "tags": list(tags), "notes": notes}
        return self._request("POST", "/sweeps", json=body)  # type: ignore[no-any-return]

    def sweep_status(self, sweep_id: int) -> dict[str, Any]:
        """One sweep: status, progress, per-point outcome and metrics."""
        return self._request("GET", f"/sweeps/{sweep_id}")  # type: ignore[no-any-return]

    def sweeps(self, *, limit: int = 50, offset: int = 0) -> list[dict[str, Any]]:
        """Sweep summaries, newest first."""
        return self._request("GET", "/sweeps", params={  # type: ignore[no-any-return]
            "limit": limit, "offset": offset})["items"]

    def cancel_sweep(self, sweep_id: int, *, stop_running: bool = False) -> dict[str, Any]:
        """Cancel the points not yet run (``stop_running``: stop running ones too)."""
        return self._request("DELETE", f"/sweeps/{sweep_id}",  # type: ignore[no-any-return]
                             params={"stop_running": stop_running})

    def wait_sweep(self, sweep_id: int, *,
                   progress: Callable[[dict[str, Any]], None] | None = None,
                   timeout: float | None = None, poll_s: float = 0.5) -> dict[str, Any]:
        """Poll until no point of the sweep is queued or running; return the sweep.

        ``progress(sweep)`` is called after every poll (``sweep["progress"]`` is 0..1).

        Raises:
            TimeoutError: the sweep did not end within ``timeout`` seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            sw = self.sweep_status(sweep_id)
            if progress is not None:
                progress(sw)
            if sw["status"] != "running":
                return sw
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"sweep {sweep_id} is still running after {timeout} s "
                                   f"({sw['progress']:.0%} done)")
            time.sleep(poll_s)

    # -- keys, safety, status ------------------------------------------------------------
    def keys(self) -> dict[str, Any]:
        """Per node: group, epoch, public-key fingerprint (never a secret)."""
        return self._request("GET", "/keys")  # type: ignore[no-any-return]

    def rotate_keys(self, node: str = "both") -> dict[str, Any]:
        """Rotate the active real-time trial's keys (``leader``, ``follower``, ``both``)."""
        return self._request("POST", "/keys/rotate", json={"node": node})  # type: ignore[no-any-return]

    def estop(self) -> dict[str, Any]:
        """Emergency stop of every trial."""
        return self._request("POST", "/safety/estop")  # type: ignore[no-any-return]

    def resume(self) -> dict[str, Any]:
        """Resume after an e-stop or safe hold."""
        return self._request("POST", "/safety/resume")  # type: ignore[no-any-return]

    def status(self) -> dict[str, Any]:
        """Server version, uptime, queue, active trial, database."""
        return self._request("GET", "/status")  # type: ignore[no-any-return]
