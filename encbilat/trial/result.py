"""What a trial returns: its merged record, metrics, events and configuration.

Example:
    >>> from encbilat.trial import TrialResult
    >>> TrialResult.__name__
    'TrialResult'
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from encbilat.record import TrialRecord
    from encbilat.trial.config import TrialConfig

__all__ = ["TrialResult"]


@dataclass
class TrialResult:
    """What :func:`run_trial` returns.

    Attributes:
        record: the merged :class:`~encbilat.record.TrialRecord`.
        metrics: JSON-able metrics (:func:`~encbilat.trial.metrics.compute_metrics`).
        events: JSON-able event list (start, contact, saturation, stop, end...).
        config: the configuration that ran.
        nodes: the per-node records {"leader": ..., "follower": ...}.
    """

    record: TrialRecord
    metrics: dict[str, Any]
    events: list[dict[str, Any]]
    config: TrialConfig
    nodes: dict[str, Any] = field(default_factory=dict)
