"""The one node-process supervisor (:mod:`encbilat.node.process`), with real child processes.

A real ``encbilat node`` runs a short plain trial under it; a node with a bad config
exits non-zero and its log explains why; a stand-in child (run through the argv
prefix) that ignores the stop command and SIGTERM is killed in the last step.
"""

from __future__ import annotations

import json
import signal
import stat
import sys
import threading
from pathlib import Path
from typing import Any

from encbilat.link import new_link_secret
from encbilat.node.pair import fresh_group_json, pair_configs
from encbilat.node.process import NodeProcess, describe_exit

# Prints the first stdin line back inside a JSON event, a line that is not JSON, then
# ignores SIGTERM and every command until it is killed.
STUBBORN = r"""
import json, signal, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
first = sys.stdin.readline()
print("not json", flush=True)
print(json.dumps({"type": "event", "kind": "got", "first": first.strip(),
                  "argv": sys.argv[1:]}), flush=True)
for _ in sys.stdin:
    pass
while True:
    time.sleep(1)
"""


class Collect:
    """Messages and the exit status reported by the supervisor's threads."""

    def __init__(self) -> None:
        self.messages: list[dict[str, Any]] = []
        self.rc: int | None = None
        self.exited = threading.Event()
        self.eof = threading.Event()

    def message(self, msg: dict[str, Any]) -> None:
        self.messages.append(msg)

    def exit(self, rc: int) -> None:
        self.rc = rc
        self.exited.set()

    def kinds(self) -> list[Any]:
        return [m.get("type") for m in self.messages]


def spawn(tmp: Path, cfg: dict[str, Any], seen: Collect, secret: bytes | None = None,
          **kw: Any) -> NodeProcess:
    path = tmp / f"{cfg['role']}.json"
    path.write_text(json.dumps(cfg))
    return NodeProcess(cfg["role"], path, tmp / f"{cfg['role']}.log",
                       secret or new_link_secret(),
                       on_message=seen.message, on_eof=seen.eof.set, on_exit=seen.exit,
                       cwd=tmp, **kw)


def test_real_nodes_run_report_and_stop_on_command(tmp_path: Path) -> None:
    cfgs = pair_configs(tmp_path, fresh_group_json(64), mode="plain", duration_s=60.0)
    seen = {r: Collect() for r in cfgs}
    secret = new_link_secret()
    procs = [spawn(tmp_path, cfgs[r], seen[r], secret=secret) for r in ("leader", "follower")]
    try:
        for p in procs:
            assert p.wait_ready(30), p.log_tail()
            assert p.alive() and p.returncode is None
            # Ready means it sent what only a built node sends.
            assert {"keys", "event", "heartbeat", "samples"} & set(seen[p.role].kinds())
        for p in procs:
            assert p.send({"cmd": "stop"})
        for p in procs:
            assert p.wait(30) == 0, p.log_tail()
            got = seen[p.role]
            assert got.exited.wait(10) and got.rc == 0
            assert got.eof.wait(10)
            assert "bye" in got.kinds()
            assert stat.S_IMODE(p.log_path.stat().st_mode) == 0o600
    finally:
        for p in procs:
            p.close()
    assert not procs[0].send({"cmd": "stop"})  # gone: False, no exception


def test_a_node_with_a_bad_config_exits_nonzero_and_the_log_says_why(tmp_path: Path) -> None:
    cfg = pair_configs(tmp_path, fresh_group_json(64), mode="plain")["leader"]
    cfg["period_s"] = -1.0
    seen = Collect()
    p = spawn(tmp_path, cfg, seen)
    try:
        assert not p.wait_ready(30)
        assert seen.exited.wait(30)
        assert seen.rc is not None and seen.rc > 0
        assert p.returncode == seen.rc
        assert "period_s" in p.log_tail()
        assert describe_exit(seen.rc) == f"exit code {seen.rc}"
    finally:
        p.close()


def test_a_child_that_ignores_stop_and_sigterm_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "stubborn.py"
    script.write_text(STUBBORN)
    cfg = {"role": "follower"}
    seen = Collect()
    secret = new_link_secret()
    path = tmp_path / "follower.json"
    path.write_text(json.dumps(cfg))
    p = NodeProcess("follower", path, tmp_path / "follower.log", secret,
                    on_message=seen.message, on_exit=seen.exit,
                    prefix=[sys.executable, str(script)], new_session=True)
    try:
        assert p.wait_ready(30)
        garbage, got = seen.messages[0], seen.messages[1]
        assert garbage == {"type": "garbage", "line": "not json\n"}
        # The link secret was the first stdin line; the node argv follows the prefix.
        assert json.loads(got["first"]) == {"cmd": "link_secret", "hex": secret.hex()}
        assert got["argv"][-5:] == ["node", "follower", "--config", str(path), "--supervised"]
        rc = p.stop(timeout=0.5)
        assert rc == -signal.SIGKILL
        assert describe_exit(rc) == f"killed by signal {signal.SIGKILL.value}"
        assert seen.exited.wait(10) and seen.rc == rc
    finally:
        p.close()
