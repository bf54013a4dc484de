"""REST API over a real uvicorn subprocess (fake trial backend; see test_server_fakes)."""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import threading
import time
from typing import Any

import httpx
import numpy as np
import pytest
import websockets.sync.client
from test_server_fakes import COLUMNS, FakeTrialBackend, LabServer, lab, wait_run

from server.export import csv_header

__all__ = ["lab"]  # the module-scoped server fixture


@pytest.fixture(scope="module")
def tokens(lab: LabServer) -> dict[str, str]:
    return {"viewer": lab.make_token("viewer", "v"), "operator": lab.make_token("operator", "o"),
            "admin": str(lab.admin_token)}


@pytest.fixture(scope="module")
def op(lab: LabServer, tokens: dict[str, str]):
    with lab.client(tokens["operator"]) as c:
        yield c


def start(c: httpx.Client, **body: Any) -> dict[str, Any]:
    r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain", **body})
    assert r.status_code == 201, r.text
    return r.json()


def direct(**body: Any) -> np.ndarray:
    be = FakeTrialBackend()
    cfg = be.validate({"scenario": "free-motion", "mode": "plain", "group": "ffdhe2048",
                       "seed": 0, "overrides": {}, **body})
    return be.run(cfg, progress=lambda f: None, stop=threading.Event()).data


def test_admin_token_printed_once(lab: LabServer) -> None:
    assert lab.admin_token and lab.admin_token.startswith("ebt_")
    assert sum("admin token:" in ln for ln in lab.lines) == 1


def test_batch_trial_samples_in_three_formats_match_direct_run(op: httpx.Client) -> None:
    run = wait_run(op, start(op, duration_s=3.0, tags=["acc"])["id"])
    assert run["status"] == "completed" and run["n_samples"] == 150
    assert run["metrics"]["steps"] == 150 and run["events"][0]["kind"] == "start"
    ref = direct(duration_s=3.0)
    js = op.get(f"/runs/{run['id']}/samples").json()
    assert js["columns"] == COLUMNS
    got = np.array([[np.nan if v is None else v for v in row] for row in js["rows"]])
    np.testing.assert_array_equal(got, ref)
    text = op.get(f"/runs/{run['id']}/samples", params={"format": "csv"}).text
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == csv_header(COLUMNS)  # names with units: "t [s]", ...
    np.testing.assert_array_equal(np.array(rows[1:], dtype=float), ref)
    raw = op.get(f"/runs/{run['id']}/samples", params={"format": "npz"}).content
    with np.load(io.BytesIO(raw)) as z:
        assert list(z["columns"]) == COLUMNS
        np.testing.assert_array_equal(np.column_stack([z[c] for c in COLUMNS]), ref)


def test_samples_window_and_decimation(op: httpx.Client) -> None:
    rid = wait_run(op, start(op, duration_s=4.0)["id"])["id"]
    ref = direct(duration_s=4.0)
    base = f"/runs/{rid}/samples"
    js = op.get(base, params={"t0": 1.0, "t1": 2.0, "columns": "theta_l_yaw"}).json()
    assert js["columns"] == ["t", "theta_l_yaw"]
    sel = ref[(ref[:, 0] >= 1.0) & (ref[:, 0] <= 2.0)][:, :2]
    np.testing.assert_array_equal(np.array(js["rows"]), sel)
    js = op.get(base, params={"every": 7}).json()
    np.testing.assert_array_equal(np.array(js["rows"])[:, 0], ref[::7, 0])
    js = op.get(base, params={"buckets": 10, "columns": "theta_l_yaw"}).json()
    env = np.array(js["rows"])
    assert env.shape == (20, 2)
    assert env[:, 1].max() == ref[:, 1].max() and env[:, 1].min() == ref[:, 1].min()
    r = op.get(base, params={"columns": "nope"})
    assert r.status_code == 422 and "unknown columns" in r.json()["detail"]
    r = op.get(base, params={"t0": 2, "t1": 1})
    assert r.status_code == 422 and "before t0" in r.json()["detail"]


