"""Scenario presets: what the operator does and what the follower touches.

Presets (:data:`SCENARIOS`):

- ``free-motion`` — the operator moves yaw ±30° at 0.25 Hz and pitch 45° ± 20° at 0.2 Hz;
  no contact (seed §V-B).
- ``hard-contact`` — the operator moves the leader's yaw to an aluminum-like block
  (300 Nm/rad) at 20° on the follower side, pushes with 0.4 Nm, releases, returns.
- ``soft-contact`` — the same against a sponge (4 Nm/rad); it sinks a few degrees.
- ``ident-static`` / ``ident-velocity`` — the seed's identification tests (§III-C) on
  every joint of the simulated arm (see :mod:`encbilat.trial.ident`).

Every field is overridable by name (``overrides={"block_stiffness": 500}``); angles in
degrees, times in seconds, stiffness in Nm/rad, damping in Nm s/rad, torques in Nm.

Example:
    >>> from encbilat.trial.scenario import get_scenario
    >>> s = get_scenario("soft-contact").with_overrides({"block_stiffness": 2.0})
    >>> s.block_stiffness, s.environment
    (2.0, 'soft')
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from encbilat.errors import ConfigError

__all__ = ["ENVIRONMENTS", "SCENARIOS", "TRAJECTORIES", "Scenario", "get_scenario"]

TRAJECTORIES = ("sine", "chirp", "hold-and-push", "csv", "interactive")
ENVIRONMENTS = ("free", "hard", "soft")
_KINDS = ("teleop", "ident-static", "ident-velocity")


@dataclass(frozen=True)
class Scenario:
    """One scenario; see the module docstring for units."""

    name: str
    description: str = ""
    kind: str = "teleop"
    duration_s: float = 20.0
    trajectory: str = "sine"
    yaw_center_deg: float = 0.0
    yaw_amplitude_deg: float = 30.0
    yaw_freq_hz: float = 0.25
    pitch_center_deg: float = 45.0
    pitch_amplitude_deg: float = 20.0
    pitch_freq_hz: float = 0.2
    chirp_f1_hz: float = 1.0
    hand_stiffness_yaw: float = 0.08
    hand_damping_yaw: float = 0.008
    hand_stiffness_pitch: float = 0.03
    hand_damping_pitch: float = 0.005
    hand_noise_nm: float = 0.0
    environment: str = "free"
    block_axis: str = "yaw"
    block_angle_deg: float = 20.0
    block_stiffness: float = 300.0
    block_damping: float = 0.6
    push_torque_nm: float = 0.4
    push_start_s: float = 3.0
    push_ramp_s: float = 1.0
    push_hold_s: float = 2.0
    move_s: float = 1.5
    csv_path: str = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every field; raises ConfigError naming the field and the fix."""
        if self.kind not in _KINDS:
            raise ConfigError(f"scenario.kind: expected one of {list(_KINDS)}, got {self.kind!r}")
        if self.trajectory not in TRAJECTORIES:
            raise ConfigError(
                f"scenario.trajectory: expected one of {list(TRAJECTORIES)}, "
                f"got {self.trajectory!r}"
            )
        if self.environment not in ENVIRONMENTS:
            raise ConfigError(
                f"scenario.environment: expected one of {list(ENVIRONMENTS)}, "
                f"got {self.environment!r}"
            )
        # a joint name; that the arm has it is checked when the scene is built
        if not (isinstance(self.block_axis, str) and self.block_axis.isidentifier()):
            raise ConfigError(
                f"scenario.block_axis: expected a joint name such as 'yaw' or 'pitch', "
                f"got {self.block_axis!r}"
            )
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float):
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ConfigError(f"scenario.{f.name}: expected a finite number, got {v!r}")
        positive = ("duration_s", "push_ramp_s", "move_s")
        nonneg = (
            "yaw_freq_hz", "pitch_freq_hz", "chirp_f1_hz", "hand_stiffness_yaw",
            "hand_damping_yaw", "hand_stiffness_pitch", "hand_damping_pitch", "hand_noise_nm",
            "block_damping", "push_start_s", "push_hold_s",
        )  # fmt: skip
        for n in positive:
            if getattr(self, n) <= 0:
                raise ConfigError(
                    f"scenario.{n}: expected > 0, got {getattr(self, n)!r}; "
                    "fix: use a positive value"
                )
        for n in nonneg:
            if getattr(self, n) < 0:
                raise ConfigError(
                    f"scenario.{n}: expected >= 0, got {getattr(self, n)!r}; "
                    "fix: stiffness, damping, frequencies and times cannot be negative"
                )
        if self.block_stiffness <= 0:
            raise ConfigError(
                f"scenario.block_stiffness: expected a positive stiffness in Nm/rad, got "
                f"{self.block_stiffness!r}; fix: e.g. 300 (aluminum) or 4 (sponge)"
            )
        if self.environment == "hard" and self.block_stiffness < 100:
            raise ConfigError(
                f"scenario.block_stiffness: {self.block_stiffness} Nm/rad is too soft for "
                "environment 'hard' (expected >= 100); fix: use environment 'soft'"
            )
        if self.trajectory == "hold-and-push" and self.push_start_s < self.move_s + 0.5:
            raise ConfigError(
                f"scenario.push_start_s ({self.push_start_s}) must be >= move_s + 0.5 "
                f"({self.move_s + 0.5}); fix: push after reaching the block"
            )
        if self.trajectory == "csv" and not self.csv_path:
            raise ConfigError(
                "scenario.csv_path: trajectory 'csv' needs a CSV file (t,theta[,push])"
            )

    @property
    def is_ident(self) -> bool:
        """True for the identification experiments (``ident-static``/``ident-velocity``)."""
        return self.kind != "teleop"

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form: every field by name."""
        return asdict(self)

    def with_overrides(self, overrides: dict[str, Any] | None) -> Scenario:
        """A validated copy with fields replaced; unknown names are refused."""
        if not overrides:
            return self
        names = {f.name for f in fields(self)} - {"name"}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ConfigError(
                f"overrides: unknown scenario field(s) {unknown}; valid fields are {sorted(names)}"
            )
        conv: dict[str, Any] = {}
        for f in fields(self):
            if f.name in overrides:
                v = overrides[f.name]
                if f.type in ("float", float) and isinstance(v, int) and not isinstance(v, bool):
                    v = float(v)
                conv[f.name] = v
        return replace(self, **conv)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            name="free-motion",
            description="operator moves yaw ±30° at 0.25 Hz, pitch 45°±20° at 0.2 Hz, no contact",
            duration_s=12.0,
        ),
        Scenario(
            name="hard-contact",
            description="leader yaw pushed so the follower presses an aluminum block at 20°",
            duration_s=9.0,
            trajectory="hold-and-push",
            environment="hard",
            block_stiffness=300.0,
            block_damping=0.6,
            push_torque_nm=0.4,
        ),
        Scenario(
            name="soft-contact",
            description="leader yaw pushed so the follower presses a sponge at 20°",
            duration_s=9.0,
            trajectory="hold-and-push",
            environment="soft",
            block_stiffness=4.0,
            block_damping=0.05,
            push_torque_nm=0.3,
        ),
        Scenario(
            name="interactive",
            description="the operator drags the leader's target (console's 3D scene); the "
            "follower meets a sponge at 20° yaw",
            duration_s=120.0,
            trajectory="interactive",
            environment="soft",
            block_stiffness=4.0,
            block_damping=0.05,
        ),
        Scenario(
            name="ident-static",
            description="stand-still test, joint by joint, over each joint's range in 10° "
            "steps (seed arm: yaw −120…120°, pitch 10…80°)",
            kind="ident-static",
            duration_s=60.0,
        ),
        Scenario(
            name="ident-velocity",
            description="constant-velocity test at ±0.05…1.0 rad/s, joint by joint",
            kind="ident-velocity",
            duration_s=120.0,
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    """The preset of that name; ConfigError listing the valid names otherwise."""
    try:
        return SCENARIOS[name]
    except (KeyError, TypeError):
        raise ConfigError(
            f"scenario: unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}"
        ) from None
