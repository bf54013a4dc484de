"""Metrics of a run, computed from its :class:`~encbilat.record.TrialRecord` only.

Keys (JSON-able; ``None`` where a metric does not apply, e.g. δ in plaintext mode):

- ``tracking_error_max_deg`` / ``tracking_error_rms_deg``: {joint: ...} of θ_l − θ_f, for
  every joint of the record (the seed arm: yaw, pitch);
- ``free_tau_f_max_nm``: max |τ̂_e,f| over samples not in contact (both axes), with
  ``free_tau_f_max_nm_by_axis`` {joint: ...};
- ``contact_force_residual_max_nm``: max |τ̂_e,l + τ̂_e,f| on the block's axis while in
  contact (None without contact); ``contact_tau_max_nm``: max |τ̂_e,f| there;
  ``contact_residual_ratio``: the residual relative to the contact torque;
- ``sink_deg``: deepest sink of the follower into the block (0 without one);
- ``compute_ms_mean`` / ``compute_ms_p99``: {leader, follower} controller time per step;
- ``quantization_error_max_a``: max |δ| over both sides and axes;
- ``deadline_misses`` (0 in lock-step), ``stale_inputs``;
- ``saturation_events`` (rising edges of the saturation flags), ``saturation_steps``;
- ``contact_steps``, ``steps``, ``duration_s``.

Example:
    >>> from encbilat.trial import TrialConfig, run_trial
    >>> m = run_trial(TrialConfig(duration_s=0.5, f_model="true")).metrics
    >>> sorted(m["tracking_error_max_deg"])
    ['pitch', 'yaw']
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.record import TrialRecord

__all__ = ["compute_metrics"]


def _fmax(a: npt.NDArray[Any]) -> float | None:
    a = np.abs(a[np.isfinite(a)])
    return float(a.max()) if a.size else None


def _col(rec: TrialRecord, name: str, default: float = 0.0) -> npt.NDArray[np.float64]:
    if name in rec:
        return np.asarray(rec[name], dtype=float)
    return np.full(len(rec), default)


def _rising(flags: npt.NDArray[Any]) -> int:
    f = np.asarray(flags, dtype=np.int64) > 0
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def compute_metrics(record: TrialRecord, *, block_axis: str | None = None) -> dict[str, Any]:
    """All metrics of one run (see the module docstring for the keys).

    Args:
        record: the merged trial record.
        block_axis: the contact axis; default from ``record.meta["block"]`` or "yaw".
    """
    n = len(record)
    out: dict[str, Any] = {"steps": n}
    t = record["t"]
    out["duration_s"] = float(t[-1] - t[0]) if n > 1 else 0.0
    contact = _col(record, "contact") > 0
    if block_axis is None:
        blk = record.meta.get("block") if isinstance(record.meta, dict) else None
        block_axis = blk.get("axis", "yaw") if isinstance(blk, dict) else "yaw"
    emax: dict[str, float | None] = {}
    erms: dict[str, float | None] = {}
    free_by_axis: dict[str, float | None] = {}
    joints = record.joints
    for ax in joints:
        err = np.degrees(record[f"theta_l_{ax}"] - record[f"theta_f_{ax}"])
        err = err[np.isfinite(err)]
        emax[ax] = float(np.abs(err).max()) if err.size else None
        erms[ax] = float(np.sqrt(np.mean(err**2))) if err.size else None
        free_by_axis[ax] = _fmax(record[f"tau_f_{ax}"][~contact])
    out["tracking_error_max_deg"] = emax
    out["tracking_error_rms_deg"] = erms
    vals = [v for v in free_by_axis.values() if v is not None]
    out["free_tau_f_max_nm"] = max(vals) if vals else None
    out["free_tau_f_max_nm_by_axis"] = free_by_axis
    out["contact_steps"] = int(contact.sum())
    if contact.any():
        tl = record[f"tau_l_{block_axis}"][contact]
        tf = record[f"tau_f_{block_axis}"][contact]
        res = _fmax(tl + tf)
        tau = _fmax(tf)
        out["contact_force_residual_max_nm"] = res
        out["contact_tau_max_nm"] = tau
        out["contact_residual_ratio"] = (res / tau) if (res is not None and tau) else None
    else:
        out["contact_force_residual_max_nm"] = None
        out["contact_tau_max_nm"] = None
        out["contact_residual_ratio"] = None
    sink = _col(record, "sink_deg")
    sink = sink[np.isfinite(sink)]
    out["sink_deg"] = float(sink.max()) if sink.size else 0.0
    mean: dict[str, float | None] = {}
    p99: dict[str, float | None] = {}
    for side, s in (("leader", "l"), ("follower", "f")):
        c = record[f"compute_ms_{s}"]
        c = c[np.isfinite(c)]
        mean[side] = float(c.mean()) if c.size else None
        p99[side] = float(np.percentile(c, 99)) if c.size else None
    out["compute_ms_mean"] = mean
    out["compute_ms_p99"] = p99
    out["quantization_error_max_a"] = _fmax(
        np.concatenate([record[f"delta_{s}_{ax}"] for s in ("l", "f") for ax in joints])
    )
    out["deadline_misses"] = int(
        _col(record, "deadline_miss_l").sum() + _col(record, "deadline_miss_f").sum()
    )
    out["stale_inputs"] = int(
        _col(record, "stale_input_l").sum() + _col(record, "stale_input_f").sum()
    )
    sat_cols = [f"sat_{s}_{ax}" for s in ("l", "f") for ax in joints]
    out["saturation_events"] = sum(_rising(_col(record, c)) for c in sat_cols)
    out["saturation_steps"] = {c[4:]: int(_col(record, c).sum()) for c in sat_cols}
    # JSON: no NaN/inf
    for k, v in list(out.items()):
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
    return out
