"""``encbilat serve``: run the lab server (uvicorn) on a SQLite database.

Example::

    $ encbilat serve                      # 127.0.0.1:8000, ./encbilat.db
    $ encbilat serve --port 8080 --db /data/lab.db --config lab.toml

Every option is also a setting (env var ``ENCBILAT_<NAME>`` or config file; see
:mod:`server.settings`); flags win over both. On first start with an empty database an
admin token is printed once. SIGINT/SIGTERM shut down gracefully: running trials are
stopped and their records stored.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from server.app import create_app
from server.settings import load_settings

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``encbilat serve``."""
    p = argparse.ArgumentParser(
        prog="encbilat serve",
        description="Run the encbilat lab server: REST API (/api/v1, docs at /docs), "
        "console at /, trials in worker processes, SQLite storage.")
    p.add_argument("--host", help="bind address (default 127.0.0.1; env ENCBILAT_HOST)")
    p.add_argument("--port", type=int, help="TCP port (default 8000; env ENCBILAT_PORT)")
    p.add_argument("--db", dest="db_path", type=Path,
                   help="SQLite file (default ./encbilat.db; env ENCBILAT_DB_PATH)")
    p.add_argument("--config", type=Path, help="TOML or JSON settings file "
                   "(env ENCBILAT_CONFIG)")
    p.add_argument("--recovery-dir", type=Path,
                   help="where nodes leave recovery files (default: recovery/ next to "
                   "the database)")
    p.add_argument("--workers", dest="batch_workers", type=int,
                   help="parallel batch-trial processes (default 1)")
    p.add_argument("--web-dir", type=Path, help="console static files (default web/dist "
                   "or web/)")
    p.add_argument("--forwarded-allow-ips", help="comma-separated proxy addresses whose "
                   "X-Forwarded-* headers are trusted (default: none)")
    p.add_argument("--data-dir", type=Path, help="directory of trajectory CSVs runs may "
                   "name (default: none, uploads only)")
    p.add_argument("--log-level", choices=("critical", "error", "warning", "info", "debug"),
                   help="uvicorn log level (default info)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat serve`` until SIGINT/SIGTERM; returns the exit code."""
    import uvicorn


    args = build_parser().parse_args(argv)
    # Everything the server creates (database, WAL, node dirs, configs, logs, recovery
    # files) is owner-only; explicit modes below cover the files that matter most.
    os.umask(0o077)
    overrides: dict[str, Any] = {k: v for k, v in vars(args).items()
                                 if v is not None and k != "config"}
    settings = load_settings(args.config, **overrides)
    app = create_app(settings)
    # Forwarded headers only from configured proxies: uvicorn's own default trusts
    # X-Forwarded-For from 127.0.0.1, i.e. from every local user.
    trusted = settings.forwarded_allow_ips
    config = uvicorn.Config(app, host=settings.host, port=settings.port,
                            log_level=settings.log_level, lifespan="on",
                            timeout_graceful_shutdown=5, ws_max_size=1 << 20,
                            proxy_headers=bool(trusted), forwarded_allow_ips=trusted or "")
    server = uvicorn.Server(config)
    server.run()  # installs SIGINT/SIGTERM handlers; the lifespan stops the trials
    return 0 if server.started else 1