VALID_COEFFS = {
    "yaw": {"a_c": 0.06, "b_c": 0.01, "a_f": 0.015, "b_f": 40.0, "c_f": 0.0, "d_f": 0.0},
    "pitch": {"a_g": 0.05, "b_g": 1.0, "c_g": -1.5708, "a_f": 0.005, "b_f": 50.0, "c_f": 0.0,
              "d_f": 0.01, "e_f": 0.0},
}
"""A complete f̂ model (both joints, every coefficient in range)."""


def _runs_count(c: httpx.Client) -> int:
    return int(c.get("/runs").json()["total"])


@pytest.mark.parametrize(("body", "status", "needle"), [
    ('{"scenario": ', 422, "JSON"),
    ({"scenario": "free-motion", "period_s": "fast"}, 422, "period_s"),
    ({"scenario": "free-motion", "period_s": -0.02}, 422, "period_s"),
    ({"scenario": "free-motion", "duration_s": 1e9}, 422, "max_duration_s"),
    ({"scenario": "free-motion", "mode": "quantum"}, 422, "mode"),
    ({"scenario": "free-motion", "group": "rsa-1024"}, 422, "group"),
    ({"scenario": "no-such"}, 422, "unknown scenario"),
    ({"scenario": "free-motion", "mode": "encrypted", "group": "safe-64"}, 422, "overflow"),
    ({"scenario": "free-motion", "overrides": {"bogus": 1}}, 422, "unknown override"),
    ({"scenario": "free-motion", "bogus": 1}, 422, "bogus"),
    ({"scenario": "free-motion", "tags": ["a b"]}, 422, "tags"),
    ({"scenario": "free-motion", "model_id": 12345}, 422, "model_id"),
    ({"scenario": "free-motion", "notes": "x" * 100_000}, 413, "too large"),
    ([1, 2], 422, "body"),
])
def test_bad_run_requests_are_refused_and_nothing_stored(
        op: httpx.Client, body: Any, status: int, needle: str) -> None:
    before = _runs_count(op)
    if isinstance(body, str):
        r = op.post("/runs", content=body, headers={"content-type": "application/json"})
    else:
        r = op.post("/runs", json=body)
    assert r.status_code == status, r.text
    assert needle.lower() in r.text.lower()
    assert _runs_count(op) == before


def test_list_filter_patch_compare_delete(lab: LabServer, op: httpx.Client,
                                          tokens: dict[str, str]) -> None:
    a = wait_run(op, start(op, duration_s=0.5, tags=["cmp"], notes="alpha run")["id"])
    b = wait_run(op, start(op, duration_s=1.0, tags=["cmp"])["id"])
    got = op.get("/runs", params={"tag": "cmp"}).json()
    assert [r["id"] for r in got["items"]] == [b["id"], a["id"]]
    assert [r["id"] for r in op.get("/runs", params={"q": "ALPHA"}).json()["items"]] == [a["id"]]
    page = op.get("/runs", params={"limit": 1, "offset": 1, "tag": "cmp"}).json()
    assert page["total"] == 2 and page["items"][0]["id"] == a["id"]
    assert op.get("/runs", params={"status": "bogus"}).status_code == 422
    r = op.patch(f"/runs/{a['id']}", json={"add_tags": ["keep"], "notes": "changed"})
    assert r.status_code == 200 and r.json()["tags"] == ["cmp", "keep"]
    cmp = op.get("/compare", params={"ids": f"{a['id']},{b['id']}"}).json()
    assert cmp["metrics"]["steps"] == [25, 50]
    assert op.get("/compare", params={"ids": str(a["id"])}).status_code == 422
    assert op.delete(f"/runs/{a['id']}").status_code == 403
    with lab.client(tokens["admin"]) as adm:
        assert adm.delete(f"/runs/{a['id']}").status_code == 200
    assert op.get(f"/runs/{a['id']}").status_code == 404


