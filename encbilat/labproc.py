"""``encbilat serve`` in a subprocess: the one start-up helper of tests and benchmarks.

Starts the real lab server on a free loopback port with its own SQLite file, waits until
it answers ``GET /api/v1/health``, reads the admin token it prints once (kept out of the
kept log), and stops it by signal. Uses the standard library only (no httpx), so it is
light to import.

Example::

    >>> srv = LabProcess(tmp_path).start()           # doctest: +SKIP
    >>> srv.url, srv.token.startswith("ebt_")          # doctest: +SKIP
    >>> srv.stop()                                     # doctest: +SKIP
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from encbilat.link.ports import free_port

__all__ = ["LabProcess", "wait_until"]

T = TypeVar("T")
_TOKEN = re.compile(r"admin token: (ebt_\S+)")


def wait_until(cond: Callable[[], T], timeout_s: float = 30.0, what: str = "condition",
               poll_s: float = 0.05) -> T:
    """Call ``cond`` every ``poll_s`` until it returns something truthy; return that.

    Raises:
        TimeoutError: ``cond`` stayed falsy for ``timeout_s`` (the message names ``what``).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class LabProcess:
    """The lab server (``python -m encbilat.cli serve``) in a subprocess on 127.0.0.1.

    Args:
        workdir: the working directory; the database is ``workdir/lab.db`` unless ``db``.
        db: the SQLite file.
        recovery_dir: passed as ``--recovery-dir`` (``None``: the server's default).
        env: extra environment variables (settings such as ``ENCBILAT_VISER_ENABLED``).
        args: extra ``serve`` arguments (``["--log-level", "warning"]``).
        cwd: the process's working directory (default ``workdir``).
    """

    def __init__(self, workdir: Path, *, db: Path | None = None,
                 recovery_dir: Path | None = None, env: Mapping[str, str] | None = None,
                 args: Sequence[str] = (), cwd: Path | None = None) -> None:
        self.workdir = Path(workdir)
        self.db = Path(db) if db is not None else self.workdir / "lab.db"
        self.recovery_dir = recovery_dir
        self.extra_env = dict(env or {})
        self.args = list(args)
        self.cwd = Path(cwd) if cwd is not None else self.workdir
        self.port = 0
        self.token: str | None = None
        # The server's output as printed (tests check that the admin token appears exactly
        # once); :meth:`log_tail`, which goes into error messages, redacts it.
        self.lines: list[str] = []
        self.proc: subprocess.Popen[str] | None = None

    @property
    def url(self) -> str:
        """``http://127.0.0.1:<port>`` (the port is chosen by :meth:`start`)."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def admin_token(self) -> str | None:
        """The admin token the server printed at its first start (``None`` if none)."""
        return self.token

    def start(self, timeout_s: float = 60.0) -> LabProcess:
        """Start the server and wait until it serves; raise with its log if it does not."""
        self.port = free_port()
        self.lines = []
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.extra_env}
        cmd = [sys.executable, "-m", "encbilat.cli", "serve", "--port", str(self.port),
               "--db", str(self.db),
               *(["--recovery-dir", str(self.recovery_dir)] if self.recovery_dir else []),
               *self.args]
        self.proc = subprocess.Popen(  # noqa: S603 - our own interpreter and module
            cmd, cwd=self.cwd, env=env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, bufsize=1)
        threading.Thread(target=self._pump, args=(self.proc,), daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not self._healthy():
            if self.proc.poll() is not None:
                raise RuntimeError("lab server exited:\n" + self.log_tail())
            if time.monotonic() >= deadline:
                self.stop()
                raise RuntimeError("lab server did not start:\n" + self.log_tail())
            time.sleep(0.05)
        return self

    def _pump(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            m = _TOKEN.search(line)
            if m:
                self.token = m.group(1)
            self.lines.append(line)

    def _healthy(self) -> bool:
        # "console at" is printed after the token: once it is there, the token is read.
        if not any("console at" in ln for ln in self.lines):
            return False
        try:
            # an http:// URL this class built: no user-given scheme
            with urllib.request.urlopen(self.url + "/api/v1/health", timeout=2) as r:  # noqa: S310
                return bool(r.status == 200)
        except (urllib.error.URLError, OSError):
            return False

    def log_tail(self, n: int = 40) -> str:
        """The last ``n`` lines of the server's output (token redacted)."""
        return _TOKEN.sub("admin token: ebt_<redacted>", "".join(self.lines[-n:]))

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        """Signal the server, wait for it (kill after ``timeout_s``); its exit code."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return int(self.proc.returncode)

    def __enter__(self) -> LabProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: Any) -> None:
        self.stop()
