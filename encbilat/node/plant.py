"""A node's plant-side set-up: controller matrices, signal bounds, f̂, limits, the arm.

Mirrors what the lock-step runner uses (:mod:`encbilat.trial.runner`) so a real-time
node and a lock-step trial of the same scenario run the same controllers on the same
simulated arms. The scenario presets, f̂ and the scene builder live a layer up (in
trial/): the caller passes them in as a :class:`SceneSource`
(:data:`encbilat.trial.nodescene.TRIAL_SCENES` for ``encbilat node``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from encbilat.control.bilateral import controller_matrix
from encbilat.control.preflight import check_overflow_preflight, xi_bounds
from encbilat.crypto.group import Group, get_group
from encbilat.node.channel import target_vector
from encbilat.node.config import parse_address
from encbilat.plant.arm import DEFAULT_ARM, ArmParams
from encbilat.plant.driver import PREROLL_S
from encbilat.plant.operator import InteractiveTarget
from encbilat.plant.presets import resolve_arm
from encbilat.plant.remote import RemoteArmDriver

__all__ = ["SceneSource", "SideLimits", "SideSetup", "SimArm", "hold_params", "make_driver",
           "make_side_setup", "make_sim_arm"]

JOINTS = DEFAULT_ARM.names


class SceneSource(Protocol):
    """The scenario layer as the node needs it (injected: it lives above the node)."""

    def check(self, config: Any) -> None:
        """Validate a node config's scenario, overrides and f̂ choice (ConfigError)."""
        ...

    def f_models(self, choice: str, arm: ArmParams) -> dict[str, Any]:
        """f̂ per joint of ``arm``, ``f(θ, ω) -> Nm``, for a config's ``f_model`` value."""
        ...

    def sim_arm(self, role: str, scenario: str, overrides: dict, seed: int, arm: ArmParams
                ) -> tuple[Any, dict[str, Any] | None]:
        """One side's simulated arm of a scenario and (leader) the operator's hands."""
        ...


@dataclass(frozen=True)
class SideLimits:
    """Plant-side limits enforced whatever the controller outputs (arrays in joint order)."""

    current_max: np.ndarray
    angle_min: np.ndarray
    angle_max: np.ndarray


@dataclass(frozen=True)
class SideSetup:
    """Everything the node loop needs besides keys, link and arm."""

    params: dict[str, Any]
    phis: dict[str, np.ndarray]
    hold_phis: dict[str, np.ndarray]
    hold_inertia: np.ndarray
    xi_bounds: dict[str, np.ndarray]
    f_models: dict[str, Any]
    g_p: tuple[float, ...]
    limits: SideLimits
    torque_constant: np.ndarray
    nominal_inertia: np.ndarray
    preroll_steps: int
    joints: tuple[str, ...] = JOINTS

    def f_hat(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """f̂(θ, ω) per joint (Nm)."""
        return np.array([self.f_models[j](float(theta[n]), float(omega[n]))
                         for n, j in enumerate(self.joints)])


def hold_params(params: Any, T: float, inertia: float) -> Any:
    """Controller parameters of the follower's SAFE_HOLD loop at period T.

    The plant side knows its own arm: the hold runs on the arm's reflected inertia
    (``inertia``, kg m²) instead of the motor's nominal J̄, so its DOB is not slowed
    down by the mismatch (with J ≈ 10 J̄ the DOB's effective bandwidth is g_d J̄/J),
    and a stiffer, critically damped position loop: ω_n = min(40 rad/s, 0.25/T).
    Each side applies half of θ̈_ref (the seed's J̄/2K), hence the factor 2.
    """
    wn = min(40.0, 0.25 / T)
    return params.replace(J_nom=float(inertia), K_p=2.0 * wn * wn, K_d=2.0 * 2.0 * wn)


def make_side_setup(config: Any, scenes: SceneSource) -> SideSetup:
    """Build the :class:`SideSetup` for a :class:`~encbilat.node.config.NodeConfig`."""
    T = config.period_s
    # The plant side's knowledge of its arm (the preset's simulated arm; a lab puts its
    # identified reflected inertia here).
    arm = resolve_arm(config.arm)
    joints = arm.names
    params = arm.controller_params
    limits = arm.limits
    phis = {j: controller_matrix(params[j], T) for j in joints}
    if config.mode == "encrypted":
        # The overflow margin depends only on q: check it against the group named or
        # given, before anything is enabled.
        group = (get_group(config.group) if isinstance(config.group, str)
                 else Group.from_json(config.group["json"]))
        bounds = check_overflow_preflight(params, T, config.gamma_c, config.gamma_p, group,
                                          limits)
    else:
        bounds = {j: xi_bounds(params[j], T, limits[j]) for j in joints}
    scenes.check(config)  # validates the scenario, its overrides and the arm
    return SideSetup(
        params=dict(params), phis=phis,
        hold_phis={j: controller_matrix(hold_params(params[j], T, arm.joint(j).inertia), T)
                   for j in joints},
        hold_inertia=np.array([arm.joint(j).inertia for j in joints]),
        xi_bounds=bounds, f_models=scenes.f_models(config.f_model, arm),
        g_p=tuple(params[j].g_p for j in joints),
        limits=SideLimits(
            current_max=np.array([limits[j].current_max for j in joints]),
            angle_min=np.array([limits[j].theta_min for j in joints]),
            angle_max=np.array([limits[j].theta_max for j in joints])),
        torque_constant=np.array([params[j].K_nom for j in joints]),
        nominal_inertia=np.array([params[j].J_nom for j in joints]),
        preroll_steps=max(1, round(PREROLL_S / T)),
        joints=joints,
    )


class SimArm:
    """A simulated arm as the node's driver, plus the interactive-target hook."""

    simulated = True

    def __init__(self, arm: Any, hands: dict[str, Any] | None) -> None:
        self._arm = arm
        self._hands = hands or {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)

    def set_brake(self, engaged: bool) -> None:
        """Holding brake; releasing it starts the scenario's clock at t = 0."""
        self._arm.set_brake(engaged)
        if not engaged:
            self._arm.t = 0.0

    def set_operator_target(self, theta: Sequence[float] | float, *more: float) -> None:
        """Move the hand targets (rad, one per joint in the arm's order; a sequence or
        one float per joint) if the scenario's trajectory is interactive.

        Raises:
            ConfigError: not one finite angle per joint (no target moves).
        """
        values = [theta, *more] if not isinstance(theta, Sequence) else list(theta)
        names = tuple(self._arm.names)
        targets = target_vector(values, names)
        for axis, value in zip(names, targets):
            hand = self._hands.get(axis)
            if hand is not None and isinstance(hand.trajectory, InteractiveTarget):
                hand.trajectory.set(value)


def make_sim_arm(role: str, scenario: str, overrides: dict, seed: int,
                 scenes: SceneSource, arm: Any = "seed") -> SimArm:
    """The simulated arm of one side of a scenario (hand on the leader, block on the
    follower); ``arm`` is a preset name (:data:`~encbilat.plant.presets.ARMS`) or an arm."""
    sim, hands = scenes.sim_arm(role, scenario, dict(overrides), seed, resolve_arm(arm))
    return SimArm(sim, hands if role == "leader" else None)


def make_driver(config: Any, scenes: SceneSource) -> Any:
    """The arm driver a node config asks for (in-process simulation or remote bridge)."""
    if config.driver.get("kind") == "remote":

        host, port = parse_address(config.driver["address"], "driver.address")
        return RemoteArmDriver(host, port)
    return make_sim_arm(config.role, config.scenario, config.overrides, config.seed, scenes,
                        config.arm)
