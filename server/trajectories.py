"""Trajectory CSVs for ``trajectory: "csv"`` trials, without server-side file paths.

An API client never names a file on the server. A trajectory reaches a run in one of
two ways:

* **upload** (``POST /api/v1/trajectories``, operator): the CSV body is size-limited
  (``max_upload_bytes``), parsed and validated here, normalized and stored in the
  database; a run names it by ``trajectory_id``;
* **data_dir allow-list**: a run names ``trajectory_file`` = a bare file name inside the
  configured ``data_dir`` (no directories, no ``..``, no symlink leaving it).

Either way the run's config stores the normalized CSV text itself, so the run is
reproducible and the trial backend or node reads only a private copy it writes.
Errors never tell a missing file from an unreadable one.

CSV format: header ``t,theta[,push]`` (``t`` in s, strictly increasing, from 0;
``theta`` in degrees, the leader's yaw target; ``push`` in Nm, optional).

Example::

    >>> text, info = parse_trajectory_csv(b"t,theta\\n0,0\\n1,10\\n", max_rows=10, max_t_s=60)
    >>> info["n_rows"], info["t_end_s"]
    (2, 1.0)
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import re
import stat
from pathlib import Path
from typing import Any

__all__ = ["FILE_NAME_PATTERN", "TrajectoryError", "parse_trajectory_csv",
           "read_data_dir_file"]

FILE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}\.csv$"
"""A ``trajectory_file`` is a bare name: letters, digits, ``_ . -``, ending in ``.csv``."""
_NAME_RE = re.compile(FILE_NAME_PATTERN)
_MAX_ABS_THETA_DEG = 360.0
_MAX_ABS_PUSH_NM = 10.0


class TrajectoryError(ValueError):
    """A trajectory CSV that cannot be used (the message says what to fix)."""


def parse_trajectory_csv(data: bytes, *, max_rows: int,
                         max_t_s: float) -> tuple[str, dict[str, Any]]:
    """Validate a trajectory CSV and return (normalized CSV text, info).

    Raises:
        TrajectoryError: not UTF-8, wrong header, too many rows, a value that is not a
            finite number, t not strictly increasing from ≥ 0, t beyond ``max_t_s``,
            |theta| > 360°, |push| > 10 Nm.
    """
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise TrajectoryError("trajectory CSV: expected UTF-8 text") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip().lower() for h in next(reader)]
    except StopIteration:
        raise TrajectoryError("trajectory CSV: empty; expected a header t,theta[,push]") from None
    except csv.Error as exc:
        raise TrajectoryError(f"trajectory CSV: {exc}") from None
    if header not in (["t", "theta"], ["t", "theta", "push"]):
        raise TrajectoryError(
            "trajectory CSV: expected the header t,theta or t,theta,push; got "
            f"{','.join(header)!r}")
    rows: list[tuple[float, float, float]] = []
    try:
        for lineno, rec in enumerate(reader, start=2):
            if not rec or all(not c.strip() for c in rec):
                continue
            if len(rec) != len(header):
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: expected {len(header)} values, got {len(rec)}")
            if len(rows) >= max_rows:
                raise TrajectoryError(
                    f"trajectory CSV: more than {max_rows} rows (setting max_trajectory_rows)")
            try:
                vals = [float(c) for c in rec]
            except ValueError:
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: expected numbers, got {rec!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise TrajectoryError(f"trajectory CSV line {lineno}: values must be finite")
            t, theta = vals[0], vals[1]
            push = vals[2] if len(vals) > 2 else 0.0
            if t < 0 or t > max_t_s:
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: t={t} s is outside [0, {max_t_s}] s")
            if rows and t <= rows[-1][0]:
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: t must be strictly increasing")
            if abs(theta) > _MAX_ABS_THETA_DEG:
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: |theta| = {abs(theta)} deg exceeds 360")
            if abs(push) > _MAX_ABS_PUSH_NM:
                raise TrajectoryError(
                    f"trajectory CSV line {lineno}: |push| = {abs(push)} Nm exceeds "
                    f"{_MAX_ABS_PUSH_NM}")
            rows.append((t, theta, push))
    except csv.Error as exc:
        raise TrajectoryError(f"trajectory CSV: {exc}") from None
    if len(rows) < 2:
        raise TrajectoryError("trajectory CSV: expected at least 2 rows of t,theta")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["t", "theta", "push"])
    for t, theta, push in rows:
        w.writerow([repr(t), repr(theta), repr(push)])
    norm = out.getvalue()
    info = {"n_rows": len(rows), "t_end_s": rows[-1][0],
            "sha256": hashlib.sha256(norm.encode()).hexdigest()}
    return norm, info


def read_data_dir_file(data_dir: Path | None, name: str, *, max_bytes: int) -> bytes:
    """The bytes of ``data_dir/name`` for an allow-listed bare file name.

    Every failure (no data_dir, bad name, missing, unreadable, a directory, a symlink
    out of data_dir, too large) raises the same :class:`TrajectoryError`, so the answer
    never reveals whether some path exists.
    """
    refusal = TrajectoryError(
        f"trajectory_file {name!r} is not available: expected the name of a CSV file in "
        "the server's data_dir (or upload it: POST /api/v1/trajectories)")
    if data_dir is None or not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise refusal
    try:
        root = Path(os.path.realpath(data_dir))
        target = Path(os.path.realpath(root / name))
        if target.parent != root:
            raise refusal
        fd = os.open(target, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        raise refusal from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
            raise refusal
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(max_bytes + 1)
    except OSError:
        raise refusal from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise refusal
    return data
