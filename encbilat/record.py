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
    "is_int_column",
    "joints_of",
    "node_columns",
    "scene_columns",
    "trial_columns",
    "trial_record_columns",
]

Array = npt.NDArray[Any]

_SIDE_KEYS = ("l", "f")
# per-joint quantities of the trial CSV's leading block: trial name -> node name
_TRIAL_LEAD: tuple[tuple[str, str], ...] = (("theta", "theta"), ("tau", "tau_e"), ("i", "i"),
                                            ("delta", "delta"))  # fmt: skip
# per-joint node quantities carried into the trial record after the leading block
_TRIAL_EXTRA_PER_JOINT = ("omega", "i_cmd", "tau_d", "f_hat", "sat")
_TRIAL_EXTRA_PER_SIDE = ("deadline_miss", "stale_input", "jitter_ms", "key_epoch")
_INT_FIXED = frozenset({"step", "deadline_miss", "stale_input", "safety_state", "key_epoch",
                        "contact", "deadline_miss_l", "deadline_miss_f", "stale_input_l",
                        "stale_input_f", "key_epoch_l", "key_epoch_f"})  # fmt: skip


def node_columns(joints: Sequence[str] = JOINTS) -> tuple[str, ...]:
    """Per-node columns for an arm's joints: :class:`~encbilat.steprow.StepRow` × joints."""
    return StepRow.columns(joints)


def trial_columns(joints: Sequence[str] = JOINTS) -> tuple[str, ...]:
    """The trial CSV's leading columns for these joints, in order: ``t``, then θ, τ̂_e, i,
    δ per joint and side, then the compute times."""
    out = ["t"]
    for q, _ in _TRIAL_LEAD:
        out += [f"{q}_{s}_{j}" for j in joints for s in _SIDE_KEYS]
    return (*out, "compute_ms_l", "compute_ms_f")


def scene_columns(joints: Sequence[str] = JOINTS) -> tuple[str, ...]:
    """The scene columns of a trial record for these joints (see :data:`SCENE_COLUMNS`)."""
    return (*(f"target_l_{j}" for j in joints), "push_nm", "contact", "sink_deg")


def trial_record_columns(joints: Sequence[str] = JOINTS) -> tuple[str, ...]:
    """Every column a trial record of these joints has: :func:`trial_columns`, ``step``,
    the node extras and :func:`scene_columns` (what the API lists for an arm)."""
    extra = [f"{q}_{s}_{j}" for q in _TRIAL_EXTRA_PER_JOINT for j in joints for s in _SIDE_KEYS]
    extra += [f"{q}_{s}" for q in ("deadline_miss", "stale_input", "jitter_ms", "key_epoch")
              for s in _SIDE_KEYS]  # fmt: skip
    return (*trial_columns(joints), "step", *extra, *scene_columns(joints))


def is_int_column(col: str) -> bool:
    """Whether a record column is stored as an integer (flags, counters, steps)."""
    return col in _INT_FIXED or col.startswith("sat_")


def joints_of(columns: Iterable[str]) -> tuple[str, ...]:
    """The joint names of a trial record's columns (from its ``theta_l_<joint>`` columns),
    in column order; a node record's from its ``theta_<joint>`` columns."""
    cols = list(columns)
    out = tuple(c[len("theta_l_"):] for c in cols if c.startswith("theta_l_"))
    if not out:
        out = tuple(c[len("theta_"):] for c in cols
                    if c.startswith("theta_") and c[6:8] not in ("l_", "f_"))  # fmt: skip
    return out


def _trial_from_node(joints: Sequence[str]) -> dict[str, tuple[str, str]]:
    """trial column -> (side, node column) for the merged leading part."""
    m: dict[str, tuple[str, str]] = {"t": ("l", "t")}
    for q, nq in _TRIAL_LEAD:
        for j in joints:
            for s in _SIDE_KEYS:
                m[f"{q}_{s}_{j}"] = (s, f"{nq}_{j}")
    m["compute_ms_l"] = ("l", "compute_ms")
    m["compute_ms_f"] = ("f", "compute_ms")
    return m


