"""Columnar records: one per node (side) and one per trial (both sides merged by step).

:class:`NodeRecord` — one row per control step of one side, columns :data:`NODE_COLUMNS`
(angles rad, speeds rad/s, currents A, torques Nm, times ms). Columns a node does not
produce keep their defaults (NaN for measurements, 0 for flags/counters), so lock-step
trials and real-time nodes write the same format; extra columns may be appended.

:class:`TrialRecord` — leader and follower merged by step into exactly
:data:`TRIAL_COLUMNS` (the CSV the plotting and storage code read), followed by extra
columns (step, hand target, contact flag, block sink, commanded currents, flags...).

Both have ``columns``, ``to_csv(path)``, ``from_csv(path)``, ``to_npz(path)``,
``from_npz(path)`` and a JSON-able ``summary()``.

Example:
    >>> import numpy as np
    >>> b = NodeRecordBuilder("leader")
    >>> b.append({"step": 0, "t": 0.0, "theta_yaw": 0.1})
    >>> rec = b.build()
    >>> rec["theta_yaw"][0], np.isnan(rec["theta_pitch"][0]), int(rec["deadline_miss"][0])
    (np.float64(0.1), np.True_, 0)
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.errors import ConfigError
from encbilat.steprow import JOINTS, StepRow

__all__ = [
    "INT_COLUMNS",
    "NODE_COLUMNS",
    "SCENE_COLUMNS",
    "TRIAL_COLUMNS",
    "NodeRecord",
    "NodeRecordBuilder",
    "TrialRecord",
    "column_meta",
    "contact_columns",
]

Array = npt.NDArray[Any]

#: Per-node columns, in order: :class:`~encbilat.steprow.StepRow`'s fields × the joints.
NODE_COLUMNS: tuple[str, ...] = StepRow.columns(JOINTS)
#: Columns stored as integers (default 0); all others are float (default NaN).
INT_COLUMNS: frozenset[str] = frozenset(
    {"step", "sat_yaw", "sat_pitch", "deadline_miss", "stale_input", "safety_state",
     "key_epoch", "contact", "sat_l_yaw", "sat_l_pitch", "sat_f_yaw", "sat_f_pitch",
     "deadline_miss_l", "deadline_miss_f", "stale_input_l", "stale_input_f",
     "key_epoch_l", "key_epoch_f"}
)  # fmt: skip
#: The trial CSV's leading columns, exactly in this order.
TRIAL_COLUMNS: tuple[str, ...] = (
    "t",
    "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
    "tau_l_yaw", "tau_f_yaw", "tau_l_pitch", "tau_f_pitch",
    "i_l_yaw", "i_f_yaw", "i_l_pitch", "i_f_pitch",
    "delta_l_yaw", "delta_f_yaw", "delta_l_pitch", "delta_f_pitch",
    "compute_ms_l", "compute_ms_f",
)  # fmt: skip
# trial column -> (side, node column) for the merged part
_TRIAL_FROM_NODE: dict[str, tuple[str, str]] = {"t": ("l", "t")}
for _ax in ("yaw", "pitch"):
    for _s in ("l", "f"):
        _TRIAL_FROM_NODE[f"theta_{_s}_{_ax}"] = (_s, f"theta_{_ax}")
        _TRIAL_FROM_NODE[f"tau_{_s}_{_ax}"] = (_s, f"tau_e_{_ax}")
        _TRIAL_FROM_NODE[f"i_{_s}_{_ax}"] = (_s, f"i_{_ax}")
        _TRIAL_FROM_NODE[f"delta_{_s}_{_ax}"] = (_s, f"delta_{_ax}")
_TRIAL_FROM_NODE["compute_ms_l"] = ("l", "compute_ms")
_TRIAL_FROM_NODE["compute_ms_f"] = ("f", "compute_ms")
#: Scene columns of every trial record, right after the node extras: the leader's hand
#: target (rad), the operator's push (Nm), the contact flag and the follower's sink into
#: the block (deg). ONE definition for the lock-step runner and the real-time nodes:
#: contact and sink are functions of the follower's recorded angle and the block only
#: (:func:`contact_columns`), so both paths compute them the same way.
SCENE_COLUMNS: tuple[str, ...] = ("target_l_yaw", "target_l_pitch", "push_nm", "contact",
                                  "sink_deg")
# extra node columns carried into the trial record (after TRIAL_COLUMNS)
_TRIAL_EXTRA_FROM_NODE: tuple[tuple[str, str, str], ...] = tuple(
    (f"{name}_{s}_{ax}", s, f"{name}_{ax}")
    for name in ("omega", "i_cmd", "tau_d", "f_hat", "sat")
    for s in ("l", "f")
    for ax in ("yaw", "pitch")
) + tuple(
    (f"{name}_{s}", s, name)
    for name in ("deadline_miss", "stale_input", "jitter_ms", "key_epoch")
    for s in ("l", "f")
)


def contact_columns(theta_f: npt.ArrayLike, block: Any) -> dict[str, Array]:
    """``contact`` (0/1) and ``sink_deg`` per step from the follower's angle on the block axis.

    ``block`` is an :class:`encbilat.plant.environment.Block` (or anything with
    ``penetration(theta) -> rad``); None (free space) gives no contact.
    """
    th = np.asarray(theta_f, dtype=np.float64).reshape(-1)
    if block is None:
        return {"contact": np.zeros(th.shape[0], np.int64),
                "sink_deg": np.zeros(th.shape[0])}
    pen = np.array([block.penetration(float(v)) if v == v else 0.0 for v in th.tolist()])
    return {"contact": (pen > 0.0).astype(np.int64), "sink_deg": np.degrees(pen)}


def _dtype(col: str) -> type:
    return np.int64 if col in INT_COLUMNS else np.float64


def _default(col: str) -> float:
    return 0 if col in INT_COLUMNS else math.nan


def _columnar(columns: Sequence[str], data: Mapping[str, npt.ArrayLike]) -> dict[str, Array]:
    out: dict[str, Array] = {}
    n = None
    for c in columns:
        if c not in data:
            continue
        arr: np.ndarray = np.asarray(data[c], dtype=_dtype(c))
        if arr.ndim != 1:
            raise ConfigError(f"record column {c!r}: expected 1-D data, got shape {arr.shape}")
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            raise ConfigError(f"record column {c!r}: length {arr.shape[0]}, expected {n}")
        out[c] = arr
    n = n or 0
    return {c: out[c] if c in out else np.full(n, _default(c), dtype=_dtype(c)) for c in columns}


def _write_csv(path: str | Path, columns: Sequence[str], data: Mapping[str, Array]) -> None:
    n = len(data[columns[0]]) if columns else 0
    with open(path, "w", newline="") as fh:
        fh.write(",".join(columns) + "\n")
        if n == 0:
            return
        cols = []
        for c in columns:
            a = data[c]
            if a.dtype.kind in "iub":
                cols.append([str(int(v)) for v in a])
            else:
                cols.append(["nan" if v != v else repr(float(v)) for v in a.tolist()])
        fh.writelines(",".join(row) + "\n" for row in zip(*cols))


def _read_csv(path: str | Path) -> tuple[list[str], dict[str, Array]]:
    with open(path) as fh:
        header = fh.readline().strip()
        if not header:
            raise ConfigError(f"{path}: empty CSV (expected a header row)")
        columns = header.split(",")
        rows = [line.rstrip("\n").split(",") for line in fh if line.strip()]
    for i, r in enumerate(rows):
        if len(r) != len(columns):
            raise ConfigError(f"{path}: row {i + 2} has {len(r)} fields, expected {len(columns)}")
    data: dict[str, Array] = {}
    for j, c in enumerate(columns):
        vals = [r[j] for r in rows]
        if c in INT_COLUMNS:
            data[c] = np.array([int(float(v)) for v in vals], dtype=np.int64)
        else:
            data[c] = np.array([float(v) for v in vals], dtype=np.float64)
    return columns, data


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    return v


class _Columnar:
    _data: dict[str, Array]
    meta: dict[str, Any]

    @property
    def columns(self) -> list[str]:
        """Column names in order."""
        return list(self._data)

    @property
    def data(self) -> dict[str, Array]:
        """Column name → 1-D array (the record's own arrays)."""
        return self._data

    def __len__(self) -> int:
        return len(next(iter(self._data.values()))) if self._data else 0

    def __getitem__(self, col: str) -> Array:
        try:
            return self._data[col]
        except KeyError:
            raise KeyError(f"no column {col!r}; columns are {self.columns}") from None

    def __contains__(self, col: object) -> bool:
        return col in self._data

    def to_csv(self, path: str | Path) -> None:
        """Write a CSV (header row, then one row per step; floats round-trip exactly)."""
        _write_csv(path, self.columns, self._data)

    def to_npz(self, path: str | Path) -> None:
        """Write a compressed .npz (one array per column, plus ``__meta__`` JSON)."""
        arrays: dict[str, Any] = {"__meta__": np.array(json.dumps(_json_safe(self.meta))),
                                  **self._data}
        np.savez_compressed(
            path, **arrays
        )

    @staticmethod
    def _load_npz(path: str | Path) -> tuple[dict[str, Array], dict[str, Any]]:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"])) if "__meta__" in z.files else {}
            data = {k: z[k] for k in z.files if k != "__meta__"}
        return data, meta


class NodeRecord(_Columnar):
    """One side's per-step record (see the module docstring).

    Args:
        role: "leader" or "follower".
        data: column → values; missing :data:`NODE_COLUMNS` get defaults; extra
            columns are kept after them.
        meta: JSON-able metadata (period, mode, ...).
    """

    def __init__(
        self, role: str, data: Mapping[str, npt.ArrayLike], meta: dict[str, Any] | None = None
    ) -> None:
        self.role = role
        extra = [c for c in data if c not in NODE_COLUMNS]
        self._data = _columnar(list(NODE_COLUMNS) + extra, data)
        self.meta = dict(meta or {})
        self.meta.setdefault("role", role)

    @classmethod
    def from_csv(cls, path: str | Path, role: str = "leader") -> NodeRecord:
        """Read a record written by :meth:`to_csv`."""
        _, data = _read_csv(path)
        return cls(role, data)

    @classmethod
    def from_npz(cls, path: str | Path) -> NodeRecord:
        """Read a record written by :meth:`to_npz` (role and meta restored)."""
        data, meta = cls._load_npz(path)
        return cls(str(meta.get("role", "leader")), data, meta)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary: steps, duration, compute time, saturations, misses."""
        n = len(self)
        cm = self["compute_ms"]
        finite = cm[np.isfinite(cm)]
        return _json_safe(
            {
                "role": self.role,
                "steps": n,
                "t_end": float(self["t"][-1]) if n else 0.0,
                "compute_ms_mean": float(finite.mean()) if finite.size else None,
                "compute_ms_p99": float(np.percentile(finite, 99)) if finite.size else None,
                "saturated_steps": int(self["sat_yaw"].sum() + self["sat_pitch"].sum()),
                "deadline_misses": int(self["deadline_miss"].sum()),
                "stale_inputs": int(self["stale_input"].sum()),
            }
        )


class NodeRecordBuilder:
    """Collects rows cheaply during a run; :meth:`build` makes the :class:`NodeRecord`.

    Rows are :class:`~encbilat.steprow.StepRow` via :meth:`append_step` (the stepping
    loops), dicts (missing columns get defaults) via :meth:`append`, or tuples in
    ``columns`` order via :meth:`append_row`.
    """

    def __init__(self, role: str, columns: Sequence[str] = NODE_COLUMNS,
                 meta: dict[str, Any] | None = None) -> None:  # fmt: skip
        self.role = role
        self.columns = tuple(columns)
        self.meta = dict(meta or {})
        self._rows: list[tuple[Any, ...]] = []
        self._index = {c: i for i, c in enumerate(self.columns)}
        self._defaults = tuple(_default(c) for c in self.columns)

    def __len__(self) -> int:
        return len(self._rows)

    def append_row(self, row: tuple[Any, ...]) -> None:
        """Append one step as a tuple in column order (e.g. ``StepRow.values()``)."""
        self._rows.append(row)

    def append_step(self, row: StepRow) -> None:
        """Append one :class:`~encbilat.steprow.StepRow` (its values in column order)."""
        self._rows.append(row.values())

    def append(self, values: Mapping[str, Any]) -> None:
        """Append one step given as ``{column: value}``; absent columns get defaults."""
        row = list(self._defaults)
        idx = self._index
        for k, v in values.items():
            if k not in idx:
                raise ConfigError(f"record: unknown column {k!r}; known: {list(self.columns)}")
            row[idx[k]] = v
        self._rows.append(tuple(row))

    def build(self) -> NodeRecord:
        """The :class:`NodeRecord` of every step appended so far."""
        if self._rows:
            cols = list(zip(*self._rows))
            data: dict[str, Sequence[Any]] = {c: cols[i] for i, c in enumerate(self.columns)}
        else:
            data = {c: [] for c in self.columns}
        return NodeRecord(self.role, data, self.meta)


class TrialRecord(_Columnar):
    """Both sides merged by step: :data:`TRIAL_COLUMNS` first, then extra columns.

    Args:
        data: column → values; all of :data:`TRIAL_COLUMNS` are required.
        meta: JSON-able metadata (scenario, period, mode, ...).
    """

    def __init__(
        self, data: Mapping[str, npt.ArrayLike], meta: dict[str, Any] | None = None
    ) -> None:
        missing = [c for c in TRIAL_COLUMNS if c not in data]
        if missing:
            raise ConfigError(f"TrialRecord: missing column(s) {missing}")
        extra = [c for c in data if c not in TRIAL_COLUMNS]
        self._data = _columnar(list(TRIAL_COLUMNS) + extra, data)
        self.meta = dict(meta or {})

    @classmethod
    def from_nodes(
        cls,
        leader: NodeRecord,
        follower: NodeRecord,
        extras: Mapping[str, npt.ArrayLike] | None = None,
        meta: dict[str, Any] | None = None,
        *,
        block: Any = None,
        block_axis: str = "yaw",
    ) -> TrialRecord:
        """Merge by step (steps present in both); ``extras`` are indexed like ``leader``.

        Every :data:`SCENE_COLUMNS` column is present: from ``extras`` when given (the
        lock-step runner), else ``contact``/``sink_deg`` from ``block`` on
        ``block_axis`` via :func:`contact_columns` (the real-time nodes) and NaN targets.
        """
        sl, sf = leader["step"], follower["step"]
        common, il, jf = np.intersect1d(sl, sf, assume_unique=False, return_indices=True)
        side = {"l": (leader, il), "f": (follower, jf)}
        data: dict[str, Array] = {}
        for col, (s, ncol) in _TRIAL_FROM_NODE.items():
            rec, idx = side[s]
            data[col] = rec[ncol][idx]
        data["step"] = common
        for col, s, ncol in _TRIAL_EXTRA_FROM_NODE:
            rec, idx = side[s]
            data[col] = rec[ncol][idx]
        for col, vals in (extras or {}).items():
            arr = np.asarray(vals)
            if arr.shape[0] != len(leader):
                raise ConfigError(
                    f"TrialRecord.from_nodes: extra column {col!r} has {arr.shape[0]} rows, "
                    f"expected {len(leader)} (one per leader step)"
                )
            data[col] = arr[il]
        derived = {} if "contact" in data else \
            contact_columns(data[f"theta_f_{block_axis}"], block)
        for col in SCENE_COLUMNS:  # always all of them, in this order
            if col not in data:
                data[col] = derived.get(col, np.full(common.shape[0], _default(col),
                                                     dtype=_dtype(col)))
        return cls(data, meta)

    @classmethod
    def from_csv(cls, path: str | Path) -> TrialRecord:
        """Read a trial CSV written by :meth:`to_csv`."""
        _, data = _read_csv(path)
        return cls(data)

    @classmethod
    def from_npz(cls, path: str | Path) -> TrialRecord:
        """Read a record written by :meth:`to_npz` (meta restored)."""
        data, meta = cls._load_npz(path)
        return cls(data, meta)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary: steps, duration, columns and metadata."""
        n = len(self)
        return _json_safe(
            {
                "steps": n,
                "t_end": float(self["t"][-1]) if n else 0.0,
                "columns": self.columns,
                "meta": self.meta,
            }
        )


# quantity -> (unit, symbol, description, display unit, display scale, kind)
_QUANTITIES: dict[str, tuple[str, str, str, str, float, str]] = {
    "t": ("s", "time", "time", "s", 1.0, "time"),
    "step": ("", "k", "control step", "", 1.0, "counter"),
    "theta": ("rad", "θ", "joint angle", "°", 180.0 / math.pi, "signal"),
    "omega": ("rad/s", "ω", "joint speed", "°/s", 180.0 / math.pi, "signal"),
    "i": ("A", "i", "motor current (applied)", "A", 1.0, "signal"),
    "i_cmd": ("A", "i_cmd", "motor current (commanded)", "A", 1.0, "signal"),
    "tau": ("Nm", "τ̂e", "reaction torque estimate", "Nm", 1.0, "signal"),
    "tau_e": ("Nm", "τ̂e", "reaction torque estimate", "Nm", 1.0, "signal"),
    "tau_d": ("Nm", "τ̂d", "disturbance torque estimate", "Nm", 1.0, "signal"),
    "delta": ("A", "δ", "current quantization error", "A", 1.0, "signal"),
    "f_hat": ("Nm", "f̂", "identified gravity/spring/friction torque", "Nm", 1.0, "signal"),
    "compute_ms": ("ms", "compute", "compute time per step", "ms", 1.0, "timing"),
    "jitter_ms": ("ms", "jitter", "period start jitter", "ms", 1.0, "timing"),
    "sat": ("", "sat", "current saturated (flag)", "", 1.0, "flag"),
    "deadline_miss": ("", "miss", "deadline missed (flag)", "", 1.0, "flag"),
    "stale_input": ("", "stale", "no fresh peer input (flag)", "", 1.0, "flag"),
    "safety_state": ("", "safety", "safety state code", "", 1.0, "flag"),
    "key_epoch": ("", "epoch", "key epoch", "", 1.0, "counter"),
    "target": ("rad", "θ*", "operator hand target", "°", 180.0 / math.pi, "signal"),
    "push_nm": ("Nm", "push", "operator push torque", "Nm", 1.0, "signal"),
    "contact": ("", "contact", "follower in contact with the block (flag)", "", 1.0, "flag"),
    "sink_deg": ("°", "sink", "block penetration", "°", 1.0, "signal"),
}
_SIDES = {"l": "leader", "f": "follower"}
# quantities plotted by default (the others are one click away in the signal chooser)
_PRIMARY = frozenset({"theta", "tau", "tau_e", "i", "delta", "compute_ms", "sink_deg"})


def _parse_column(name: str) -> tuple[str | None, str | None, str | None]:
    """``name`` → (quantity, side, joint); quantity None when the name is not known."""
    base, joint = name, None
    for ax in ("yaw", "pitch"):
        if base.endswith(f"_{ax}"):
            base, joint = base[: -len(ax) - 1], ax
            break
    side = None
    if base[-2:] in ("_l", "_f") and base[:-2] in _QUANTITIES:
        base, side = base[:-2], _SIDES[base[-1]]
    if base in _QUANTITIES:
        return base, side, joint
    return None, side, joint


def column_meta(columns: Iterable[str]) -> list[dict[str, Any]]:
    """Metadata of record columns: the one table the API, console and CSV header use.

    Each entry has ``name``, ``unit`` (as stored, SI or ms), ``label`` (symbol, joint,
    side), ``joint`` ("yaw"/"pitch"/None), ``side`` ("leader"/"follower"/None), plus
    ``symbol``, ``quantity``, ``description``, ``kind`` (signal, timing, flag, counter, time) and
    ``display_unit``/``display_scale`` (angles are stored in rad, shown in °) and
    ``primary`` (plotted by default; the rest are offered by the signal chooser). Unknown
    columns get an empty unit and their name as label, so nothing is dropped.

    Example:
        >>> m = column_meta(["t", "theta_l_yaw", "i_f_pitch", "mystery"])
        >>> [(c["name"], c["unit"], c["side"], c["joint"]) for c in m]
        ... # doctest: +NORMALIZE_WHITESPACE
        [('t', 's', None, None), ('theta_l_yaw', 'rad', 'leader', 'yaw'),
         ('i_f_pitch', 'A', 'follower', 'pitch'), ('mystery', '', None, None)]
        >>> m[1]["label"], m[1]["display_unit"]
        ('θ yaw, leader', '°')
    """
    out: list[dict[str, Any]] = []
    for name in columns:
        q, side, joint = _parse_column(str(name))
        if q is None:
            out.append({"name": name, "unit": "", "label": str(name).replace("_", " "),
                        "symbol": str(name),
                        "joint": joint, "side": side, "quantity": None, "description": "",
                        "kind": "other", "display_unit": "", "display_scale": 1.0,
                        "primary": False})
            continue
        unit, sym, desc, dunit, dscale, kind = _QUANTITIES[q]
        label = ", ".join(x for x in (" ".join(x for x in (sym, joint) if x), side) if x)
        out.append({"name": name, "unit": unit, "label": label, "joint": joint, "side": side,
                    "symbol": sym,
                    "quantity": "tau_e" if q == "tau" else q, "description": desc,
                    "kind": kind, "display_unit": dunit, "display_scale": dscale,
                    "primary": q in _PRIMARY})
    return out


def stack_rows(rows: Iterable[Mapping[str, Any]]) -> dict[str, list[Any]]:
    """Helper: list of dict rows → dict of column lists."""
    out: dict[str, list[Any]] = {}
    for r in rows:
        for k, v in r.items():
            out.setdefault(k, []).append(v)
    return out
