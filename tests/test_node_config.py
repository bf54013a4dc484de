"""Bad node configs fail before the arm is enabled, with a clear message (issue 4)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from encbilat.errors import ConfigError
from encbilat.link import new_link_secret, new_session_id, write_link_secret
from encbilat.node.config import NodeConfig, parse_address

PY = sys.executable


def _base(tmp_path: Path, **changes: object) -> dict:
    secret = tmp_path / "link.key"
    if not secret.exists():
        write_link_secret(secret, new_link_secret())
    cfg = {
        "role": "leader",
        "session_id": new_session_id().hex(),
        "mode": "encrypted",
        "group": "ffdhe2048",
        "period_s": 0.01,
        "duration_s": 1.0,
        "local": "127.0.0.1:0",
        "peer": "127.0.0.1:9",
        "link_secret_file": str(secret),
    }
    cfg.update(changes)
    return {k: v for k, v in cfg.items() if v is not None}


def _run_node(tmp_path: Path, cfg: dict) -> subprocess.CompletedProcess:
    path = tmp_path / "node.json"
    path.write_text(json.dumps(cfg))
    return subprocess.run([PY, "-m", "encbilat.cli", "node", cfg.get("role", "leader"),
                           "--config", str(path)], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"group": "ffdhe1234"}, "unknown group"),
        ({"period_s": 0}, "period_s must be a positive"),
        ({"period_s": -0.01}, "period_s must be a positive"),
        ({"peer": None}, "peer address missing"),
        ({"peer": "localhost"}, "HOST:PORT"),
        ({"mode": "rot13"}, "mode must be"),
        ({"session_id": "abcd"}, "session_id must be 32 hex"),
        ({"link_secret_file": None}, "no link secret"),
        ({"bogus": 1}, "unknown node config field"),
        ({"group": "safe-128"}, "would not share"),
    ],
    ids=["unknown-group", "period-zero", "period-negative", "peer-missing", "peer-no-port",
         "bad-mode", "bad-session", "no-secret", "unknown-field", "safe-name"],
)
def test_bad_config_fails_before_anything_runs(tmp_path: Path, changes: dict,
                                               message: str) -> None:
    proc = _run_node(tmp_path, _base(tmp_path, **changes))
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_world_readable_secret_file_is_refused(tmp_path: Path) -> None:
    cfg = _base(tmp_path)
    os.chmod(cfg["link_secret_file"], 0o644)
    proc = _run_node(tmp_path, cfg)
    assert proc.returncode == 2
    assert "0600" in proc.stderr or "readable" in proc.stderr


def test_missing_secret_file_is_refused(tmp_path: Path) -> None:
    proc = _run_node(tmp_path, _base(tmp_path, link_secret_file=str(tmp_path / "nope.key")))
    assert proc.returncode == 2
    assert "nope.key" in proc.stderr


def test_role_mismatch_between_file_and_command_line(tmp_path: Path) -> None:
    cfg = _base(tmp_path)
    path = tmp_path / "node.json"
    path.write_text(json.dumps(cfg))
    proc = subprocess.run([PY, "-m", "encbilat.cli", "node", "follower", "--config", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "configures the leader" in proc.stderr


def test_bad_config_never_enables_a_remote_arm(tmp_path: Path) -> None:
    """A config error is raised before the driver is even asked to enable."""
    import threading

    from encbilat.plant import SimulatedArm
    from encbilat.plant.remote import ArmServer

    arm = SimulatedArm()
    server = ArmServer(arm, "127.0.0.1", 0)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        host, port = server.address
        cfg = _base(tmp_path, driver={"kind": "remote", "address": f"{host}:{port}"},
                    group="ffdhe9999")
        proc = _run_node(tmp_path, cfg)
        assert proc.returncode == 2
        assert not arm.enabled
        assert server.requests == 0
    finally:
        server.close()


def test_defaults_follow_the_period(tmp_path: Path) -> None:
    cfg = NodeConfig.from_dict(_base(tmp_path, period_s=0.005))
    assert cfg.watchdog_periods == 20  # the number of periods in 100 ms
    assert cfg.stale_steps == 20
    cfg = NodeConfig.from_dict(_base(tmp_path, period_s=0.001))
    assert cfg.watchdog_periods == 100


@pytest.mark.parametrize(("text", "expected"), [
    ("127.0.0.1:5000", ("127.0.0.1", 5000)),
    ("[::1]:6000", ("::1", 6000)),
    ("10.1.0.2:1", ("10.1.0.2", 1)),
])
def test_parse_address(text: str, expected: tuple[str, int]) -> None:
    assert parse_address(text, "peer") == expected


@pytest.mark.parametrize("text", ["", "nohost", "[::1]5000", "host:port", "h:70000"])
def test_parse_address_rejects(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_address(text, "peer")
