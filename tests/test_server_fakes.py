"""Test helpers for the server tests (no tests here): a deterministic fake trial backend
and a real-uvicorn-subprocess fixture.

The fake backend stands in for ``encbilat.trial`` where a test needs control over a
trial's duration (concurrency, stop, crash); the acceptance test against a direct
lock-step run uses the real backend (``tests/test_server_trial.py``).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from encbilat.errors import ConfigError, OverflowRiskError
from encbilat.labproc import LabProcess, wait_until
from encbilat.link.ports import free_port  # noqa: F401 - the tests import it from here
from server.trials import TrialOutput

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
FAKE_BACKEND = "test_server_fakes:FakeTrialBackend"
COLUMNS = ["t", "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
           "tau_l_yaw", "tau_f_yaw", "delta_l_yaw", "compute_ms_l", "step"]


class FakeTrialBackend:
    """Deterministic synthetic trials; ``overrides.sleep_s`` slows each step down."""

    SCENARIOS = ("free-motion", "contact-hard")

    def scenarios(self) -> list[dict[str, Any]]:
        return [{"name": n, "description": f"fake {n}"} for n in self.SCENARIOS]

    def validate(self, request: dict[str, Any]) -> dict[str, Any]:
        if request["scenario"] not in self.SCENARIOS:
            raise ConfigError(f"unknown scenario {request['scenario']!r}; expected one of "
                              f"{list(self.SCENARIOS)}")
        for key in request.get("overrides", {}):
            if key not in ("sleep_s", "amplitude"):
                raise ConfigError(f"unknown override {key!r}; expected sleep_s or amplitude")
        cfg = {"period_s": 0.02, "duration_s": 1.0, "gamma_c": 1e16, "gamma_p": 1e16,
               **request}
        group = cfg["group"]
        bits = int(group.split("-")[1]) if group.startswith("safe-") else int(group[5:])
        if cfg["mode"] == "encrypted" and math.log2(cfg["gamma_c"] * cfg["gamma_p"] * 1e3) >= (
                bits - 2):
            raise OverflowRiskError(
                f"γ_c·γ_p = {cfg['gamma_c'] * cfg['gamma_p']:.3g} overflows group {group} "
                f"(q/2 ≈ 2^{bits - 2}); lower γ or use a larger group")
        return cfg

    def run(self, config: dict[str, Any], *, progress: Callable[[float], None],
            stop: threading.Event) -> TrialOutput:
        n = round(config["duration_s"] / config["period_s"])
        amp = float(config.get("overrides", {}).get("amplitude", 0.5))
        sleep_s = float(config.get("overrides", {}).get("sleep_s", 0.0))
        rows = []
        for k in range(n):
            if stop.is_set():
                break
            rows.append(fake_row(k, config["period_s"], amp, config["mode"]))
            progress((k + 1) / n)
            if sleep_s:
                time.sleep(sleep_s)
        data = np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
        err = np.abs(data[:, 1] - data[:, 2]) if len(rows) else np.zeros(1)
        return TrialOutput(COLUMNS, data, metrics={
            "steps": len(rows), "tracking_error_max_deg": {"yaw": float(np.degrees(err.max()))}},
            events=[{"step": 0, "kind": "start", "detail": {"fake": True}}],
            stopped=stop.is_set())


def fake_row(k: int, period: float, amp: float, mode: str) -> list[float]:
    t = k * period
    yl = amp * math.sin(2 * math.pi * 0.25 * t)
    return [t, yl, yl * 0.99, 0.7 + 0.1 * math.cos(t), 0.7 + 0.099 * math.cos(t),
            -0.01 * yl, 0.01 * yl, math.nan if mode == "plain" else 1e-14 * k,
            0.5 + 0.001 * k, float(k)]


class LabServer(LabProcess):
    """``encbilat serve`` in a subprocess on a free loopback port (fake backend by default)."""

    def __init__(self, tmp: Path, *, backend: str = FAKE_BACKEND, env: dict[str, str] | None
                 = None, db: Path | None = None, recovery_flag: bool = True) -> None:
        self.tmp = tmp
        # recovery_flag=False: no --recovery-dir, the default (recovery/ next to the db)
        db = db or tmp / "lab.db"
        self.recovery = tmp / "recovery" if recovery_flag else db.parent / "recovery"
        self.backend = backend
        super().__init__(
            tmp, db=db, recovery_dir=self.recovery if recovery_flag else None,
            env={"PYTHONPATH": os.pathsep.join([str(TESTS), str(ROOT)]),
                 "ENCBILAT_TRIAL_BACKEND": backend, "ENCBILAT_WRITER_INTERVAL_S": "0.05",
                 "ENCBILAT_SHUTDOWN_TIMEOUT_S": "15", **(env or {})},
            args=["--log-level", "warning"])

    def start(self, timeout: float = 30.0) -> LabServer:  # type: ignore[override]
        super().start(timeout)
        return self

    def client(self, token: str | None, **kw: Any) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url + "/api/v1", headers=headers, timeout=30, **kw)

    def make_token(self, role: str, name: str = "t") -> str:
        with self.client(self.admin_token) as c:
            r = c.post("/tokens", json={"role": role, "name": name})
            r.raise_for_status()
            return str(r.json()["token"])


def wait_run(client: httpx.Client, run_id: int, timeout: float = 60.0,
             until: tuple[str, ...] = ("completed", "stopped", "failed", "aborted",
                                       "cancelled")) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = client.get(f"/runs/{run_id}").json()
        if run["status"] in until:
            return run
        time.sleep(0.05)
    raise TimeoutError(f"run {run_id} still {run['status']}")


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    server = LabServer(tmp_path_factory.mktemp("lab")).start()
    try:
        yield server
    finally:
        server.stop()


def wait_for(pred: Callable[[], Any], timeout: float = 30.0) -> Any:
    """Poll ``pred`` every 50 ms until it returns something truthy; return that."""
    return wait_until(pred, timeout_s=timeout)
