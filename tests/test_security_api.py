"""Attack matrix against a real lab server (uvicorn subprocess, real trial backend).

Each test is one class of attack from the hostile review of main (issue 11): the auth
matrix generated from the OpenAPI document, duration bypasses, server-side file paths,
plant-model validation, oversized (chunked) bodies, cross-site WebSockets, forwarded
headers and the login limiter. Real-time nodes, the scene port and the secret scan are
in ``tests/test_security_realtime.py``; forged UDP packets in
``tests/test_security_link.py``.
"""

from __future__ import annotations

import json
import os
import re
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.exceptions
import websockets.sync.client
from test_server_fakes import LabServer, wait_for, wait_run

REAL_BACKEND = "server.trials:EncbilatTrialBackend"
VALID_COEFFS = {
    "yaw": {"a_c": 0.06, "b_c": 0.01, "a_f": 0.015, "b_f": 40.0, "c_f": 0.0, "d_f": 0.0},
    "pitch": {"a_g": 0.05, "b_g": 1.0, "c_g": -1.5708, "a_f": 0.005, "b_f": 50.0, "c_f": 0.0,
              "d_f": 0.01, "e_f": 0.0},
}
PLAIN = {"scenario": "free-motion", "mode": "plain", "period_s": 0.02}
CSV_OK = "t,theta\n0,0\n0.5,10\n1.0,20\n"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("data")
    (d / "ramp.csv").write_text(CSV_OK)
    (d / "locked.csv").write_text(CSV_OK)
    (d / "locked.csv").chmod(0)
    (d / "dir.csv").mkdir()
    os.mkfifo(d / "fifo.csv")  # exists, and reading it would block the server
    (d / "escape.csv").symlink_to("/etc/passwd")
    return d


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Iterator[LabServer]:
    env = {"ENCBILAT_DATA_DIR": str(data_dir), "ENCBILAT_MAX_DURATION_S": "60",
           "ENCBILAT_REALTIME_MAX_DURATION_S": "30", "ENCBILAT_MAX_UPLOAD_BYTES": "4096",
           "ENCBILAT_VISER_ENABLED": "false", "ENCBILAT_LOGIN_MAX_FAILURES": "3",
           "ENCBILAT_LOGIN_WINDOW_S": "60"}
    server = LabServer(tmp_path_factory.mktemp("sec"), backend=REAL_BACKEND, env=env).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def tokens(lab: LabServer) -> dict[str, str]:
    return {"viewer": lab.make_token("viewer", "v"), "operator": lab.make_token("operator", "o"),
            "admin": str(lab.admin_token)}


@pytest.fixture(scope="module")
def op(lab: LabServer, tokens: dict[str, str]) -> Iterator[httpx.Client]:
    with lab.client(tokens["operator"]) as c:
        yield c


# -- the auth matrix, generated from the OpenAPI document ----------------------------------

ROLE_ORDER = (None, "viewer", "operator", "admin")
PUBLIC = {("GET", "/api/v1/health"), ("POST", "/api/v1/auth/login")}
ANY_SESSION = {("GET", "/api/v1/auth/me"), ("POST", "/api/v1/auth/logout")}


def required_role(method: str, path: str) -> str | None:
    """The least role each operation must demand: reads need a viewer, writes an
    operator, token management and deleting runs an admin; login and health are open.
    3D replays of archived runs are read-only (no safety control, no effect on a running
    trial): opening, moving and closing one needs a viewer (docs/server.md)."""
    if (method, path) in PUBLIC:
        return None
    if path.startswith("/api/v1/replays/") or path == "/api/v1/runs/{run_id}/replay":
        return "viewer"
    if (method, path) in ANY_SESSION:
        return "viewer"
    if path.startswith("/api/v1/tokens"):
        return "admin"
    if method == "DELETE" and path.startswith("/api/v1/runs/"):
        return "admin"
    return "viewer" if method in ("GET", "HEAD") else "operator"


