"""The lab server's database schema, as an ordered history of migrations.

We use sqlite-utils 4's built-in :class:`sqlite_utils.migrations.Migrations` rather than
numbered SQL files because (a) each migration runs inside ``db.atomic()`` together with
the row that records it in ``_sqlite_migrations``, so a failing migration leaves no
half-applied schema; (b) migrations are Python, so a later one can use sqlite-utils'
``table.transform()`` (SQLite's ``ALTER TABLE`` cannot drop or retype columns);
(c) it is the same library the storage layer already uses, with no extra runner.

Rules: never edit a migration that has shipped; append a new one. Every migration is
tested from an empty database and from the previous version
(``tests/test_migrations_schema.py``).

Example::

    >>> import sqlite_utils
    >>> from migrations import apply, pending
    >>> db = sqlite_utils.Database(memory=True)
    >>> apply(db)
    >>> pending(db)
    []
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sqlite_utils.migrations import Migrations

if TYPE_CHECKING:
    from sqlite_utils import Database

__all__ = ["MIGRATIONS", "MIGRATION_NAMES", "applied", "apply", "pending", "schema_version"]

MIGRATIONS = Migrations("encbilat")


@MIGRATIONS(name="0001_initial")
def _m0001_initial(db: Database) -> None:
    """Runs, sample chunks, events, keys, plant models, tokens, audit."""
    db["runs"].create(
        {
            "id": int,
            "created": str,
            "started": str,
            "ended": str,
            "status": str,  # queued|running|completed|stopped|failed|aborted|cancelled
            "kind": str,  # batch|realtime
            "scenario": str,
            "mode": str,
            "key_group": str,
            "period_s": float,
            "duration_s": float,
            "config": str,  # JSON
            "metrics": str,  # JSON
            "operator": str,
            "tags": str,  # JSON list
            "notes": str,
            "fault_summary": str,
            "progress": float,
            "n_samples": int,
            "sample_columns": str,  # JSON list
        },
        pk="id",
        not_null={"created", "status", "kind", "scenario", "mode"},
        defaults={"tags": "[]", "notes": "", "progress": 0.0, "n_samples": 0},
    )
    # Column chunks, not rows: measured for 30 000 steps x 23 columns, rows took 1.0 s to
    # write / 0.20 s to read (7.2 MB); 500-row float64 chunks 0.023 s / 0.019 s (5.5 MB).
    db["sample_chunks"].create(
        {
            "run_id": int,
            "chunk": int,
            "step0": int,
            "n": int,
            "t0": float,
            "t1": float,
            "columns": str,  # JSON list, same order as the array's columns
            "data": bytes,  # little-endian float64, C order, shape (n, len(columns))
        },
        pk=("run_id", "chunk"),
        foreign_keys=[("run_id", "runs", "id")],
    )
    db["events"].create(
        {
            "id": int,
            "run_id": int,
            "step": int,
            "t": float,
            "kind": str,
            "detail": str,  # JSON
            "created": str,
        },
        pk="id",
    )
    db["events"].create_index(["run_id", "step"])
    db["keys"].create(
        {
            "id": int,
            "run_id": int,
            "node": str,
            "epoch": int,
            "key_group": str,
            "fingerprint": str,  # of the PUBLIC key only; secrets never reach the database
            "created": str,
            "retired": str,
        },
        pk="id",
    )
    db["keys"].create_index(["node", "epoch"])
    db["plant_models"].create(
        {
            "id": int,
            "created": str,
            "name": str,
            "coefficients": str,  # JSON
            "ident_run_id": int,
            "is_default": int,
            "notes": str,
            "operator": str,
        },
        pk="id",
        defaults={"is_default": 0, "notes": ""},
    )
    db["tokens"].create(
        {
            "id": int,
            "name": str,
            "role": str,
            "token_hash": str,  # SHA-256 hex of the token; the token itself is never stored
            "created": str,
            "created_by": str,
            "last_used": str,
            "revoked": str,
        },
        pk="id",
        not_null={"role", "token_hash", "created"},
    )
    db["tokens"].create_index(["token_hash"], unique=True)
    db["audit"].create(
        {"id": int, "at": str, "actor": str, "action": str, "target": str, "detail": str},
        pk="id",
    )


@MIGRATIONS(name="0002_sessions_state")
def _m0002_sessions_state(db: Database) -> None:
    """Console sessions, server key/value state, an incomplete-reason column, indexes."""
    db["sessions"].create(
        {
            "id": int,
            "session_hash": str,  # SHA-256 hex of the cookie value
            "token_id": int,
            "created": str,
            "expires": str,
        },
        pk="id",
        foreign_keys=[("token_id", "tokens", "id")],
    )
    db["sessions"].create_index(["session_hash"], unique=True)
    db["app_state"].create({"key": str, "value": str}, pk="key")
    db["runs"].add_column("incomplete_reason", str)
    db["runs"].create_index(["created"])
    db["runs"].create_index(["status"])
    db["audit"].create_index(["at"])


@MIGRATIONS(name="0003_outcomes_and_run_keys")
def _m0003_outcomes_and_run_keys(db: Database) -> None:
    """Honest run outcomes, the preflight override, keys looked up by run, samples by step."""
    db["runs"].add_column("outcome", str)
    db["runs"].add_column("preflight", str)  # JSON: the crypto-cost estimate at start
    db["runs"].add_column("forced", int)  # 1: started with force=true despite preflight
    db["runs"].create_index(["outcome"])
    db["keys"].create_index(["run_id", "node"])
    db["sample_chunks"].create_index(["run_id", "step0"])


@MIGRATIONS(name="0004_security")
def _m0004_security(db: Database) -> None:
    """Uploaded trajectory CSVs (runs name them instead of server-side file paths)."""
    db["trajectories"].create(
        {
            "id": int,
            "created": str,
            "name": str,
            "operator": str,
            "sha256": str,  # of the normalized CSV text
            "n_rows": int,
            "t_end_s": float,
            "csv": str,  # normalized: header t,theta,push; θ in degrees
        },
        pk="id",
    )
    db["trajectories"].create_index(["created"])


@MIGRATIONS(name="0005_console")
def _m0005_console(db: Database) -> None:
    """Indexes for the console's server-side run list: filters and sorts over every page."""
    for cols in (["scenario"], ["kind"], ["mode"], ["key_group"], ["started"]):
        db["runs"].create_index(cols, if_not_exists=True)