def _trial_extra_from_node(joints: Sequence[str]) -> tuple[tuple[str, str, str], ...]:
    return tuple(
        (f"{name}_{s}_{j}", s, f"{name}_{j}")
        for name in _TRIAL_EXTRA_PER_JOINT for s in _SIDE_KEYS for j in joints
    ) + tuple((f"{name}_{s}", s, name) for name in _TRIAL_EXTRA_PER_SIDE for s in _SIDE_KEYS)


#: Per-node columns of the seed arm, in order: :class:`~encbilat.steprow.StepRow`'s
#: fields × the joints (:func:`node_columns` for any arm).
NODE_COLUMNS: tuple[str, ...] = node_columns(JOINTS)
#: The seed arm's integer columns (default 0); all others are float (default NaN).
#: Any arm: :func:`is_int_column`.
INT_COLUMNS: frozenset[str] = frozenset(
    c for c in (*NODE_COLUMNS, *_INT_FIXED,
                *(f"sat_{s}_{j}" for s in _SIDE_KEYS for j in JOINTS)) if is_int_column(c)
)  # fmt: skip
#: The seed arm's trial CSV leading columns, exactly in this order (:func:`trial_columns`).
TRIAL_COLUMNS: tuple[str, ...] = trial_columns(JOINTS)
#: Scene columns of every trial record, right after the node extras: the leader's hand
#: target per joint (rad), the operator's push (Nm), the contact flag and the follower's
#: sink into the block (deg); the seed arm's here, :func:`scene_columns` for any arm. ONE
#: definition for the lock-step runner and the real-time nodes: contact and sink are
#: functions of the follower's recorded angle and the block only (:func:`contact_columns`),
#: so both paths compute them the same way.
SCENE_COLUMNS: tuple[str, ...] = scene_columns(JOINTS)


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
    return np.int64 if is_int_column(col) else np.float64


def _default(col: str) -> float:
    return 0 if is_int_column(col) else math.nan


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
        if is_int_column(c):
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


def _resolve_joints(joints: Sequence[str] | None, meta: Mapping[str, Any],
                    data: Iterable[str]) -> tuple[str, ...]:
    """A record's joints: given, else ``meta["joints"]``, else the joints of ``data``'s
    columns (:func:`joints_of`), else the seed's."""
    if joints is None:
        joints = meta.get("joints") or joints_of(data) or JOINTS
    if isinstance(joints, str) or not all(isinstance(j, str) and j for j in joints):
        raise ConfigError(f"record joints: expected a list of joint names, got {joints!r}")
    return tuple(joints)


class NodeRecord(_Columnar):
    """One side's per-step record (see the module docstring).

    Args:
        role: "leader" or "follower".
        data: column → values; missing :func:`node_columns` get defaults; extra
            columns are kept after them.
        meta: JSON-able metadata (period, mode, ``joints``...).
        joints: the arm's joint names; default ``meta["joints"]``, else the joints of
            ``data``'s ``theta_<joint>`` columns, else the seed's.
    """

    def __init__(
        self, role: str, data: Mapping[str, npt.ArrayLike], meta: dict[str, Any] | None = None,
        *, joints: Sequence[str] | None = None,
    ) -> None:
        self.role = role
        self.meta = dict(meta or {})
        self.joints = _resolve_joints(joints, self.meta, data)
        cols = node_columns(self.joints)
        extra = [c for c in data if c not in cols]
        self._data = _columnar(list(cols) + extra, data)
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
                "saturated_steps": int(sum(self[f"sat_{j}"].sum() for j in self.joints)),
                "deadline_misses": int(self["deadline_miss"].sum()),
                "stale_inputs": int(self["stale_input"].sum()),
            }
        )