def test_stop_keeps_partial_record(op: httpx.Client) -> None:
    rid = start(op, duration_s=20.0, overrides={"sleep_s": 0.01})["id"]
    wait_run(op, rid, until=("running",))
    deadline = time.monotonic() + 20
    while op.get(f"/runs/{rid}").json()["progress"] < 0.02 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert op.post(f"/runs/{rid}/stop").json()["result"] == "stopping"
    run = wait_run(op, rid)
    assert run["status"] == "stopped" and "stopped by" in run["incomplete_reason"]
    assert 0 < run["n_samples"] < 1000
    js = op.get(f"/runs/{rid}/samples").json()
    assert len(js["rows"]) == run["n_samples"]
    assert op.post(f"/runs/{rid}/stop").status_code == 409


def test_twenty_concurrent_clients_while_a_trial_runs(lab: LabServer, op: httpx.Client,
                                                      tokens: dict[str, str]) -> None:
    done = wait_run(op, start(op, duration_s=2.0)["id"])
    slow = start(op, duration_s=3.0, overrides={"sleep_s": 0.01})["id"]
    wait_run(op, slow, until=("running",))
    errors: list[str] = []

    def client_work() -> None:
        with lab.client(tokens["viewer"]) as c:
            for _ in range(5):
                r1 = c.get("/runs", params={"limit": 20})
                r2 = c.get(f"/runs/{done['id']}/samples", params={"format": "csv"})
                r3 = c.get(f"/runs/{slow}")
                for r in (r1, r2, r3):
                    if r.status_code != 200:
                        errors.append(f"{r.request.url}: {r.status_code}")
                if r2.text.count("\n") != 101:
                    errors.append("short CSV")

    threads = [threading.Thread(target=client_work) for _ in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert op.get(f"/runs/{slow}").json()["status"] in ("running", "completed")
    assert wait_run(op, slow)["status"] == "completed"


def test_websocket_live_feed(lab: LabServer, op: httpx.Client, tokens: dict[str, str]) -> None:
    url = lab.url.replace("http", "ws") + "/api/v1/live"
    with pytest.raises(websockets.exceptions.WebSocketException):
        with websockets.sync.client.connect(url, open_timeout=5) as ws:
            ws.recv(timeout=5)
    rid = start(op, duration_s=2.0, overrides={"sleep_s": 0.01})["id"]
    seen: list[float] = []
    with websockets.sync.client.connect(
            url, additional_headers={"Authorization": f"Bearer {tokens['viewer']}"},
            open_timeout=5) as ws:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            snap = json.loads(ws.recv(timeout=10))
            assert snap["safety"] == "normal"
            entry = snap["batch"].get(str(rid))
            if entry and entry.get("progress"):
                seen.append(entry["progress"])
            if snap.get("last_finished") == rid:
                break
    assert seen and seen == sorted(seen) and 0 < seen[-1] <= 1
    wait_run(op, rid)


def test_keys_models_safety(lab: LabServer, op: httpx.Client) -> None:
    r = op.post("/keys/rotate", json={"node": "both"})
    assert r.status_code == 409 and "no real-time trial is active" in r.json()["detail"]
    assert op.post("/keys/rotate", json={"node": "middle"}).status_code == 422
    assert op.put("/keys/schedule", json={"interval_s": 60}).json()["rotation_interval_s"] == 60
    assert op.get("/keys").json()["rotation_interval_s"] == 60
    assert op.get("/keys/rotations").json()[0]["action"] == "keys.schedule"
    op.put("/keys/schedule", json={"interval_s": None})
    m = op.post("/models", json={"name": "fit1", "coefficients": VALID_COEFFS,
                                 "make_default": True})
    assert m.status_code == 201 and m.json()["is_default"]
    assert op.get("/models/default").json()["model"]["id"] == m.json()["id"]
    run = wait_run(op, start(op, duration_s=0.2)["id"])
    assert run["config"]["plant_model"]["id"] == m.json()["id"]
    assert op.delete("/models/default").status_code == 200
    assert op.get("/models/default").json()["model"] is None
    assert op.post("/safety/resume").status_code == 409
    rid = start(op, duration_s=30.0, overrides={"sleep_s": 0.01})["id"]
    wait_run(op, rid, until=("running",))
    e = op.post("/safety/estop").json()
    assert e["safety"] == "estop" and rid in e["stopped_runs"]
    r = op.post("/runs", json={"scenario": "free-motion", "mode": "plain"})
    assert r.status_code == 409 and "resume" in r.json()["detail"]
    run = wait_run(op, rid)
    assert run["status"] == "stopped" and "e-stop" in run["incomplete_reason"]
    assert op.post("/safety/resume").json()["safety"] == "normal"
    assert op.get("/safety").json()["safety"] == "normal"


def test_health_and_status(lab: LabServer, op: httpx.Client) -> None:
    h = httpx.get(lab.url + "/api/v1/health").json()
    assert h["status"] == "ok" and h["version"]
    s = op.get("/status").json()
    assert s["database"]["path"] == str(lab.db.resolve())
    assert s["database"]["size_bytes"] > 0 and s["database"]["schema_version"]
    assert httpx.get(lab.url + "/docs").status_code == 200
    assert "/api/v1/runs" in httpx.get(lab.url + "/openapi.json").json()["paths"]


# -- auth matrix ------------------------------------------------------------------------
ROLE_ORDER = [None, "viewer", "operator", "admin"]


def _endpoints(rid: int, rid2: int, mid: int) -> list[tuple[str, str, Any, str | None]]:
    return [
        ("GET", "/health", None, None),
        ("GET", "/status", None, "viewer"),
        ("GET", "/scenarios", None, "viewer"),
        ("GET", "/auth/me", None, "viewer"),
        ("GET", "/tokens", None, "admin"),
        ("POST", "/tokens", {"role": "viewer", "name": "m"}, "admin"),
        ("DELETE", "/tokens/999999", None, "admin"),
        ("POST", "/runs", {"scenario": "free-motion", "mode": "plain", "duration_s": 0.1},
         "operator"),
        ("GET", "/runs", None, "viewer"),
        ("GET", f"/runs/{rid}", None, "viewer"),
        ("PATCH", f"/runs/{rid}", {"add_tags": ["m"]}, "operator"),
        ("POST", f"/runs/{rid}/stop", None, "operator"),
        ("DELETE", "/runs/999999", None, "admin"),
        ("GET", f"/runs/{rid}/samples", None, "viewer"),
        ("GET", f"/runs/{rid}/samples?format=csv", None, "viewer"),
        ("GET", f"/runs/{rid}/samples?format=npz", None, "viewer"),
        ("GET", f"/compare?ids={rid},{rid2}", None, "viewer"),
        ("GET", "/keys", None, "viewer"),
        ("GET", "/keys/history", None, "viewer"),
        ("GET", "/keys/rotations", None, "viewer"),
        ("POST", "/keys/rotate", {"node": "leader"}, "operator"),
        ("PUT", "/keys/schedule", {"interval_s": None}, "operator"),
        ("GET", "/models", None, "viewer"),
        ("GET", "/models/default", None, "viewer"),
        ("GET", "/models/identification-runs", None, "viewer"),
        ("GET", f"/models/{mid}", None, "viewer"),
        ("POST", "/models", {"name": "m", "coefficients": VALID_COEFFS}, "operator"),
        ("POST", f"/models/{mid}/default", None, "operator"),
        ("DELETE", "/models/default", None, "operator"),
        ("GET", "/safety", None, "viewer"),
        ("POST", "/safety/estop", None, "operator"),
        ("POST", "/safety/resume", None, "operator"),
        ("POST", "/auth/logout", None, "viewer"),
    ]


def test_auth_matrix_and_no_secrets_in_responses(lab: LabServer, op: httpx.Client,
                                                 tokens: dict[str, str]) -> None:
    rid = wait_run(op, start(op, duration_s=0.2)["id"])["id"]
    rid2 = wait_run(op, start(op, duration_s=0.2)["id"])["id"]
    mid = op.post("/models", json={"name": "x", "coefficients": VALID_COEFFS}).json()["id"]
    bodies: list[tuple[str, str]] = []
    created_tokens: set[str] = set()
    failures = []
    for method, path, body, need in _endpoints(rid, rid2, mid):
        for role in ROLE_ORDER:
            with lab.client(tokens[role] if role else None) as c:
                r = c.request(method, path, json=body)
            if path == "/tokens" and method == "POST" and r.status_code == 201:
                created_tokens.add(r.json()["token"])
            else:
                bodies.append((f"{method} {path} as {role}", r.text if "npz" not in path
                               else r.content.decode("latin-1")))
            allowed = need is None or (role is not None and ROLE_ORDER.index(role)
                                       >= ROLE_ORDER.index(need))
            if allowed:
                ok = r.status_code < 500 and r.status_code not in (401, 403)
            elif role is None:
                ok = r.status_code == 401 and "Bearer" in r.headers.get("www-authenticate", "")
            else:
                ok = r.status_code == 403 and need in r.json()["detail"]
            if not ok:
                failures.append(f"{method} {path} as {role}: {r.status_code} {r.text[:120]}")
        if path == "/safety/estop":
            op.post("/safety/resume")
    assert failures == []
    # nothing but POST /tokens ever returns a token; nothing returns a hash
    con = sqlite3.connect(lab.db)
    hashes = [h for (h,) in con.execute("SELECT token_hash FROM tokens")]
    sessions = [h for (h,) in con.execute("SELECT session_hash FROM sessions")]
    con.close()
    secrets_ = [*hashes, *sessions, *tokens.values(), *created_tokens]
    leaks = [(where, s[:8]) for where, text in bodies for s in secrets_ if s in text]
    assert leaks == []
    # and a wrong bearer scheme/ token says how to fix it
    r = httpx.get(lab.url + "/api/v1/runs", headers={"Authorization": "Basic abc"})
    assert r.status_code == 401 and "Bearer" in r.json()["detail"]
    r = httpx.get(lab.url + "/api/v1/runs", headers={"Authorization": "Bearer ebt_nope"})
    assert r.status_code == 401 and "encbilat token create" in r.json()["detail"]


def test_live_message_schema_refuses_undocumented_fields():
    """The live feed's schema: documented fields pass, anything else is refused."""
    import pydantic

    from server.live import LiveHub, live_message

    hub = LiveHub()
    hub.publish_batch(7, {"status": "running", "progress": 0.25})
    msg = live_message(hub.snapshot()[1])
    assert msg["batch"] == {"7": {"status": "running", "progress": 0.25}}
    assert msg["active"] is None and msg["safety"] == "normal" and "storage_error" not in msg
    ok = {"run_id": 1, "kind": "realtime", "t": 0.5, "theta_l_yaw": 0.1, "error_elbow": None,
          "link_l": {"accepted": 5}, "safety": "safe_hold"}
    assert live_message({"active": ok})["active"]["theta_l_yaw"] == 0.1
    for bad in ({"active": {**ok, "theta_yaw": 1.0}},  # not <quantity>_<side>_<joint>
                {"active": {**ok, "theta_l_yaw": "x"}},
                {"active": {**ok, "kind": "batch"}},
                {"safety": "maybe"},
                {"batch": {"1": {"status": "running", "progress": 2.0}}},
                {"extra": 1}):
        with pytest.raises(pydantic.ValidationError):
            live_message(bad)
