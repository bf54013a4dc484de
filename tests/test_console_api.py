"""Console-facing API: column metadata, server-side sort and filters over every page.

A real ``encbilat serve`` on loopback with the fake trial backend (test_server_fakes).
"""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from test_server_fakes import COLUMNS, LabServer, lab, wait_run

from encbilat.record import TRIAL_COLUMNS, column_meta

__all__ = ["lab"]


@pytest.fixture(scope="module")
def op(lab: LabServer):
    with lab.client(lab.make_token("operator", "console-op")) as c:
        yield c


def start(c: httpx.Client, **body: Any) -> dict[str, Any]:
    r = c.post("/runs", json={"scenario": "free-motion", "mode": "plain", **body})
    assert r.status_code == 201, r.text
    return r.json()


def test_column_meta_table() -> None:
    meta = {m["name"]: m for m in column_meta(TRIAL_COLUMNS)}
    assert [m["name"] for m in column_meta(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS)
    assert meta["t"]["unit"] == "s"
    assert meta["theta_f_pitch"].items() >= {"unit": "rad", "side": "follower", "joint": "pitch",
                                             "display_unit": "°"}.items()
    assert meta["tau_l_yaw"]["unit"] == "Nm" and meta["tau_l_yaw"]["label"].startswith("τ̂e")
    assert meta["i_f_yaw"]["unit"] == "A" and meta["delta_l_yaw"]["unit"] == "A"
    assert meta["compute_ms_f"].items() >= {"unit": "ms", "side": "follower",
                                            "joint": None}.items()
    # every column of the trial record has a unit and a label that is not its raw name
    for m in meta.values():
        assert m["unit"], m
        assert m["label"] != m["name"], m


def test_columns_endpoint(lab: LabServer, op: httpx.Client) -> None:
    body = op.get("/columns").json()
    names = [c["name"] for c in body["columns"]]
    assert names[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS)
    assert "omega_f_yaw" in names and "contact" in names
    node = op.get("/columns", params={"record": "node"}).json()["columns"]
    assert node[2]["name"] == "theta_yaw" and node[2]["unit"] == "rad"
    got = op.get("/columns", params={"names": "i_cmd_f_pitch,jitter_ms_l"}).json()["columns"]
    assert [(c["unit"], c["side"], c["joint"]) for c in got] == [
        ("A", "follower", "pitch"), ("ms", "leader", None)]
    r = op.get("/columns", params={"names": "t,'; drop table runs"})
    assert r.status_code == 422 and "names" in r.json()["detail"]
    run = wait_run(op, start(op, duration_s=0.5)["id"])
    per_run = op.get(f"/runs/{run['id']}/columns").json()["columns"]
    assert [c["name"] for c in per_run] == COLUMNS
    assert op.get("/runs/999999/columns").status_code == 404
    with lab.client(None) as anon:
        assert anon.get("/columns").status_code == 401


def test_sort_covers_every_page(op: httpx.Client) -> None:
    amps = [0.1, 0.9, 0.3, 0.7, 0.5, 0.2, 0.8]
    ids = [start(op, duration_s=0.5, tags=["sorttest"], overrides={"amplitude": a})["id"]
           for a in amps]
    runs = {i: wait_run(op, i) for i in ids}
    err = {i: r["metrics"]["tracking_error_max_deg"]["yaw"] for i, r in runs.items()}
    got: list[int] = []
    for offset in range(0, len(ids), 3):
        page = op.get("/runs", params={"tag": "sorttest", "limit": 3, "offset": offset,
                                       "sort": "-metrics.tracking_error_max_deg.yaw"})
        assert page.status_code == 200, page.text
        page = page.json()
        assert page["total"] == len(ids) and page["sort"] == "-metrics.tracking_error_max_deg.yaw"
        got += [r["id"] for r in page["items"]]
    assert got == sorted(ids, key=lambda i: -err[i])
    # an object metric sorts by its largest value; ascending without '-'
    page = op.get("/runs", params={"tag": "sorttest", "limit": 50,
                                   "sort": "metrics.tracking_error_max_deg"}).json()
    assert [r["id"] for r in page["items"]] == sorted(ids, key=lambda i: err[i])
    page = op.get("/runs", params={"tag": "sorttest", "sort": "id", "limit": 2}).json()
    assert [r["id"] for r in page["items"]] == sorted(ids)[:2]
    page = op.get("/runs", params={"tag": "sorttest", "sort": "-duration_s"}).json()
    assert len(page["items"]) == len(ids)


@pytest.mark.parametrize("key", ["bogus", "-metrics.no_such_metric", "metrics.a;drop",
                                 "metrics.", "-", "config.mode"])
def test_sort_unknown_key_is_422(op: httpx.Client, key: str) -> None:
    r = op.get("/runs", params={"sort": key})
    assert r.status_code == 422, r.text
    assert "sort" in str(r.json()["detail"])


def test_filters_kind_and_outcome(op: httpx.Client) -> None:
    rid = wait_run(op, start(op, duration_s=0.5, tags=["filt"])["id"])["id"]
    items = op.get("/runs", params={"tag": "filt", "kind": "batch"}).json()["items"]
    assert [r["id"] for r in items] == [rid]
    assert op.get("/runs", params={"tag": "filt", "kind": "realtime"}).json()["total"] == 0
    done = op.get("/runs", params={"tag": "filt", "outcome": "completed"}).json()
    assert [r["id"] for r in done["items"]] == [rid]
    assert op.get("/runs", params={"kind": "nope"}).status_code == 422
    assert op.get("/runs", params={"outcome": "nope"}).status_code == 422


class _FakeScene:
    def __init__(self) -> None:
        self.envs: list[tuple[Any, ...]] = []

    def set_environment(self, kind: str, block_angle_rad: float = 0.0) -> None:
        self.envs.append((kind, block_angle_rad))

    def set_arm(self, arm: Any) -> bool:
        return False


def test_scene_shows_the_runs_block_and_live_contact(tmp_path: Any) -> None:
    import math
    from types import SimpleNamespace

    from server import crud
    from server.live import LiveHub
    from server.scene_feed import SceneBridge
    from server.storage import Storage

    storage = Storage(tmp_path / "lab.db").open()
    try:
        rid = storage.write(lambda db: crud.create_run(
            db, kind="realtime", scenario="soft-contact", mode="plain", group="ffdhe2048",
            period_s=0.01, duration_s=5.0, config={"scenario": "soft-contact"},
            operator="t"))
        hub = LiveHub()
        bridge = SceneBridge(hub, SimpleNamespace(storage=storage))  # type: ignore[arg-type]
        bridge.scene = _FakeScene()  # type: ignore[assignment]
        hub.publish({"active": {"run_id": rid, "kind": "realtime", "theta_f_yaw": 0.0}})
        out = bridge._source()
        assert out is not None and out["contact"] is False
        kind, angle = bridge.scene.envs[-1]
        assert kind == "soft" and math.isclose(math.degrees(angle), 20.0)
        # the follower pushes 3° into the sponge: contact, and the sponge sinks by 3°
        hub.publish({"active": {"run_id": rid, "kind": "realtime",
                                "theta_f_yaw": math.radians(23.0)}})
        out = bridge._source()
        assert out["contact"] is True and math.isclose(out["sink_deg"], 3.0)
        assert len(bridge.scene.envs) == 1  # placed once per run
        hub.publish({"active": None})
        bridge._source()
        assert bridge.scene.envs[-1][0] == "free"
    finally:
        storage.close()