class NodeRecordBuilder:
    """Collects rows cheaply during a run; :meth:`build` makes the :class:`NodeRecord`.

    Rows are tuples in ``columns`` order via :meth:`append_row` (the stepping loops append
    :meth:`~encbilat.node.side.Side.row_values`, or ``StepRow.values()``), or dicts
    (missing columns get defaults) via :meth:`append`.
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
        return NodeRecord(self.role, data, self.meta, joints=joints_of(self.columns) or None)


class TrialRecord(_Columnar):
    """Both sides merged by step: :data:`TRIAL_COLUMNS` first, then extra columns.

    Args:
        data: column → values; all of :func:`trial_columns` (of the joints) are required.
        meta: JSON-able metadata (scenario, period, mode, ``joints``...).
        joints: the arm's joint names; default ``meta["joints"]``, else the joints of
            ``data``'s ``theta_l_<joint>`` columns, else the seed's.
    """

    def __init__(
        self, data: Mapping[str, npt.ArrayLike], meta: dict[str, Any] | None = None,
        *, joints: Sequence[str] | None = None,
    ) -> None:
        self.meta = dict(meta or {})
        self.joints = _resolve_joints(joints, self.meta, data)
        lead = trial_columns(self.joints)
        missing = [c for c in lead if c not in data]
        if missing:
            raise ConfigError(f"TrialRecord: missing column(s) {missing}")
        extra = [c for c in data if c not in lead]
        self._data = _columnar(list(lead) + extra, data)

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
        joints: Sequence[str] | None = None,
    ) -> TrialRecord:
        """Merge by step (steps present in both); ``extras`` are indexed like ``leader``.

        Every :data:`SCENE_COLUMNS` column is present: from ``extras`` when given (the
        lock-step runner), else ``contact``/``sink_deg`` from ``block`` on
        ``block_axis`` via :func:`contact_columns` (the real-time nodes) and NaN targets.
        """
        if joints is None:
            joints = leader.joints if isinstance(leader, NodeRecord) else JOINTS
        joints = tuple(joints)
        sl, sf = leader["step"], follower["step"]
        common, il, jf = np.intersect1d(sl, sf, assume_unique=False, return_indices=True)
        side = {"l": (leader, il), "f": (follower, jf)}
        data: dict[str, Array] = {}
        for col, (s, ncol) in _trial_from_node(joints).items():
            rec, idx = side[s]
            data[col] = rec[ncol][idx]
        data["step"] = common
        for col, s, ncol in _trial_extra_from_node(joints):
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
        for col in scene_columns(joints):  # always all of them, in this order
            if col not in data:
                data[col] = derived.get(col, np.full(common.shape[0], _default(col),
                                                     dtype=_dtype(col)))
        return cls(data, meta, joints=joints)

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


# per-joint quantities: their columns end in _<joint> (or _<side>_<joint>)
_PER_JOINT_Q = ("theta", "omega", "i", "i_cmd", "tau", "tau_e", "tau_d", "delta", "f_hat",
                "sat", "target")  # fmt: skip
# longest first, so "tau_e_yaw" is τ̂e of yaw, not "tau" with a joint "e_yaw"
_BY_LENGTH = sorted(_QUANTITIES, key=len, reverse=True)


def _parse_column(name: str) -> tuple[str | None, str | None, str | None]:
    """``name`` → (quantity, side, joint); quantity None when the name is not known.

    Joint names are whatever follows a per-joint quantity (and its side), so the columns
    of any arm parse: ``theta_l_elbow`` is θ of the elbow, leader.
    """
    if name in _QUANTITIES:
        return name, None, None
    for q in _BY_LENGTH:
        if not name.startswith(q + "_"):
            continue
        rest = name[len(q) + 1:]
        if rest in _SIDES:
            return q, _SIDES[rest], None
        if q not in _PER_JOINT_Q:
            continue
        side = None
        if rest[:2] in ("l_", "f_"):
            side, rest = _SIDES[rest[0]], rest[2:]
        if rest.isidentifier():
            return q, side, rest
    return None, None, None


def column_meta(columns: Iterable[str]) -> list[dict[str, Any]]:
    """Metadata of record columns: the one table the API, console and CSV header use.

    Each entry has ``name``, ``unit`` (as stored, SI or ms), ``label`` (symbol, joint,
    side), ``joint`` (the joint's name, e.g. "yaw", or None), ``side``
    ("leader"/"follower"/None), plus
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
