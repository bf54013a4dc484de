"""The one overflow preflight: signal bounds from an arm's limits, and the check that
every encrypted product fits the group before a trial or a node starts.

Used by :meth:`encbilat.trial.TrialConfig.check_overflow` (lock-step runs and the
server), the real-time node's setup (:mod:`encbilat.node.plant`) and the server's
real-time budget preflight. The limits are any object with the five
:class:`SignalLimits` attributes (the plant's ``JointLimits``), so this module needs no
plant import.

Example:
    >>> from encbilat.control.params import SEED_YAW
    >>> from types import SimpleNamespace
    >>> lim = SimpleNamespace(theta_min=-1.0, theta_max=1.0, current_max=1.0,
    ...                       omega_max=10.0, tau_max=1.0)
    >>> xi_bounds(SEED_YAW, 0.01, lim).shape
    (11,)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from encbilat.control.bilateral import controller_matrix, signal_bounds
from encbilat.control.params import (
    F_MAX,
    ControllerParams,
    SignalLimits,
    signal_bound_kwargs,
)
from encbilat.crypto.group import Group
from encbilat.crypto.overflow import check_overflow
from encbilat.errors import ConfigError


class _LimitsByJoint(Protocol):
    def __getitem__(self, joint: str, /) -> SignalLimits: ...


__all__ = ["F_MAX", "SignalLimits", "check_overflow_preflight", "signal_bound_kwargs",
           "xi_bounds"]

def xi_bounds(params: ControllerParams, period_s: float, limits: SignalLimits,
              f_max: float = F_MAX) -> np.ndarray:
    """Bounds on |ξ| (shape (11,)) of one joint with these limits at ``period_s``."""
    return signal_bounds(params, period_s, **signal_bound_kwargs(limits, f_max))


def check_overflow_preflight(params: Mapping[str, ControllerParams], period_s: float,
                             gamma_c: float, gamma_p: float, group: Group,
                             limits: _LimitsByJoint, *,
                             f_max: float = F_MAX) -> dict[str, np.ndarray]:
    """Refuse γ_c, γ_p that could overflow ``group`` for any joint; the ξ bounds per joint.

    Raises:
        OverflowRiskError: some |γ_c γ_p Φ_ij ξ_j| could reach q/2 (the message names the
            entry, the γ's, the group and the fix).
        ConfigError: a joint of ``params`` has no limits.
    """
    bounds: dict[str, np.ndarray] = {}
    for joint, p in params.items():
        try:
            lim = limits[joint]
        except KeyError:
            raise ConfigError(f"overflow preflight: no limits for joint {joint!r}") from None
        bounds[joint] = xi_bounds(p, period_s, lim, f_max)
        phi = controller_matrix(p, period_s)
        check_overflow(phi, gamma_c, gamma_p, bounds[joint], group).raise_if_unsafe()
    return bounds
