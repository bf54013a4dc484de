"""A server run of the three-joint preset end to end (real uvicorn, SQLite, worker)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_server_fakes import LabServer

from encbilat.client import Lab
from encbilat.record import trial_record_columns


def test_server_runs_the_three_joint_arm(tmp_path: Path) -> None:
    from encbilat.trial import TrialConfig, run_trial

    server = LabServer(tmp_path, backend="server.trials:EncbilatTrialBackend").start()
    try:
        with Lab(server.url, str(server.admin_token)) as lab:
            run = lab.start_trial("free-motion", mode="plain", period_s=0.02, duration_s=1.0,
                                  seed=2, arm="three-joint")
            run = lab.wait(run["id"], timeout=120, poll_s=0.05)
            assert run["status"] == "completed", run.get("fault_summary")
            got = lab.samples(run["id"])
            ref = run_trial(TrialConfig(mode="plain", period_s=0.02, duration_s=1.0, seed=2,
                                        arm="three-joint"))
            assert list(got) == ref.record.columns
            for col in ("theta_f_elbow", "i_l_shoulder", "target_l_elbow"):
                np.testing.assert_array_equal(got[col], ref.record[col], err_msg=col)
            assert set(run["metrics"]["tracking_error_max_deg"]) == {"yaw", "shoulder",
                                                                      "elbow"}  # fmt: skip
            with server.client(server.admin_token) as c:
                meta = c.get(f"/runs/{run['id']}/columns").json()["columns"]
                elbow = {m["name"]: m for m in meta if m["joint"] == "elbow"}
                assert elbow["theta_l_elbow"]["display_unit"] == "°"
                listed = c.get("/columns", params={"arm": "three-joint"}).json()["columns"]
                assert [m["name"] for m in listed] == list(trial_record_columns(
                    ("yaw", "shoulder", "elbow")))  # fmt: skip
                bad = c.post("/runs", json={"scenario": "free-motion", "arm": "octopus"})
                assert bad.status_code == 422 and "arm" in bad.text
    finally:
        server.stop()
