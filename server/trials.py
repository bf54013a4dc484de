"""The ONLY place the server calls into :mod:`encbilat.trial` (the batch-trial backend).

A *trial backend* validates a run request and runs a lock-step trial. The server loads
one by the ``trial_backend`` setting (``"module:attr"``) — the default is
:class:`EncbilatTrialBackend`; tests may substitute a fake. Backends must be
importable in a fresh (spawned) worker process.

Example::

    >>> from server.trials import load_backend
    >>> backend = load_backend("server.trials:EncbilatTrialBackend")
    >>> type(backend).__name__
    'EncbilatTrialBackend'
"""

from __future__ import annotations

import importlib
import json
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from encbilat.errors import ConfigError
from encbilat.trial.ident import models_for_arm

__all__ = ["EncbilatTrialBackend", "TrialBackend", "TrialOutput", "load_backend",
           "record_to_array"]


@dataclass
class TrialOutput:
    """What a backend returns: the per-step record as an array plus metrics and events.

    Attributes:
        columns: column names; must contain ``t``.
        data: float64 array of shape ``(n_steps, len(columns))``.
        metrics: JSON-serializable metrics.
        events: list of dicts with ``step``, ``kind``, ``detail`` (optional ``t``).
        stopped: ``True`` if the trial ended early because ``stop`` was set.
        keys: public key info, list of dicts with node, epoch, group, fingerprint.
    """

    columns: list[str]
    data: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    stopped: bool = False
    keys: list[dict[str, Any]] = field(default_factory=list)


class TrialBackend(Protocol):
    """Validates requests (in the server) and runs trials (in a worker process)."""

    def scenarios(self) -> list[dict[str, Any]]:
        """Names and descriptions of the available scenarios."""
        ...

    def validate(self, request: dict[str, Any]) -> dict[str, Any]:
        """Return the normalized trial configuration or raise ``ValueError``
        (``encbilat.errors.ConfigError`` / ``OverflowRiskError``) with a clear message."""
        ...

    def run(
        self,
        config: dict[str, Any],
        *,
        progress: Callable[[float], None],
        stop: threading.Event,
    ) -> TrialOutput:
        """Run the trial described by a validated ``config``."""
        ...


def load_backend(spec: str) -> TrialBackend:
    """Instantiate the backend named ``"module:attr"`` (a class or a factory)."""
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"trial backend must look like 'module:attr'; got {spec!r}")
    obj = getattr(importlib.import_module(module_name), attr)
    return obj() if callable(obj) else obj


def record_to_array(record: Any) -> tuple[list[str], np.ndarray]:
    """Turn an ``encbilat.trial`` record (columnar) into ``(columns, (n, c) array)``."""
    columns = list(record.columns)
    data = record.data
    if isinstance(data, dict):
        arrays = [np.asarray(data[c], dtype=np.float64).reshape(-1) for c in columns]
        arr = np.column_stack(arrays) if arrays else np.empty((0, 0))
    else:
        arr = np.asarray(data, dtype=np.float64)
        if arr.dtype.names:  # structured array
            arr = np.column_stack([np.asarray(arr[c], np.float64) for c in columns])
        if arr.ndim == 2 and arr.shape[1] != len(columns) and arr.shape[0] == len(columns):
            arr = arr.T
    return columns, np.ascontiguousarray(arr, dtype=np.float64)


_REQUEST_TO_CONFIG = ("scenario", "mode", "group", "period_s", "duration_s", "seed",
                      "gamma_c", "gamma_p", "overrides", "f_model", "shadow", "arm")


def _preflight_overflow(cfg: Any) -> None:
    """Refuse γ/group combinations that could overflow, before a run row exists.

    ``run_trial`` checks this itself before its first step; doing it here turns the
    refusal into a 422 instead of a failed run (the library's one preflight,
    :meth:`encbilat.trial.TrialConfig.check_overflow`).
    """
    cfg.check_overflow()


class EncbilatTrialBackend:
    """The real backend: :func:`encbilat.trial.run_trial` in lock-step."""

    def _trial(self) -> Any:
        return importlib.import_module("encbilat.trial")

    def scenarios(self) -> list[dict[str, Any]]:
        """Every scenario preset with its description (if the preset has one)."""
        trial = self._trial()
        out = []
        for name in sorted(trial.SCENARIOS):
            sc = trial.SCENARIOS[name]
            # A Scenario: every preset has a description and a duration.
            out.append({"name": name, "description": str(sc.description),
                        "duration_s": float(sc.duration_s)})
        return out

    def _make_config(self, config: dict[str, Any], model_file: Path | None = None,
                     csv_file: Path | None = None) -> Any:
        trial = self._trial()
        kwargs = {k: config[k] for k in _REQUEST_TO_CONFIG if config.get(k) is not None}
        if config.get("trajectory_csv") and csv_file is not None:
            # The run's own copy of its (validated) trajectory, in a private temp dir:
            # the scenario reads that file and no path ever comes from a client.
            csv_file.write_text(str(config["trajectory_csv"]), encoding="utf-8")
            kwargs["overrides"] = {**(kwargs.get("overrides") or {}),
                                   "csv_path": str(csv_file)}
        model = config.get("plant_model")
        if model and "f_model" not in config:
            # The stored model must cover the run's arm (each joint in its family's
            # form) before anything starts; its other joints are not the arm's and
            # stay out of the f̂ file (which names exactly the arm's joints).
            arm = trial.TrialConfig(**kwargs).arm_params()
            f_hat = models_for_arm(model["coefficients"], arm)
            if model_file is not None:
                model_file.write_text(json.dumps({j: m.to_dict() for j, m in f_hat.items()}),
                                      encoding="utf-8")
                kwargs["f_model"] = str(model_file)
        return trial.TrialConfig(**kwargs)

    def validate(self, request: dict[str, Any]) -> dict[str, Any]:
        """Build a ``TrialConfig`` (which validates) and return the normalized values."""
        trial = self._trial()

        name = request.get("scenario")
        if name not in trial.SCENARIOS:
            raise ConfigError(
                f"unknown scenario {name!r}; expected one of {sorted(trial.SCENARIOS)}"
            )
        with tempfile.TemporaryDirectory(prefix="encbilat-validate-") as tmp:
            cfg = self._make_config(request, csv_file=Path(tmp) / "trajectory.csv")
            cfg.resolved_scenario()
        _preflight_overflow(cfg)
        out = dict(request)
        for k in ("period_s", "duration_s", "gamma_c", "gamma_p", "group", "mode", "seed"):
            v = getattr(cfg, k)  # TrialConfig fields
            if isinstance(v, int | float | str) and not isinstance(v, bool):
                out[k] = v
        return out

    def run(
        self,
        config: dict[str, Any],
        *,
        progress: Callable[[float], None],
        stop: threading.Event,
    ) -> TrialOutput:
        """Run ``encbilat.trial.run_trial`` and convert its result."""
        trial = self._trial()
        with tempfile.TemporaryDirectory(prefix="encbilat-model-") as tmp:
            cfg = self._make_config(config, Path(tmp) / "f_model.json",
                                    Path(tmp) / "trajectory.csv")
            result = trial.run_trial(cfg, progress=progress, stop=stop)
        columns, data = record_to_array(result.record)
        # a TrialResult: events are JSON-able dicts; a lock-step trial announces no keys
        # (its key pairs live only inside run_trial)
        events = [dict(e) for e in result.events]
        return TrialOutput(columns=columns, data=data, metrics=dict(result.metrics),
                           events=events, stopped=stop.is_set(), keys=[])
