"""Migrations: from empty and from each previous version reach the same schema."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import sqlite_utils

import migrations
from server.storage import Storage


def schema(db: sqlite_utils.Database) -> list[tuple[str, str, str]]:
    return sorted((r[0], r[1], r[2] or "") for r in db.execute(
        "SELECT type, name, sql FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'"))


def test_names_are_ordered_and_unique() -> None:
    names = migrations.MIGRATION_NAMES
    assert names == sorted(names) and len(set(names)) == len(names)
    assert names[0] == "0001_initial"


def test_from_empty_reaches_latest_and_is_recorded(tmp_path: Path) -> None:
    db = sqlite_utils.Database(tmp_path / "a.db")
    assert migrations.schema_version(db) is None
    migrations.apply(db)
    assert migrations.applied(db) == migrations.MIGRATION_NAMES
    assert migrations.pending(db) == []
    assert {"runs", "sample_chunks", "events", "keys", "plant_models", "tokens", "audit",
            "sessions", "app_state", "_sqlite_migrations"} <= set(db.table_names())
    assert "incomplete_reason" in db["runs"].columns_dict
    # 0004_security: uploaded trajectories replace server-side CSV paths
    assert {"id", "name", "sha256", "n_rows", "t_end_s", "csv"} <= set(
        db["trajectories"].columns_dict)
    # 0005_console: the run list's filter/sort columns are indexed
    indexed = {tuple(ix.columns) for ix in db["runs"].indexes}
    assert {("scenario",), ("kind",), ("mode",), ("key_group",), ("started",)} <= indexed
    # applying again is a no-op
    before = schema(db)
    migrations.apply(db)
    assert schema(db) == before


@pytest.mark.parametrize("stop_before", migrations.MIGRATION_NAMES[1:])
def test_upgrade_from_previous_version(tmp_path: Path, stop_before: str) -> None:
    old = sqlite_utils.Database(tmp_path / "old.db")
    migrations.apply(old, stop_before=stop_before)
    assert stop_before in migrations.pending(old)
    # data written under the old schema survives the upgrade
    old["runs"].insert({"created": "2026-01-01T00:00:00", "status": "completed",
                        "kind": "batch", "scenario": "free-motion", "mode": "plain",
                        "tags": '["a"]'})
    migrations.apply(old)
    fresh = sqlite_utils.Database(tmp_path / "fresh.db")
    migrations.apply(fresh)
    assert schema(old) == schema(fresh)
    assert migrations.applied(old) == migrations.applied(fresh)
    row = next(old["runs"].rows)
    assert row["scenario"] == "free-motion" and row["tags"] == '["a"]'


def test_failed_migration_rolls_back(tmp_path: Path) -> None:
    db = sqlite_utils.Database(tmp_path / "x.db")
    m = migrations.Migrations("broken")

    @m(name="0001_half")
    def _half(db: sqlite_utils.Database) -> None:
        db["half"].create({"id": int}, pk="id")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        m.apply(db)
    assert "half" not in db.table_names()
    assert m.pending(db)[0].name == "0001_half"


def test_storage_open_applies_migrations_and_wal(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with Storage(path):
        pass
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    names = [r[0] for r in conn.execute("SELECT name FROM _sqlite_migrations ORDER BY id")]
    assert names == migrations.MIGRATION_NAMES


def test_0003_outcomes_and_run_keys(tmp_path: Path) -> None:
    db = sqlite_utils.Database(tmp_path / "o.db")
    migrations.apply(db)
    cols = db["runs"].columns_dict
    assert {"outcome", "preflight", "forced"} <= set(cols)
    idx = {tuple(i.columns) for i in db["keys"].indexes}
    assert ("run_id", "node") in idx
    assert ("run_id", "step0") in {tuple(i.columns) for i in db["sample_chunks"].indexes}
    assert ("outcome",) in {tuple(i.columns) for i in db["runs"].indexes}
def test_sweeps_migration_links_runs_to_sweeps(tmp_path: Path) -> None:
    db = sqlite_utils.Database(tmp_path / "s.db")
    migrations.apply(db, stop_before="0006_sweeps")
    db["runs"].insert({"created": "2026-01-01T00:00:00", "status": "completed",
                       "kind": "batch", "scenario": "free-motion", "mode": "plain"})
    migrations.apply(db)
    assert {"id", "base", "grid", "combine", "points", "cancelled"} <= set(
        db["sweeps"].columns_dict)
    assert {"sweep_id", "sweep_index"} <= set(db["runs"].columns_dict)
    old = next(db["runs"].rows)
    assert old["sweep_id"] is None and old["sweep_index"] is None  # runs before sweeps
    assert any(ix.columns == ["sweep_id", "sweep_index"] for ix in db["runs"].indexes)
    sid = db["sweeps"].insert({"created": "x", "base": "{}", "grid": "{}",
                               "combine": "zip", "points": "[]"}).last_pk
    assert db["sweeps"].get(sid)["tags"] == "[]" and db["sweeps"].get(sid)["name"] == ""
