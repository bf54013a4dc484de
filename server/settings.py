"""Server settings: one typed place, read from env vars (``ENCBILAT_*``) and a config file.

Precedence, highest first: constructor arguments (the CLI flags), environment variables
``ENCBILAT_<FIELD>`` (e.g. ``ENCBILAT_PORT=8080``, ``ENCBILAT_DB_PATH=/data/lab.db``),
the config file, then the defaults below. The config file is TOML (``.toml``) or JSON
(``.json``) with the same field names; its path comes from ``ENCBILAT_CONFIG`` or
``encbilat serve --config FILE``.

Example::

    >>> from server.settings import Settings
    >>> s = Settings(port=8123)
    >>> s.port, s.host
    (8123, '127.0.0.1')
"""

from __future__ import annotations

import functools
import json
import os
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

__all__ = ["Settings", "get_settings", "load_settings"]


class _ConfigFileSource(PydanticBaseSettingsSource):
    """Reads the TOML/JSON file named by ``ENCBILAT_CONFIG`` (or ``_config_file``)."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path | None) -> None:
        super().__init__(settings_cls)
        self._data: dict[str, Any] = {}
        if path is None:
            return
        if not path.is_file():
            raise FileNotFoundError(
                f"config file {path} does not exist; fix ENCBILAT_CONFIG or --config"
            )
        text = path.read_text(encoding="utf-8")
        if path.suffix == ".json":
            self._data = json.loads(text)
        elif path.suffix == ".toml":
            self._data = tomllib.loads(text)
        else:
            raise ValueError(f"config file {path}: expected a .toml or .json file")

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self._data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return {k: v for k, v in self._data.items() if k in self.settings_cls.model_fields}


class Settings(BaseSettings):
    """Every knob of the lab server (documented field by field)."""

    model_config = SettingsConfigDict(env_prefix="ENCBILAT_", extra="ignore")

    host: str = Field("127.0.0.1", description="interface uvicorn binds to")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0 = pick a free one)")
    db_path: Path = Field(Path("encbilat.db"), description="SQLite database file")
    recovery_dir: Path = Field(
        Path("recovery"),
        description="directory where nodes and batch workers leave recovery CSV/NPZ files; "
        "a relative path is taken relative to the database's directory and made absolute "
        "here, the one place every consumer (server, workers, node configs) reads it from",
    )
    web_dir: Path | None = Field(
        None, description="console static files; default web/dist if it exists, else web/"
    )
    batch_workers: int = Field(1, ge=1, le=16, description="parallel batch-trial processes")
    trial_backend: str = Field(
        "server.trials:EncbilatTrialBackend",
        description="'module:attr' of the batch-trial backend (tests substitute a fake)",
    )
    batch_cluster: str | None = Field(
        None, description="Dask scheduler address (e.g. tcp://scheduler:8786) that runs "
        "batch trials; null: the embedded local process pool (batch_workers)",
        pattern=r"^(tcp|tls|inproc|ucx)://\S+$")
    batch_cluster_connect_timeout_s: float = Field(
        10.0, gt=0, le=300, description="how long to wait for the Dask scheduler")
    max_sweep_points: int = Field(256, ge=1, le=100_000,
                                  description="most points (runs) one sweep may have")
    max_duration_s: float = Field(3600.0, gt=0, description="longest trial accepted")
    max_body_bytes: int = Field(65536, ge=1024, description="largest request body accepted")
    writer_interval_s: float = Field(0.1, gt=0, le=5, description="writer batch period")
    login_max_failures: int = Field(5, ge=1, description="failed logins per window and client")
    login_window_s: float = Field(60.0, gt=0, description="failed-login window")
    session_ttl_s: float = Field(12 * 3600.0, gt=0, description="console session lifetime")
    cookie_secure: bool = Field(False, description="mark the session cookie Secure (HTTPS)")
    key_rotation_interval_s: float | None = Field(
        None, gt=0, description="rotate the active real-time trial's keys periodically"
    )
    shutdown_timeout_s: float = Field(20.0, gt=0, description="wait for trials on shutdown")
    live_hz: float = Field(30.0, gt=0, le=100, description="WebSocket live feed rate")
    realtime_enabled: bool = Field(
        True, description="run real-time trials as two node processes (kind='realtime')"
    )
    node_work_dir: Path | None = Field(
        None, description="node configs, logs and hand-over records; default: a 'nodes' "
        "directory next to the database"
    )
    realtime_max_duration_s: float = Field(
        600.0, gt=0, description="longest real-time trial accepted (there is one pair of arms)"
    )
    realtime_min_period_s: float = Field(
        0.001, gt=0, description="shortest control period accepted for real-time trials"
    )
    realtime_default_period_s: float = Field(
        0.01, gt=0, le=0.5, description="control period of a real-time trial if not given"
    )
    node_realtime_priority: int | None = Field(
        20, ge=1, le=99, description="SCHED_FIFO priority of the real-time nodes' step loops "
        "(Linux; needs root or CAP_SYS_NICE, else the nodes run at normal priority); null: "
        "normal priority")
    scene_hz: float = Field(50.0, ge=1, le=60, description="3D scene pose update rate "
                            "(never the control rate)")
    viser_enabled: bool = Field(True, description="serve the 3D scene under /viser/")
    viser_port: int = Field(
        0, ge=0, le=65535, description="loopback port of the Viser scene (0 = a free one)"
    )
    scene_min_hz: float = Field(2.0, ge=0.5, le=60, description="floor of the live scene's "
                                "back-off while a viewer lags (scene_hz is the ceiling)")
    replay_max_sessions: int = Field(4, ge=1, le=32, description="3D replays open at once "
                                     "(each is a loopback viser server of its own)")
    replay_idle_s: float = Field(900.0, ge=10, le=86400, description="a 3D replay unused "
                                 "this long is closed")
    replay_max_rows: int = Field(2_000_000, ge=1000, le=50_000_000, description="longest run "
                                 "(samples) a 3D replay loads")
    viser_control_role: str = Field(
        "operator", pattern=r"^(viewer|operator|admin)$",
        description="least role whose scene drags/clicks (target, E-STOP) reach the arm; "
        "lower roles only watch",
    )
    export_workers: int = Field(2, ge=1, le=16, description="sample-export worker processes "
                                "(exports beyond this many wait their turn slice by slice)")
    export_nice: int = Field(10, ge=0, le=19, description="CPU niceness of the export workers "
                             "(the API and the real-time nodes go first)")
    export_chunk_bytes: int = Field(8 << 20, ge=64 << 10, le=256 << 20, description="raw "
                                    "float64 bytes per export slice: one request's memory bound "
                                    "for streamed formats (json, csv, arrow, parquet)")
    export_max_bytes: int = Field(512 << 20, ge=64 << 10, description="largest selection an "
                                  "in-memory export (npz) may hold; larger ones get 413")
    log_level: str = Field("info", description="uvicorn log level")
    degraded_share: float = Field(
        0.01, ge=0, le=1, description="a finished run whose nodes missed or skipped more "
        "than this share of their periods gets the outcome 'degraded'")
    storage_retry_s: float = Field(
        30.0, ge=0, le=3600, description="how long a failing database write batch is "
        "retried before its rows are given up (the run then says so); API requests "
        "meanwhile answer 503")
    preflight_budget: float = Field(
        0.9, gt=0, le=1, description="share of the control period the estimated per-period "
        "crypto cost may take in a real-time trial (the rest: plant I/O, link, jitter)")
    forwarded_allow_ips: str | None = Field(
        None, description="comma-separated proxy addresses whose X-Forwarded-For/-Proto "
        "are trusted (uvicorn's forwarded_allow_ips); None = trust no forwarded header")
    allowed_origins: list[str] = Field(
        default_factory=list, description="extra browser origins (https://lab.example) "
        "allowed to open WebSockets; the server's own origin always is")
    data_dir: Path | None = Field(
        None, description="directory of trajectory CSVs that runs may name "
        "(trajectory_file); None = only uploaded trajectories")
    max_upload_bytes: int = Field(
        256 * 1024, ge=1024, le=16 << 20,
        description="largest trajectory CSV upload (POST /api/v1/trajectories); the run's "
        "config keeps the normalized CSV, so this also bounds a run object's size")
    max_trajectory_rows: int = Field(
        50_000, ge=2, le=10_000_000, description="most rows of one trajectory CSV")
    login_lockout_max_s: float = Field(
        900.0, gt=0, description="longest per-source login backoff after repeated failures")

    @field_validator("host")
    @classmethod
    def _host_not_empty(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("host must not be empty; use 127.0.0.1 for loopback")
        return v

    @model_validator(mode="after")
    def _absolute_recovery_dir(self) -> Settings:
        # Nodes resolve relative paths against their config file's folder and the server
        # against its cwd: an absolute path here is what makes both look in one place.
        if not self.recovery_dir.is_absolute():
            self.recovery_dir = (self.db_path.resolve().parent / self.recovery_dir).resolve()
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        cfg = os.environ.get("ENCBILAT_CONFIG")
        file_source = _ConfigFileSource(settings_cls, Path(cfg) if cfg else None)
        return (init_settings, env_settings, file_source)

    def resolved_web_dir(self, repo_root: Path | None = None) -> Path | None:
        """The console directory to mount at ``/``: the setting, web/dist, web/, or None."""
        if self.web_dir is not None:
            return self.web_dir if self.web_dir.is_dir() else None
        root = repo_root or Path(__file__).resolve().parent.parent
        for cand in (root / "web" / "dist", root / "web"):
            if cand.is_dir() and (cand / "index.html").is_file():
                return cand
        return None

    def resolved_node_work_dir(self) -> Path:
        """Where real-time node runs keep their files: the setting or ``<db dir>/nodes``."""
        if self.node_work_dir is not None:
            return self.node_work_dir
        return self.db_path.resolve().parent / "nodes"


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Build settings from a config file (optional), the environment and overrides."""
    if config_file is not None:
        old = os.environ.get("ENCBILAT_CONFIG")
        os.environ["ENCBILAT_CONFIG"] = str(config_file)
        try:
            return Settings(**overrides)
        finally:
            if old is None:
                os.environ.pop("ENCBILAT_CONFIG", None)
            else:
                os.environ["ENCBILAT_CONFIG"] = old
    return Settings(**overrides)


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, built on first use (never at import)."""
    return Settings()
