"""Helpers for the real-time node acceptance tests: configs, supervised node processes.

A :class:`NodeProc` is one ``encbilat node ROLE --config FILE --supervised`` process,
driven exactly as the lab server drives it: the link secret is the first stdin line,
commands are JSON lines on stdin, messages are JSON lines on stdout (read by a
thread into :attr:`NodeProc.messages`).

Example:
    >>> # group = fresh_group_json(); cfgs = pair_configs(tmp_path, group, duration_s=3)
    >>> # with NodePair(cfgs) as pair: pair.wait_done(); rec = pair.leader.record()
"""


from __future__ import annotations

import secrets
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from encbilat.node.pair import (  # noqa: F401 - re-exported for the node tests
    ESTOP_CODE,
    HOLD_CODE,
    PY,
    RUN_CODE,
    NodePair,
    NodeProc,
    fresh_group_json,
    pair_configs,
    realtime_mask,
    tracking_error_deg,
    wall_times,
)
from encbilat.record import NodeRecord

BOUND_DEG = {"yaw": 1.0, "pitch": 2.0}
REPO = Path(__file__).resolve().parent.parent


def netns_name() -> str:
    """A random namespace name, ``encb-<hex>``."""
    return f"encb-{secrets.token_hex(4)}"


def run(cmd: Sequence[str]) -> None:
    """Run a command, raising with its output on failure."""
    res = subprocess.run(list(cmd), capture_output=True, text=True, timeout=20)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}): {res.stderr.strip()}")


def assert_completed(leader: NodeRecord, follower: NodeRecord, n_steps: int,
                     max_skipped_fraction: float = 0.2) -> None:
    """Both nodes ran the whole trial of ``n_steps`` steps (appended for the netns and
    arm-sim tests).

    A node that stalls for more than a period drops the missed periods (counted in
    ``counters["skipped_periods"]``) instead of running them back to back, so a record
    may have fewer rows than steps; it must still reach the last step, in order, with
    at most ``max_skipped_fraction`` of the steps skipped.
    """
    reasons = {r.role: r.meta["stop_reason"] for r in (leader, follower)}
    # One node reaches the duration, the other stops on its stop packet (or also ends).
    assert set(reasons.values()) <= {"duration reached", "peer stopped"}, reasons
    assert "duration reached" in reasons.values(), reasons
    for rec in (leader, follower):
        steps = np.asarray(rec["step"])
        assert steps[0] >= 0 and (np.diff(steps) > 0).all(), rec.role
        # The one that stopped on the peer's stop packet may be a few periods behind.
        slack = 2 if reasons[rec.role] == "duration reached" else 10
        assert steps[-1] >= n_steps - slack, (rec.role, int(steps[-1]), n_steps, reasons)
        skipped = int(rec.meta["counters"].get("skipped_periods", 0))
        assert len(rec) >= (1 - max_skipped_fraction) * n_steps, \
            (rec.role, len(rec), n_steps, skipped)
        assert len(rec) + skipped >= n_steps - slack, (rec.role, len(rec), skipped, n_steps)


def assert_never_faulted(*records: NodeRecord) -> None:
    """No fault/safe-hold/e-stop event and RUNNING on every step (appended for the netns
    and arm-sim tests); the message names the fault and the node's counters (e.g.
    ``skipped_periods`` after a VM stall)."""
    for rec in records:
        bad = [e for e in rec.meta["events"] if e["kind"] in ("fault", "safe_hold", "estop")]
        assert not bad, f"{rec.role} faulted: {bad}; counters {rec.meta['counters']}"
        assert (rec["safety_state"] == RUN_CODE).all(), (rec.role, rec.meta["counters"])