def _operations(lab: LabServer) -> list[tuple[str, str]]:
    doc = httpx.get(lab.url + "/openapi.json").json()
    ops = []
    for path, item in doc["paths"].items():
        for method in item:
            if method.upper() in ("GET", "POST", "PUT", "PATCH", "DELETE"):
                ops.append((method.upper(), path))
    return sorted(ops)


def test_auth_matrix_from_openapi(lab: LabServer, tokens: dict[str, str]) -> None:
    ops = _operations(lab)
    assert len(ops) >= 30, ops  # the whole API is in the document
    creds: dict[str | None, dict[str, str]] = {
        None: {}, "garbage": {"Authorization": "Bearer ebt_" + "A" * 43},
        "malformed": {"Authorization": "Basic dXNlcjpwdw=="},
        **{r: {"Authorization": f"Bearer {tokens[r]}"} for r in ("viewer", "operator", "admin")}}
    failures = []
    with httpx.Client(base_url=lab.url, timeout=30) as c:
        for method, path in ops:
            url = re.sub(r"\{[^}]+\}", "999999", path)  # no such id: nothing is destroyed
            need = required_role(method, path)
            for who, headers in creds.items():
                body = {} if method in ("POST", "PUT", "PATCH") else None
                if path == "/api/v1/safety/estop":
                    body = None
                r = c.request(method, url, headers=headers, json=body)
                if need is None:
                    ok = r.status_code not in (401, 403)
                elif who in (None, "garbage", "malformed"):
                    ok = r.status_code == 401
                elif ROLE_ORDER.index(who) < ROLE_ORDER.index(need):
                    ok = r.status_code == 403
                else:
                    ok = r.status_code not in (401, 403)
                if not ok:
                    failures.append((method, path, who, r.status_code, r.text[:120]))
                if who in ("operator", "admin") and path == "/api/v1/safety/estop":
                    c.post("/api/v1/safety/resume", headers=headers)
    assert not failures, failures
    assert httpx.get(lab.url + "/api/v1/safety", headers=creds["viewer"]).json()[
        "safety"] == "normal"


# -- durations --------------------------------------------------------------------------------


@pytest.mark.parametrize(("body", "field"), [
    ({"duration_s": 1e9}, "duration_s"),
    ({"overrides": {"duration_s": 1e9}}, "overrides.duration_s"),
    ({"overrides": {"duration_s": 61}}, "overrides.duration_s"),
    ({"overrides": {"push_hold_s": 1e6}}, "overrides.push_hold_s"),
    ({"overrides": {"move_s": 1e6}}, "overrides.move_s"),
    ({"scenario": "ident-velocity"}, "duration_s"),  # its preset runs 120 s > 60 s
    ({"kind": "realtime", "overrides": {"duration_s": 31}}, "overrides.duration_s"),
    ({"kind": "realtime", "duration_s": 31}, "duration_s"),
])
def test_duration_bypasses_refused(op: httpx.Client, body: dict[str, Any], field: str) -> None:
    before = op.get("/runs").json()["total"]
    r = op.post("/runs", json={**PLAIN, **body})
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(field + ":"), r.text
    assert "max_duration_s" in r.json()["detail"]
    assert op.get("/runs").json()["total"] == before  # nothing stored, nothing queued


def test_duration_override_is_the_stored_and_run_duration(op: httpx.Client) -> None:
    run = op.post("/runs", json={**PLAIN, "overrides": {"duration_s": 0.4}})
    assert run.status_code == 201, run.text
    assert run.json()["duration_s"] == 0.4  # never 0.0
    done = wait_run(op, run.json()["id"])
    assert done["status"] == "completed" and done["n_samples"] == 20


