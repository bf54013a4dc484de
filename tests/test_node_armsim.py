"""Issue 4 acceptance: a real-time trial whose arms live behind ``encbilat arm-sim``.

Two ``encbilat arm-sim`` processes (leader with the scenario's operator, follower
with its environment) serve simulated arms over the remote-arm TCP protocol; two
supervised node processes drive them with ``"driver": {"kind": "remote", ...}``,
safe-128 encrypted, T = 10 ms, 3 s of free motion. The result must match the
in-process lock-step trial of the same scenario qualitatively: both within the
free-motion bounds, max errors within a factor ~3 of each other, the same operator
trajectory (similar RMS of θ_l). After the nodes disconnected, each bridge is still
serving and its arm is at zero current with the amplifiers off.
"""

from __future__ import annotations

import contextlib
import os
import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from encbilat.errors import DriverError
from encbilat.plant.remote import RemoteArmDriver
from encbilat.trial import TrialConfig
from encbilat.trial.runner import run_trial
from tests.node_helpers import (
    BOUND_DEG,
    PY,
    REPO,
    NodePair,
    assert_completed,
    assert_never_faulted,
    fresh_group_json,
    pair_configs,
    realtime_mask,
    tracking_error_deg,
)

PRIO = 10  # SCHED_FIFO priority of the step loops, as in the loopback test


def _can_fifo() -> bool:
    return shutil.which("chrt") is not None and os.geteuid() == 0


class ArmSimProc:
    """One ``encbilat arm-sim`` process on a loopback port chosen by the kernel."""

    def __init__(self, role: str, tmp: Path, scenario: str = "free-motion") -> None:
        self.role = role
        self.stderr_path = tmp / f"armsim-{role}.stderr"
        self._stderr = open(self.stderr_path, "w")
        env = dict(os.environ, PYTHONPATH=str(REPO))
        # The bridge answers every step of a node's loop: like a lab's hardware bridge
        # it runs SCHED_FIFO, just below the loops (as root; else normal priority).
        prefix = ["chrt", "-f", str(PRIO - 1)] if _can_fifo() else []
        self.proc = subprocess.Popen(
            [*prefix, PY, "-m", "encbilat.cli", "arm-sim", "--listen", "127.0.0.1:0",
             "--role", role, "--scenario", scenario],
            stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1,
            cwd=str(tmp), env=env)
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.port = self._wait_listening(timeout=20.0)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _wait_listening(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        seen = []
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"arm-sim {self.role}: no 'listening on' line within "
                                     f"{timeout} s; stdout {seen}; stderr:\n{self.stderr()}")
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"arm-sim {self.role} exited ({self.proc.poll()}) before "
                                     f"listening; stdout {seen}; stderr:\n{self.stderr()}")
            seen.append(line)
            if "listening on" in line:
                assert f"({self.role}, " in line, line
                host, _, port = line.rsplit(" ", 1)[1].strip().rpartition(":")
                assert host == "127.0.0.1", line
                return int(port)

    @property
    def address(self) -> str:
        """``127.0.0.1:PORT`` for a node config's driver."""
        return f"127.0.0.1:{self.port}"

    def stderr(self) -> str:
        """What the process wrote to stderr so far."""
        try:
            return self.stderr_path.read_text()[-4000:]
        except OSError:
            return ""

    def close(self) -> None:
        """Terminate (then kill) the process."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._reader.join(timeout=2)
        with contextlib.suppress(OSError, ValueError):
            if self.proc.stdout is not None:
                self.proc.stdout.close()
        self._stderr.close()


@pytest.fixture
def arm_sims(tmp_path: Path) -> Iterator[dict[str, ArmSimProc]]:
    sims: dict[str, ArmSimProc] = {}
    try:
        for role in ("leader", "follower"):
            sims[role] = ArmSimProc(role, tmp_path)
        yield sims
    finally:
        for sim in sims.values():
            sim.close()


def _rms_deg(x: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.square(np.asarray(x, dtype=float))))))


def test_trial_against_arm_sim_matches_lockstep(tmp_path: Path,
                                                arm_sims: dict[str, ArmSimProc]) -> None:
    group = fresh_group_json(128)
    # A 300 ms watchdog: a ~100 ms VM stall (steal time) must not hold the loop here.
    cfgs = pair_configs(tmp_path, group, duration_s=3.0, realtime_priority=PRIO,
                        watchdog_periods=30)
    for role in ("leader", "follower"):
        cfgs[role]["driver"] = {"kind": "remote", "address": arm_sims[role].address}
    with NodePair(cfgs, tmp_path) as pair:
        leader, follower = pair.wait_done(40)

    # The real-time run over the bridges.
    assert_completed(leader, follower, 300)
    assert_never_faulted(leader, follower)
    mask = realtime_mask(leader, follower)
    assert mask.sum() >= 100, f"only {mask.sum()} real-time steps (machine stalls)"
    err = tracking_error_deg(leader, follower, mask)
    err_all = tracking_error_deg(leader, follower)
    assert max(err_all.values()) < 15.0, err_all
    for rec in (leader, follower):
        link = rec.meta["link"]
        assert link["accepted"] >= 200, link
        assert sum(v for k, v in link.items() if k != "accepted") == 0, link
        # The arm really moved (the bridge integrated the currents it was sent).
        assert np.ptp(rec["theta_yaw"]) > np.radians(2.0), rec.role
        assert np.abs(rec["i_yaw"]).max() > 0, rec.role

    # The in-process lock-step trial of the same scenario.
    ref = run_trial(TrialConfig(scenario="free-motion", mode="plain", period_s=0.01,
                                duration_s=3))
    ref_err = ref.metrics["tracking_error_max_deg"]
    for ax, bound in BOUND_DEG.items():
        assert err[ax] <= bound, ("arm-sim run", ax, err, int(mask.sum()))
        assert ref_err[ax] <= bound, ("lock-step", ax, ref_err)
        # Qualitatively the same: within a factor ~3 (plus a floor for tiny errors).
        assert err[ax] <= 3.0 * ref_err[ax] + 0.05, (ax, err, ref_err)
        assert ref_err[ax] <= 3.0 * err[ax] + 0.05, (ax, err, ref_err)
        # The same operator trajectory: similar RMS of θ_l.
        rms_rt = _rms_deg(leader[f"theta_{ax}"])
        rms_ref = _rms_deg(ref.nodes["leader"][f"theta_{ax}"])
        assert rms_ref > 1.0, (ax, rms_ref)
        assert abs(rms_rt - rms_ref) <= 0.15 * rms_ref, (ax, rms_rt, rms_ref)

    # The nodes disconnected: each bridge still serves (a new client connects and
    # reads the arm where the node left it) and went to zero current, amplifiers off
    # (a write without enable() is refused by the disabled arm).
    for role, rec in (("leader", leader), ("follower", follower)):
        sim = arm_sims[role]
        assert sim.proc.poll() is None, (role, sim.stderr())
        probe = RemoteArmDriver("127.0.0.1", sim.port)
        try:
            angles = probe.read_angles()
            assert all(np.isfinite(angles)), (role, angles)
            last = (rec["theta_yaw"][-1], rec["theta_pitch"][-1])
            assert np.degrees(np.abs(np.subtract(angles, last))).max() < 1.0, \
                (role, angles, last)
            with pytest.raises(DriverError, match="disabled"):
                probe.write_currents(0.1, 0.1)
        finally:
            probe.close()
    for sim in arm_sims.values():
        sim.close()
        assert sim.proc.returncode is not None
        assert "Traceback" not in sim.stderr(), sim.stderr()
