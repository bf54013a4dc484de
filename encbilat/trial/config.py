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
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from encbilat.control.preflight import check_overflow_preflight
from encbilat.crypto.group import get_group
from encbilat.errors import ConfigError
from encbilat.plant.arm import ArmParams
from encbilat.plant.presets import arm_names, resolve_arm
from encbilat.trial.rotation import validate_rotation_steps
from encbilat.trial.scenario import SCENARIOS, Scenario, get_scenario

__all__ = ["CLI_MAX_DURATION_S", "F_MODEL_CHOICES", "MODES", "TIME_FIELDS", "TrialConfig",
           "check_time_limits"]

CLI_MAX_DURATION_S = 600.0
"""Longest trial ``encbilat trial`` runs without ``--allow-long`` (simulated seconds)."""

TIME_FIELDS: tuple[str, ...] = tuple(
    f.name for f in fields(Scenario) if f.name.endswith("_s"))
"""Scenario fields that are times in s (``duration_s``, ``push_start_s``, ...): each is
bounded by the duration limit whether it comes top-level or through ``overrides``."""


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def check_time_limits(
    duration_s: Any,
    overrides: Mapping[str, Any] | None,
    *,
    max_duration_s: float,
    scenario: str | None = None,
    limit_name: str = "setting max_duration_s",
) -> float | None:
    """The one check of every duration of a trial request, top-level and overrides alike.

    Every time value (``duration_s`` and each ``overrides`` key in :data:`TIME_FIELDS`)
    must be a finite number of seconds no longer than ``max_duration_s``; so must the
    duration the trial will really run (``duration_s``, else ``overrides.duration_s``,
    else the scenario preset's own).

    Args:
        duration_s: the top-level duration (None = not given).
        overrides: the scenario overrides of the request (may be None).
        max_duration_s: the limit in s.
        scenario: preset name, to check its default duration (unknown names are skipped:
            another backend may know them).
        limit_name: where the limit comes from, for the message.

    Returns:
        The effective duration in s, or None if it cannot be known here.

    Raises:
        ConfigError: naming the field (``duration_s`` or ``overrides.<name>``).

    Examples:
        >>> check_time_limits(None, {"duration_s": 5}, max_duration_s=60)
        5.0
        >>> check_time_limits(None, {"duration_s": 1e9}, max_duration_s=60)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        encbilat.errors.ConfigError: overrides.duration_s: 1000000000.0 s is longer than ...
    """
    if not (_is_number(max_duration_s) and math.isfinite(max_duration_s) and max_duration_s > 0):
        raise ConfigError(f"max_duration_s: expected a positive limit in s, got {max_duration_s!r}")
    ov = dict(overrides or {})
    items: list[tuple[str, Any]] = [("duration_s", duration_s)]
    items += [(f"overrides.{k}", ov[k]) for k in TIME_FIELDS if k in ov]
    for name, v in items:
        if v is None and name == "duration_s":
            continue
        if not _is_number(v) or not math.isfinite(float(v)):
            raise ConfigError(f"{name}: expected a finite time in s, got {v!r}")
        if float(v) > max_duration_s:
            raise ConfigError(
                f"{name}: {float(v)} s is longer than the limit {float(max_duration_s)} s "
                f"({limit_name}); fix: a shorter time")
    if duration_s is not None:
        return float(duration_s)
    if "duration_s" in ov:
        return float(ov["duration_s"])
    preset = SCENARIOS.get(scenario) if isinstance(scenario, str) else None
    if preset is None:
        return None
    if preset.duration_s > max_duration_s:
        raise ConfigError(
            f"duration_s: scenario {scenario!r} runs {preset.duration_s} s by default, longer "
            f"than the limit {float(max_duration_s)} s ({limit_name}); fix: pass a shorter "
            "duration_s")
    return float(preset.duration_s)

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
        arm: the simulated arm: a preset name (:data:`~encbilat.plant.presets.ARMS`),
            "seed" (yaw, pitch) or "three-joint" (yaw, shoulder, elbow), or an arm as
            data (:func:`~encbilat.plant.presets.arm_to_dict`).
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
    arm: str | dict[str, Any] = "seed"

    def __post_init__(self) -> None:
        get_scenario(self.scenario)  # unknown scenario -> ConfigError listing names
        if isinstance(self.arm, str) and self.arm not in arm_names():
            raise ConfigError(f"TrialConfig.arm: expected one of {arm_names()} or an arm "
                              f"object, got {self.arm!r}")  # fmt: skip
        self.arm_params()  # an inline arm is validated now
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

    def check_limits(self, max_duration_s: float, limit_name: str = "the limit") -> float:
        """Apply :func:`check_time_limits` to this trial; returns its duration in s.

        Raises:
            ConfigError: a time (top-level or in ``overrides``) over ``max_duration_s``.
        """
        check_time_limits(self.duration_s, self.overrides, max_duration_s=max_duration_s,
                          scenario=self.scenario, limit_name=limit_name)
        d = self.resolved_duration_s()
        if d > max_duration_s:
            raise ConfigError(
                f"duration_s: {d} s is longer than the limit {max_duration_s} s ({limit_name})")
        return d

    def resolved_duration_s(self) -> float:
        """The trial length in s: :attr:`duration_s` or the scenario's default."""
        return float(self.duration_s if self.duration_s is not None else
                     self.resolved_scenario().duration_s)  # fmt: skip

    def n_steps(self) -> int:
        """Number of control steps."""
        return max(1, round(self.resolved_duration_s() / self.period_s))

    def arm_params(self) -> ArmParams:
        """The arm :attr:`arm` names (or defines)."""
        return resolve_arm(self.arm)

    def check_overflow(self, arm: ArmParams | None = None) -> None:
        """Encrypted mode: refuse γ_c, γ_p that could overflow the group (no-op in plain).

        Uses the same Φ and signal bounds as :func:`~encbilat.trial.run_trial`, over the
        joints of ``arm`` (default :meth:`arm_params`).

        Raises:
            OverflowRiskError: some |γ_c γ_p Φ_ij ξ_j| could reach q/2.
            ConfigError: the crypto package or the group is unavailable.
        """
        if self.mode != "encrypted":
            return
        a = self.arm_params() if arm is None else arm
        check_overflow_preflight(a.controller_params, self.period_s, self.gamma_c,
                                 self.gamma_p, get_group(self.group), a.limits)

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
