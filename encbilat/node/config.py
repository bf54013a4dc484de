"""Configuration of one real-time node (``encbilat node leader|follower --config FILE``).

A JSON file, validated before the arm is enabled; every error names the field and
the fix. Example (leader of a two-process run on loopback)::

    {
      "role": "leader",
      "session_id": "9f0c...32 hex digits...",
      "mode": "encrypted",
      "group": "safe-128",            # a name, or {"json": <Group.to_json()>}
      "period_s": 0.01,
      "duration_s": 5.0,              # null: run until a stop command
      "local": "127.0.0.1:47001",
      "peer": "127.0.0.1:47002",
      "link_secret_file": "secret.key",   # mode 0600; or "link_secret": "pipe"
      "driver": {"kind": "sim"},          # or {"kind": "remote", "address": "127.0.0.1:47100"}
      "scenario": "free-motion", "overrides": {}, "seed": 0,
      "watchdog_periods": null,       # default: the number of periods in 100 ms
      "rotate_every_s": null,         # periodic key rotation
      "f_model": "identified",        # f̂ source: identified | seed | true | zero
      "arm": "seed",                  # arm preset (seed | three-joint) or an arm object
      "record_path": "out/leader.npz",
      "recovery_dir": "recovery",     # recovery file: run-<run_id>-<role>.npz
      "run_id": 17,                   # optional, set by the lab server
      "realtime_priority": null       # e.g. 10: run the step loop SCHED_FIFO (Linux, root)
    }
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from encbilat.errors import ConfigError
from encbilat.plant.presets import arm_names, resolve_arm

__all__ = ["NodeConfig", "parse_address"]


def parse_address(text: str, field_name: str) -> tuple[str, int]:
    """``"127.0.0.1:5000"`` or ``"[::1]:5000"`` → (host, port)."""
    if not isinstance(text, str) or ":" not in text:
        raise ConfigError(f"{field_name}: expected HOST:PORT (IPv6 as [::1]:PORT); got {text!r}")
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        if not rest.startswith(":"):
            raise ConfigError(f"{field_name}: expected [IPv6]:PORT; got {text!r}")
        port_s = rest[1:]
    else:
        host, _, port_s = text.rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"{field_name}: port must be an integer; got {port_s!r}") from None
    if not 0 <= port <= 65535 or not host:
        raise ConfigError(f"{field_name}: invalid address {text!r}")
    return host, port


@dataclass(frozen=True)
class NodeConfig:
    """Validated node configuration; build with :meth:`from_dict` or :meth:`load`."""

    role: Literal["leader", "follower"]
    session_id: bytes
    peer: tuple[str, int]
    local: tuple[str, int]
    mode: Literal["plain", "encrypted"] = "encrypted"
    group: Any = "ffdhe2048"
    period_s: float = 0.01
    duration_s: float | None = None
    link_secret_file: Path | None = None
    link_secret_pipe: bool = False
    driver: dict = field(default_factory=lambda: {"kind": "sim"})
    scenario: str = "free-motion"
    overrides: dict = field(default_factory=dict)
    seed: int = 0
    gamma_c: float = 1e16
    gamma_p: float = 1e16
    watchdog_periods: int = 10
    stale_steps: int = 10
    rotate_every_s: float | None = None
    grace_steps: int = 20
    record_path: Path | None = None
    recovery_dir: Path = Path("recovery")
    telemetry_period_s: float = 0.02
    f_model: str = "identified"
    run_id: int | None = None
    realtime_priority: int | None = None
    arm: Any = "seed"  # a preset name or an arm object (encbilat.plant.presets)

    @classmethod
    def load(cls, path: str | Path) -> NodeConfig:
        """Read and validate a JSON config file."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read node config {path}: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ConfigError(f"node config {path} is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"node config {path} must be a JSON object")
        base = path.parent
        for key in ("link_secret_file", "record_path", "recovery_dir"):
            if isinstance(data.get(key), str) and not Path(data[key]).is_absolute():
                data[key] = str(base / data[key])
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NodeConfig:
        """Validate a config dict (see the module docstring for the fields)."""
        known = {f.name for f in fields(cls)} | {"link_secret"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown node config field(s) {unknown}; known: {sorted(known)}")
        role = data.get("role")
        if role not in ("leader", "follower"):
            raise ConfigError(f"role must be 'leader' or 'follower'; got {role!r}")
        mode = data.get("mode", "encrypted")
        if mode not in ("plain", "encrypted"):
            raise ConfigError(f"mode must be 'plain' or 'encrypted'; got {mode!r}")
        sid = data.get("session_id")
        try:
            session_id = bytes.fromhex(sid) if isinstance(sid, str) else b""
        except ValueError:
            session_id = b""
        if len(session_id) != 16:
            raise ConfigError("session_id must be 32 hex digits (16 random bytes)")
        if "peer" not in data or data["peer"] in (None, ""):
            raise ConfigError("peer address missing: set \"peer\": \"HOST:PORT\"")
        peer = parse_address(data["peer"], "peer")
        local = parse_address(data.get("local", "127.0.0.1:0"), "local")
        period = data.get("period_s", 0.01)
        if not isinstance(period, int | float) or not math.isfinite(period) or period <= 0:
            raise ConfigError(f"period_s must be a positive number of seconds; got {period!r}")
        if period < 2e-4 or period > 1.0:
            raise ConfigError(f"period_s must be within 0.2 ms … 1 s; got {period}")
        duration = data.get("duration_s")
        if duration is not None and (not isinstance(duration, int | float)
                                     or not math.isfinite(duration) or duration <= 0):
            raise ConfigError(f"duration_s must be positive or null; got {duration!r}")
        group = data.get("group", "ffdhe2048")
        if not (isinstance(group, str) or (isinstance(group, dict) and "json" in group)):
            raise ConfigError("group must be a name (e.g. 'ffdhe2048') or {\"json\": {...}}")
        secret_file = data.get("link_secret_file")
        pipe = data.get("link_secret") == "pipe"
        if secret_file is None and not pipe:
            raise ConfigError("no link secret: set \"link_secret_file\" (mode 0600) "
                              "or \"link_secret\": \"pipe\"")
        if "link_secret" in data and not pipe:
            raise ConfigError("link_secret may only be \"pipe\"; put a secret in a 0600 file")
        driver = data.get("driver", {"kind": "sim"})
        if not isinstance(driver, dict) or driver.get("kind") not in ("sim", "remote"):
            raise ConfigError("driver must be {\"kind\": \"sim\"} or "
                              "{\"kind\": \"remote\", \"address\": \"HOST:PORT\"}")
        if driver["kind"] == "remote":
            parse_address(driver.get("address", ""), "driver.address")
        default_wd = max(1, math.ceil(0.1 / period - 1e-9))
        wd = data.get("watchdog_periods") or default_wd
        if not isinstance(wd, int) or wd < 1:
            raise ConfigError(f"watchdog_periods must be a positive integer; got {wd!r}")
        stale = data.get("stale_steps") or wd
        grace = data.get("grace_steps") or max(2, math.ceil(0.2 / period))
        rot = data.get("rotate_every_s")
        if rot is not None and (not isinstance(rot, int | float) or rot <= 0):
            raise ConfigError(f"rotate_every_s must be positive or null; got {rot!r}")
        for key in ("gamma_c", "gamma_p"):
            val = data.get(key, 1e16)
            if not isinstance(val, int | float) or not math.isfinite(val) or val < 1:
                raise ConfigError(f"{key} must be a finite number ≥ 1; got {val!r}")
        f_model = data.get("f_model", "identified")
        if not isinstance(f_model, str):
            raise ConfigError(f"f_model must be a name like 'identified'; got {f_model!r}")
        run_id = data.get("run_id")
        if run_id is not None and (not isinstance(run_id, int) or run_id < 0):
            raise ConfigError(f"run_id must be a non-negative integer; got {run_id!r}")
        prio = data.get("realtime_priority")
        if prio is not None and (isinstance(prio, bool) or not isinstance(prio, int)
                                 or not 1 <= prio <= 99):
            raise ConfigError(f"realtime_priority must be null or an integer 1…99 (the "
                              f"SCHED_FIFO priority of the step loop); got {prio!r}")
        arm = data.get("arm", "seed")
        if isinstance(arm, str) and arm not in arm_names():
            raise ConfigError(f"arm must be one of {arm_names()} or an arm object; got {arm!r}")
        resolve_arm(arm)  # an inline arm is validated now (errors name the field)
        seed = data.get("seed", 0)
        if not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer; got {seed!r}")
        return cls(
            role=role, session_id=session_id, peer=peer, local=local, mode=mode, group=group,
            period_s=float(period), duration_s=None if duration is None else float(duration),
            link_secret_file=Path(secret_file) if secret_file else None, link_secret_pipe=pipe,
            driver=dict(driver), scenario=str(data.get("scenario", "free-motion")),
            overrides=dict(data.get("overrides") or {}), seed=seed,
            gamma_c=float(data.get("gamma_c", 1e16)), gamma_p=float(data.get("gamma_p", 1e16)),
            watchdog_periods=int(wd), stale_steps=int(stale), rotate_every_s=rot,
            grace_steps=int(grace),
            record_path=Path(data["record_path"]) if data.get("record_path") else None,
            recovery_dir=Path(data.get("recovery_dir", "recovery")),
            telemetry_period_s=float(data.get("telemetry_period_s", 0.02)),
            f_model=f_model, run_id=run_id, realtime_priority=prio, arm=arm,
        )
