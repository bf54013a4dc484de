"""The typed, validated configuration of one trial.

Example:
    >>> from encbilat.trial.config import TrialConfig
    >>> cfg = TrialConfig(scenario="hard-contact", period_s=0.001)
    >>> cfg.resolved_duration_s()
    9.0
    >>> TrialConfig(period_s=0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    encbilat.errors.ConfigError: TrialConfig.period_s: expected a sampling period ...
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from encbilat.errors import ConfigError
from encbilat.trial.scenario import Scenario, get_scenario

__all__ = ["F_MODEL_CHOICES", "MODES", "TrialConfig"]

MODES = ("plain", "encrypted")
#: f̂ choices: identified on the simulated arm (default), the seed's Table II, the arm's
#: true terms, none; anything else is a path to a JSON file {"yaw": {...}, "pitch": {...}}.
F_MODEL_CHOICES = ("identified", "seed", "true", "zero")


@dataclass(frozen=True)
class TrialConfig:
    """One trial.

    Attributes:
        scenario: a name from :data:`~encbilat.trial.SCENARIOS`.
        mode: "plain" or "encrypted".
        group: ElGamal group name for encrypted mode (default "ffdhe2048").
        period_s: control period T in s (0 < T ≤ 0.1).
        duration_s: trial length in s; None uses the scenario's default.
        seed: seed of the simulation's random parts (hand tremor); trials are
            deterministic for a given seed in plain mode.
        gamma_c, gamma_p: encoding scales of parameters and signals (encrypted mode).
        shadow: encrypted mode: run a plaintext shadow to report δ.
        f_model: f̂ source: "identified", "seed", "true", "zero" or a JSON path.
        overrides: scenario fields to change, e.g. ``{"block_stiffness": 500}``.
        rotate_every_steps: encrypted mode: both sides rotate their own key every this
            many steps, in lock-step (:mod:`~encbilat.trial.rotation`); None = never.
    """

    scenario: str = "free-motion"
    mode: str = "plain"
    group: str = "ffdhe2048"
    period_s: float = 0.02
    duration_s: float | None = None
    seed: int = 0
    gamma_c: float = 1e16
    gamma_p: float = 1e16
    shadow: bool = True
    f_model: str = "identified"
    overrides: dict[str, Any] = field(default_factory=dict)
    rotate_every_steps: int | None = None

    def __post_init__(self) -> None:
        get_scenario(self.scenario)  # unknown scenario -> ConfigError listing names
        if self.mode not in MODES:
            raise ConfigError(f"TrialConfig.mode: expected one of {list(MODES)}, got {self.mode!r}")
        if not isinstance(self.group, str) or not self.group:
            raise ConfigError(f"TrialConfig.group: expected a group name, got {self.group!r}")
        T = self.period_s
        if (
            isinstance(T, bool)
            or not isinstance(T, int | float)
            or not math.isfinite(T)
            or not (0 < T <= 0.1)
        ):
            raise ConfigError(
                f"TrialConfig.period_s: expected a sampling period in seconds (0 < T <= 0.1), "
                f"got {T!r}; fix: e.g. 0.02 for the seed's 20 ms"
            )
        d = self.duration_s
        if d is not None and (
            isinstance(d, bool) or not isinstance(d, int | float) or not math.isfinite(d) or d <= 0
        ):
            raise ConfigError(
                f"TrialConfig.duration_s: expected a positive duration in s or None, got {d!r}"
            )
        if d is not None and d < T:
            raise ConfigError(
                f"TrialConfig.duration_s ({d}) is shorter than one period ({T}); fix: run longer"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"TrialConfig.seed: expected an int >= 0, got {self.seed!r}")
        for name in ("gamma_c", "gamma_p"):
            g = getattr(self, name)
            if (
                isinstance(g, bool)
                or not isinstance(g, int | float)
                or not math.isfinite(g)
                or g < 1
            ):
                raise ConfigError(
                    f"TrialConfig.{name}: expected a finite scale >= 1, got {g!r}; fix: e.g. 1e16"
                )
        if not isinstance(self.shadow, bool):
            raise ConfigError(f"TrialConfig.shadow: expected True or False, got {self.shadow!r}")
        if not isinstance(self.f_model, str) or not self.f_model:
            raise ConfigError(
                f"TrialConfig.f_model: expected one of {list(F_MODEL_CHOICES)} or a JSON path, "
                f"got {self.f_model!r}"
            )
        if not isinstance(self.overrides, dict):
            raise ConfigError(
                f"TrialConfig.overrides: expected a dict of scenario fields, got {self.overrides!r}"
            )
        if self.rotate_every_steps is not None:
            from encbilat.trial.rotation import validate_rotation_steps

            validate_rotation_steps(self.rotate_every_steps)
            if self.mode != "encrypted":
                raise ConfigError(
                    f"TrialConfig.rotate_every_steps: key rotation needs mode 'encrypted', "
                    f"got mode {self.mode!r}; fix: mode='encrypted' or rotate_every_steps=None"
                )
        self.resolved_scenario()  # validates the overrides now, before anything runs

    def resolved_scenario(self) -> Scenario:
        """The scenario preset with :attr:`overrides` applied (validated)."""
        return get_scenario(self.scenario).with_overrides(self.overrides)

    def resolved_duration_s(self) -> float:
        """The trial length in s: :attr:`duration_s` or the scenario's default."""
        return float(self.duration_s if self.duration_s is not None else
                     self.resolved_scenario().duration_s)  # fmt: skip

    def n_steps(self) -> int:
        """Number of control steps."""
        return max(1, round(self.resolved_duration_s() / self.period_s))

    def check_overflow(self) -> None:
        """Encrypted mode: refuse γ_c, γ_p that could overflow the group (no-op in plain).

        Uses the same Φ and signal bounds as :func:`~encbilat.trial.run_trial`.

        Raises:
            OverflowRiskError: some |γ_c γ_p Φ_ij ξ_j| could reach q/2.
            ConfigError: the crypto package or the group is unavailable.
        """
        if self.mode != "encrypted":
            return
        from encbilat.control.bilateral import controller_matrix, signal_bounds
        from encbilat.plant.arm import DEFAULT_ARM
        from encbilat.trial.runner import CONTROLLER_PARAMS

        try:
            from encbilat.crypto import get_group
            from encbilat.crypto.overflow import check_overflow
        except ImportError as exc:
            raise ConfigError(f"mode 'encrypted' needs encbilat.crypto ({exc})") from exc
        group = get_group(self.group)
        for joint, params in CONTROLLER_PARAMS.items():
            phi = controller_matrix(params, self.period_s)
            bounds = signal_bounds(
                params, self.period_s, **DEFAULT_ARM.limits[joint].signal_bound_kwargs(f_max=2.0)
            )
            check_overflow(phi, self.gamma_c, self.gamma_p, bounds, group).raise_if_unsafe()

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (inverse of :meth:`from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrialConfig:
        """Build from :meth:`to_dict` output; unknown fields are a ConfigError."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"TrialConfig: unknown field(s) {unknown}; expected a subset of {sorted(names)}"
            )
        return cls(**data)