@MIGRATIONS(name="0006_sweeps")
def _m0006_sweeps(db: Database) -> None:
    """Parameter sweeps: one row per sweep, its runs point back with sweep id and index."""
    db["sweeps"].create(
        {
            "id": int,
            "created": str,
            "name": str,
            "operator": str,
            "base": str,  # JSON: the base trial request (RunCreate fields)
            "grid": str,  # JSON: {field: [values...]}, in the order given
            "combine": str,  # product|zip
            "points": str,  # JSON list of {field: value}, index = runs.sweep_index
            "tags": str,  # JSON list
            "notes": str,
            "cancelled": str,  # when DELETE cancelled the points not yet run
            "cancelled_by": str,
        },
        pk="id",
        not_null={"created", "base", "grid", "combine", "points"},
        defaults={"tags": "[]", "notes": "", "name": ""},
    )
    db["sweeps"].create_index(["created"])
    db["runs"].add_column("sweep_id", int)
    db["runs"].add_column("sweep_index", int)
    db["runs"].create_index(["sweep_id", "sweep_index"])


MIGRATION_NAMES: list[str] = [m.name for m in MIGRATIONS._migrations]


def apply(db: Database, *, stop_before: str | None = None) -> None:
    """Apply every pending migration (optionally stopping before one, for tests)."""
    MIGRATIONS.apply(db, stop_before=stop_before)


def applied(db: Database) -> list[str]:
    """Names of the migrations recorded in the database, in order."""
    return [m.name for m in MIGRATIONS.applied(db)]


def pending(db: Database) -> list[str]:
    """Names of the migrations not yet applied."""
    return [m.name for m in MIGRATIONS.pending(db)]


def schema_version(db: Database) -> str | None:
    """The name of the last applied migration, or ``None`` for an empty database."""
    names = applied(db)
    return names[-1] if names else None