def test_cli_caps_duration_unless_allow_long(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "encbilat.cli", "trial", "--scenario", "free-motion",
           "--mode", "plain", "--quiet", "--json"]
    for extra in (["--duration", "10000"], ["--set", "duration_s=1e9"],
                  ["--set", "push_hold_s=5000"]):
        res = subprocess.run(cmd + extra, capture_output=True, text=True, timeout=60,
                             cwd=tmp_path)
        assert res.returncode == 2, (extra, res.stdout, res.stderr)
        assert "--allow-long" in res.stderr
    ok = subprocess.run([*cmd, "--duration", "0.2", "--allow-long", "--f-model", "true"],
                        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)


# -- server-side file paths --------------------------------------------------------------------


def test_csv_path_override_refused_without_revealing_files(op: httpx.Client) -> None:
    answers = set()
    for path in ("/etc/passwd", "/etc/shadow", "/no/such/file.csv", "relative.csv"):
        r = op.post("/runs", json={**PLAIN, "overrides": {"trajectory": "csv",
                                                             "csv_path": path}})
        assert r.status_code == 422, r.text
        assert "server-side file paths are not accepted" in r.text
        answers.add(r.text.replace(path, "<p>"))
    assert len(answers) == 1  # the same answer, whatever the path
    r = op.post("/runs", json={**PLAIN, "overrides": {"trajectory": "csv"}})
    assert r.status_code == 422 and "trajectory_id" in r.json()["detail"]


def test_trajectory_file_outside_allow_list_refused_uniformly(op: httpx.Client) -> None:
    # Existing-but-unreadable, missing, a directory, a symlink out of data_dir, and
    # path tricks: one and the same refusal (only the echoed name differs).
    names = ["missing.csv", "escape.csv", "dir.csv", "fifo.csv"]
    if os.geteuid() != 0:  # root reads a 0000 file anyway
        names.append("locked.csv")
    texts = set()
    for name in names:
        r = op.post("/runs", json={**PLAIN, "trajectory_file": name})
        assert r.status_code == 422, (name, r.text)
        texts.add(r.json()["detail"].replace(repr(name), "<n>"))
    assert len(texts) == 1, texts
    for name in ("../etc/passwd", "/etc/passwd", "sub/../ramp.csv", "ramp.csv\x00"):
        r = op.post("/runs", json={**PLAIN, "trajectory_file": name})
        assert r.status_code == 422 and "trajectory_file" in r.text, (name, r.text)


def test_trajectory_from_data_dir_and_upload_drive_the_leader(op: httpx.Client,
                                                              tokens: dict[str, str],
                                                              lab: LabServer) -> None:
    r = op.post("/runs", json={**PLAIN, "duration_s": 1.0, "trajectory_file": "ramp.csv"})
    assert r.status_code == 201, r.text
    run = wait_run(op, r.json()["id"])
    assert run["status"] == "completed"
    assert run["config"]["trajectory_source"]["data_dir"] == "ramp.csv"
    assert "csv_path" not in run["config"]["overrides"]
    up = op.post("/trajectories", params={"name": "ramp"}, content=CSV_OK,
                 headers={"Content-Type": "text/csv"})
    assert up.status_code == 201, up.text
    assert up.json()["n_rows"] == 3 and up.json()["t_end_s"] == 1.0
    tid = up.json()["id"]
    with lab.client(tokens["viewer"]) as viewer:
        assert viewer.post("/trajectories", content=CSV_OK).status_code == 403
        assert viewer.get(f"/trajectories/{tid}/csv").text.startswith("t,theta,push\n")
    r2 = op.post("/runs", json={**PLAIN, "duration_s": 1.0, "trajectory_id": tid})
    assert r2.status_code == 201, r2.text
    run2 = wait_run(op, r2.json()["id"])
    assert run2["status"] == "completed"
    # Both trajectories are the same ramp (0 → 20° over 1 s): the same leader motion.
    a = op.get(f"/runs/{run['id']}/samples", params={"columns": "theta_l_yaw"}).json()["rows"]
    b = op.get(f"/runs/{run2['id']}/samples", params={"columns": "theta_l_yaw"}).json()["rows"]
    assert a == b and max(row[1] for row in a) > 0.05  # the leader followed the CSV
    assert op.post("/runs", json={**PLAIN, "trajectory_id": 999999}).status_code == 422


