"""Tokens, roles, sessions, CSRF, the login limiter and ``encbilat token``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server import auth
from server.app import create_app
from server.auth import LoginLimiter, hash_token, role_allows
from server.cli_token import main as token_main
from server.settings import Settings
from server.storage import Storage

sys.path.insert(0, str(Path(__file__).parent))
from test_server_fakes import FAKE_BACKEND


def test_tokens_are_random_and_only_hashes_are_stored(tmp_path: Path) -> None:
    with Storage(tmp_path / "a.db") as st:
        tid, tok = st.write(lambda db: auth.create_token(db, role="viewer", name="v",
                                                         created_by="t"))
        _, tok2 = st.write(lambda db: auth.create_token(db, role="viewer", name="v",
                                                        created_by="t"))
        assert tok != tok2 and len(tok) >= 40
        with st.reader() as db:
            stored = [r["token_hash"] for r in db["tokens"].rows]
            assert hash_token(tok) in stored and tok not in stored
            assert "token_hash" not in auth.list_tokens(db)[0]
            p = auth.verify_token(db, tok)
            assert p is not None and p.role == "viewer" and tok not in repr(p)
            assert auth.verify_token(db, tok + "x") is None
            assert auth.verify_token(db, "not-a-token") is None
        assert st.write(lambda db: auth.revoke_token(db, tid))
        assert not st.write(lambda db: auth.revoke_token(db, tid))
        with st.reader() as db:
            assert auth.verify_token(db, tok) is None


def test_bad_role_and_name() -> None:
    with pytest.raises(ValueError, match="unknown role 'root'"):
        role_allows("admin", "root")
    assert role_allows("operator", "viewer") and not role_allows("operator", "admin")
    assert not role_allows("nobody", "viewer")


def test_sessions_expire_and_die_with_their_token(tmp_path: Path) -> None:
    with Storage(tmp_path / "s.db") as st:
        tid, _ = st.write(lambda db: auth.create_token(db, role="operator", name="o",
                                                       created_by="t"))
        sec = st.write(lambda db: auth.create_session(db, token_id=tid, ttl_s=60))
        old = st.write(lambda db: auth.create_session(db, token_id=tid, ttl_s=-1))
        with st.reader() as db:
            assert auth.verify_session(db, sec).role == "operator"
            assert auth.verify_session(db, old) is None
            assert sec not in [r["session_hash"] for r in db["sessions"].rows]
        st.write(lambda db: auth.revoke_token(db, tid))
        with st.reader() as db:
            assert auth.verify_session(db, sec) is None


def test_login_limiter_window() -> None:
    lim = LoginLimiter(max_failures=3, window_s=100)
    for _ in range(3):
        assert lim.retry_after("ip") == 0
        lim.failure("ip")
    assert 99 < lim.retry_after("ip") <= 100
    assert lim.retry_after("other") == 0
    lim.success("ip")
    assert lim.retry_after("ip") == 0


def test_token_cli_create_list_revoke(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "cli.db"
    assert token_main(["create", "--role", "operator", "--name", "alice", "--db", str(db),
                       "--json"]) == 0
    created = json.loads(capsys.readouterr().out)
    assert created["role"] == "operator" and created["token"].startswith("ebt_")
    assert token_main(["list", "--db", str(db), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [(r["id"], r["name"], r["revoked"]) for r in listed] == [(created["id"], "alice",
                                                                    None)]
    assert created["token"] not in json.dumps(listed)
    assert token_main(["revoke", str(created["id"]), "--db", str(db)]) == 0
    assert token_main(["revoke", str(created["id"]), "--db", str(db)]) == 1
    with pytest.raises(SystemExit):
        token_main(["create", "--role", "root", "--db", str(db)])


@pytest.fixture
def app_client(tmp_path: Path):
    s = Settings(db_path=tmp_path / "app.db", recovery_dir=tmp_path / "rec",
                 trial_backend=FAKE_BACKEND, login_max_failures=3, login_window_s=300)
    with TestClient(create_app(s)) as c:
        yield c


def _admin(app_client: TestClient) -> str:
    st = app_client.app.state.ctx.storage
    _, tok = st.write(lambda db: auth.create_token(db, role="operator", name="op",
                                                   created_by="t"))
    return tok


def test_cookie_session_needs_csrf_for_mutations(app_client: TestClient) -> None:
    tok = _admin(app_client)
    r = app_client.post("/api/v1/auth/login", json={"token": tok})
    assert r.status_code == 200
    csrf = r.json()["csrf_token"]
    assert tok not in r.text
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert app_client.get("/api/v1/runs").status_code == 200
    me = app_client.get("/api/v1/auth/me").json()
    assert me["role"] == "operator" and me["csrf_token"] == csrf
    r = app_client.post("/api/v1/safety/estop")
    assert r.status_code == 403 and "X-CSRF-Token" in r.json()["detail"]
    r = app_client.post("/api/v1/safety/estop", headers={"X-CSRF-Token": "0" * 64})
    assert r.status_code == 403
    r = app_client.post("/api/v1/safety/estop", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and r.json()["safety"] == "estop"
    assert app_client.post("/api/v1/auth/logout",
                           headers={"X-CSRF-Token": csrf}).status_code == 200
    app_client.cookies.clear()
    assert app_client.get("/api/v1/runs").status_code == 401


def test_failed_logins_are_rate_limited(app_client: TestClient) -> None:
    tok = _admin(app_client)
    for _ in range(3):
        r = app_client.post("/api/v1/auth/login", json={"token": "ebt_wrong"})
        assert r.status_code == 401
    r = app_client.post("/api/v1/auth/login", json={"token": tok})
    assert r.status_code == 429 and "too many failed logins" in r.json()["detail"]
    assert int(r.headers["retry-after"]) > 0
