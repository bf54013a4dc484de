"""Property-based API test: schemathesis against ``/openapi.json`` finds no 5xx.

The server is the real one (uvicorn subprocess, real lock-step trial backend, real-time
node backend enabled) on a temp database. Schemathesis runs every phase (examples,
coverage, fuzzing, stateful) with the ``not_a_server_error`` check and an admin bearer
token, bounded by ``--max-examples`` so the whole file takes well under 90 s.

Settings of the server under test (not exclusions): ``max_duration_s = 2`` so the
batch trials the fuzzer starts stay short on the shared machine.

Excluded operation, and why: ``DELETE /api/v1/tokens/{token_id}`` — the fuzzer would
revoke the very admin tokens it authenticates with (ids 1, 2 are the first values
hypothesis tries) and every later request would be a 401, hiding the rest of the API
from the test. Revocation is covered by ``tests/test_auth_tokens.py`` and
``tests/test_server_api.py``. The WebSocket ``/api/v1/live`` and the ``/viser/`` relay
are not in the OpenAPI schema (tested in ``tests/test_realtime_server.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
from test_server_fakes import LabServer

ST = Path(sys.executable).with_name("schemathesis")
EXCLUDED = ["/api/v1/tokens/{token_id}"]  # its only method is DELETE; see the docstring


def test_schemathesis_finds_no_server_errors(tmp_path: Path) -> None:
    server = LabServer(tmp_path, backend="server.trials:EncbilatTrialBackend",
                       env={"ENCBILAT_MAX_DURATION_S": "2"}).start()
    try:
        token = server.make_token("admin", "schemathesis")
        cmd = [str(ST), "run", server.url + "/openapi.json",
               "-H", f"Authorization: Bearer {token}",
               "--checks", "not_a_server_error",
               "--max-examples", os.environ.get("ENCBILAT_ST_EXAMPLES", "8"),
               "--workers", "1", "--request-timeout", "30",
               "--seed", os.environ.get("ENCBILAT_ST_SEED", "20250101")]
        for path in EXCLUDED:
            cmd += ["--exclude-path", path]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240,
                              env={**os.environ, "SCHEMATHESIS_TELEMETRY": "false"},
                              check=False)
        out = proc.stdout + proc.stderr
        assert proc.returncode == 0, out[-8000:]
        assert "Server error" not in out and "failed" not in out.split("SUMMARY")[-1], out
        assert "generated" in out
        n_ops = len([(p, m) for p, ops in httpx.get(server.url + "/openapi.json").json()[
            "paths"].items() for m in ops])
        assert f"{n_ops - 1} selected / {n_ops} total" in out, out[:2000]  # one excluded
        # The server survived the run and still answers its bootstrap admin.
        with server.client(server.admin_token) as c:
            assert c.get("/health").status_code == 200
            assert c.get("/runs").status_code == 200
        assert httpx.get(server.url + "/openapi.json", timeout=10).status_code == 200
    finally:
        server.stop()