@pytest.mark.parametrize(("csv_text", "needle"), [
    ("t,theta\n0,0\n", "at least 2 rows"),
    ("time,angle\n0,0\n1,1\n", "header"),
    ("t,theta\n0,0\n0,1\n", "strictly increasing"),
    ("t,theta\n0,0\n1,nan\n", "finite"),
    ("t,theta\n0,0\n1,1e9\n", "360"),
    ("t,theta\n0,0\n1000,1\n", "outside"),
    ("t,theta\n0,0\n1,x\n", "numbers"),
    ("t,theta\n0,0,5\n1,1\n", "expected 2 values"),
])
def test_bad_uploads_refused(op: httpx.Client, csv_text: str, needle: str) -> None:
    r = op.post("/trajectories", content=csv_text, headers={"Content-Type": "text/csv"})
    assert r.status_code == 422 and needle in r.json()["detail"], r.text


def test_oversized_bodies_get_413_declared_or_chunked(op: httpx.Client) -> None:
    big = "t,theta\n" + "".join(f"{i},0\n" for i in range(2000))  # > 4096 bytes
    r = op.post("/trajectories", content=big, headers={"Content-Type": "text/csv"})
    assert r.status_code == 413 and "max_upload_bytes" in r.text

    def chunks(data: bytes, n: int = 1000) -> Iterator[bytes]:
        for i in range(0, len(data), n):
            yield data[i:i + n]

    r = op.post("/trajectories", content=chunks(big.encode()),
                headers={"Content-Type": "text/csv"})
    assert r.request.headers.get("transfer-encoding") == "chunked"
    assert r.status_code == 413, r.text
    body = json.dumps({**PLAIN, "notes": "x" * 70_000}).encode()
    r = op.post("/runs", content=chunks(body), headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.text
    # A small chunked body still works.
    r = op.post("/runs", content=chunks(json.dumps({**PLAIN, "duration_s": 0.2}).encode()),
                headers={"Content-Type": "application/json"})
    assert r.status_code == 201, r.text


# -- plant models ------------------------------------------------------------------------------


def _coeffs(**patch: Any) -> dict[str, Any]:
    c = json.loads(json.dumps(VALID_COEFFS))
    for key, v in patch.items():
        joint, name = key.split("__")
        if v is None:
            c[joint].pop(name)
        else:
            c[joint][name] = v
    return c


@pytest.mark.parametrize(("coeffs", "loc"), [
    (_coeffs(yaw__a_c=float("nan")), ["body", "coefficients", "yaw", "a_c"]),
    (_coeffs(pitch__b_f=float("inf")), ["body", "coefficients", "pitch", "b_f"]),
    (_coeffs(yaw__d_f=None), ["body", "coefficients", "yaw", "d_f"]),
    (_coeffs(pitch__a_g=1e6), ["body", "coefficients", "pitch", "a_g"]),
    ({"yaw": VALID_COEFFS["yaw"]}, ["body", "coefficients", "pitch"]),
    ({**VALID_COEFFS, "roll": VALID_COEFFS["yaw"]}, ["body", "coefficients", "roll"]),
    (_coeffs(yaw__zz=1.0), ["body", "coefficients", "yaw", "zz"]),
])
def test_model_validation_names_the_field(op: httpx.Client, coeffs: dict[str, Any],
                                          loc: list[str]) -> None:
    before = len(op.get("/models").json())
    raw = json.dumps({"name": "bad", "coefficients": coeffs, "make_default": True})
    r = op.post("/models", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert loc in [e["loc"] for e in r.json()["detail"]], r.json()
    assert len(op.get("/models").json()) == before
    assert op.get("/models/default").json()["model"] is None


def test_invalid_stored_model_cannot_become_default(lab: LabServer, op: httpx.Client) -> None:
    good = op.post("/models", json={"name": "good", "coefficients": VALID_COEFFS})
    assert good.status_code == 201, good.text
    # A row written before validation existed (incomplete, like main accepted).
    with sqlite3.connect(lab.db) as conn:
        cur = conn.execute(
            "INSERT INTO plant_models (created, name, coefficients, is_default, notes, "
            "operator) VALUES ('2026-01-01', 'legacy', ?, 0, '', 'x')",
            [json.dumps({"yaw": {"a_c": 0.01}})])
        legacy = cur.lastrowid
    r = op.post(f"/models/{legacy}/default")
    assert r.status_code == 422 and "coefficients.yaw" in r.json()["detail"], r.text
    assert op.get("/models/default").json()["model"] is None
    assert op.post(f"/models/{good.json()['id']}/default").status_code == 200
    run = wait_run(op, op.post("/runs", json={**PLAIN, "duration_s": 0.2}).json()["id"])
    assert run["status"] == "completed", run  # the default model really runs
    assert run["config"]["plant_model"]["id"] == good.json()["id"]
    op.delete("/models/default")


def test_token_last_used_is_recorded(lab: LabServer) -> None:
    tok = lab.make_token("viewer", "last-used")
    with lab.client(lab.admin_token) as admin:
        row = next(t for t in admin.get("/tokens").json() if t["name"] == "last-used")
        assert row["last_used"] is None
        with lab.client(tok) as v:
            assert v.get("/runs").status_code == 200
        got = wait_for(lambda: next(t for t in admin.get("/tokens").json()
                                    if t["name"] == "last-used")["last_used"], timeout=10)
    assert got.startswith("20")


# -- WebSocket Origin ---------------------------------------------------------------------------


def test_live_websocket_refuses_foreign_origins(lab: LabServer, tokens: dict[str, str]) -> None:
    url = lab.url.replace("http://", "ws://") + "/api/v1/live"
    auth = {"Authorization": f"Bearer {tokens['viewer']}"}
    host = lab.url.removeprefix("http://")
    for origin in ("https://evil.example", "http://127.0.0.1.evil.example", "null",
                   f"http://{host}.evil", f"file://{host}"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            websockets.sync.client.connect(url, additional_headers={**auth, "Origin": origin},
                                           open_timeout=10)
        assert info.value.response.status_code == 403, origin
    for headers in ({**auth, "Origin": lab.url}, auth):  # own origin; a script
        with websockets.sync.client.connect(url, additional_headers=headers,
                                            open_timeout=10) as ws:
            assert "safety" in json.loads(ws.recv(timeout=10))
    with pytest.raises(websockets.exceptions.InvalidStatus):  # origin fine, no token
        websockets.sync.client.connect(url, additional_headers={"Origin": lab.url})


# -- forwarded headers and the login limiter ----------------------------------------------------


def _login(lab: LabServer, token: str, headers: dict[str, str] | None = None) -> int:
    r = httpx.post(lab.url + "/api/v1/auth/login", json={"token": token},
                   headers=headers or {}, timeout=30)
    return r.status_code


SYSTEM_PYTHON = "/usr/bin/python3"  # readable by every user (the venv may not be)
OTHER_USER_CLIENT = """
import json, sys, urllib.error, urllib.request
codes = []
for _ in range(8):
    req = urllib.request.Request(sys.argv[1] + "/api/v1/auth/login", method="POST",
                                 data=json.dumps({"token": "ebt_" + "C" * 43}).encode(),
                                 headers={"Content-Type": "application/json"})
    try:
        codes.append(urllib.request.urlopen(req, timeout=30).status)
    except urllib.error.HTTPError as exc:
        codes.append(exc.code)
print(",".join(map(str, codes)))
"""


@pytest.mark.skipif(os.geteuid() != 0 or not os.access(SYSTEM_PYTHON, os.X_OK),
                    reason="needs root (to act as a second local user) and a system python")
def test_one_local_user_cannot_lock_out_another(lab: LabServer) -> None:
    # Another local user (nobody) fails many logins; our user (root) still logs in,
    # although both come from 127.0.0.1 (main locked every console user out).
    res = subprocess.run([SYSTEM_PYTHON, "-I", "-c", OTHER_USER_CLIENT, lab.url], user=65534,
                         group=65534, extra_groups=[], capture_output=True, text=True,
                         timeout=120, cwd="/", env={"PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    codes = [int(c) for c in res.stdout.strip().split(",")]
    assert codes[:3] == [401] * 3 and set(codes[3:]) == {429}, codes
    assert _login(lab, str(lab.admin_token)) == 200
    sources = wait_for(lambda: {json.loads(r[0]).get("source") for r in _audit(lab, "auth.%")}
                       >= {"uid:65534", f"uid:{os.geteuid()}"}, timeout=10)
    assert sources


def _audit(lab: LabServer, action: str) -> list[tuple[str]]:
    with sqlite3.connect(lab.db) as conn:
        return list(conn.execute("SELECT detail FROM audit WHERE action LIKE ? ORDER BY id",
                                 [action]))


def test_limiter_ignores_spoofed_forwarded_headers(lab: LabServer,
                                                   tokens: dict[str, str]) -> None:
    bad = "ebt_" + "B" * 43
    codes = [_login(lab, bad, {"X-Forwarded-For": f"10.9.{i}.1",
                               "X-Real-IP": f"10.8.{i}.1", "Forwarded": f"for=10.7.{i}.1"})
             for i in range(6)]
    assert codes[:3] == [401, 401, 401] and codes[3:] == [429, 429, 429], codes
    rows = wait_for(lambda: [json.loads(r[0]) for r in _audit(lab, "auth.fail")
                             if "10.9" not in r[0] and '"uid:65534"' not in r[0]][-3:])
    assert len(rows) == 3 and all(r["client"] == "127.0.0.1" for r in rows), rows
    assert not any("10.9." in r[0] or "10.8." in r[0] for r in _audit(lab, "auth.%"))
    # The same local user is now backed off, also with a valid token...
    assert _login(lab, tokens["viewer"]) == 429


@pytest.fixture()
def proxied_lab(tmp_path: Path) -> Iterator[LabServer]:
    env = {"ENCBILAT_FORWARDED_ALLOW_IPS": "127.0.0.1", "ENCBILAT_VISER_ENABLED": "false",
           "ENCBILAT_LOGIN_MAX_FAILURES": "3", "ENCBILAT_REALTIME_ENABLED": "false"}
    server = LabServer(tmp_path, env=env).start()
    try:
        yield server
    finally:
        server.stop()


def test_trusted_proxy_per_client_backoff(proxied_lab: LabServer) -> None:
    lab = proxied_lab
    good = str(lab.admin_token)
    bad = "ebt_" + "D" * 43
    attacker = {"X-Forwarded-For": "203.0.113.7"}
    codes = [_login(lab, bad, attacker) for _ in range(5)]
    assert codes == [401, 401, 401, 429, 429], codes
    assert _login(lab, good, attacker) == 429  # the attacker's source waits
    # Another client behind the same (trusted) proxy is not locked out.
    assert _login(lab, good, {"X-Forwarded-For": "198.51.100.2"}) == 200
    clients = wait_for(lambda: (lambda c: c if len(c) >= 4 else None)(
        [json.loads(r[0])["client"] for r in _audit(lab, "auth.%")]), timeout=10)
    assert clients[:3] == ["203.0.113.7"] * 3 and clients[-1] == "198.51.100.2"
