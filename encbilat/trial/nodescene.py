"""The scenario layer as a real-time node sees it: the node's :class:`SceneSource`.

The node (:mod:`encbilat.node.plant`) sits below trial/, so ``encbilat node`` and
``encbilat arm-sim`` hand it :data:`TRIAL_SCENES`: scenario presets and overrides
(:class:`~encbilat.trial.TrialConfig`), f̂ (:mod:`encbilat.trial.fhat`) and the scene
builder the lock-step runner uses (:func:`~encbilat.trial.runner.build_scene`), so a
real-time node and a lock-step trial of one scenario run on the same simulated arms.
"""

from __future__ import annotations

from typing import Any

from encbilat.node import plant as node_plant
from encbilat.plant.arm import ArmParams
from encbilat.plant.presets import arm_to_dict
from encbilat.trial import TrialConfig
from encbilat.trial.fhat import resolve_f_models
from encbilat.trial.runner import build_scene

__all__ = ["TRIAL_SCENES", "TrialScenes", "make_sim_arm"]


class TrialScenes:
    """:class:`~encbilat.node.plant.SceneSource` backed by trial/'s presets and scenes."""

    def check(self, config: Any) -> None:
        """Validate a node config's scenario, overrides and f̂ choice (ConfigError)."""
        # The group is irrelevant here (the node resolves it itself); validate the rest.
        TrialConfig(scenario=config.scenario, mode="plain", period_s=config.period_s,
                    duration_s=config.duration_s, seed=config.seed,
                    overrides=dict(config.overrides), f_model=config.f_model,
                    arm=config.arm).resolved_scenario()

    def f_models(self, choice: str, arm: ArmParams) -> dict[str, Any]:
        """f̂ per joint of ``arm`` for a config's ``f_model`` value."""
        return dict(resolve_f_models(choice, arm))

    def sim_arm(self, role: str, scenario: str, overrides: dict, seed: int, arm: ArmParams
                ) -> tuple[Any, dict[str, Any] | None]:
        """One side's simulated arm of a scenario and the operator's hands."""
        sc = TrialConfig(scenario=scenario, mode="plain", overrides=dict(overrides),
                         arm=arm_to_dict(arm)
                         ).resolved_scenario()
        scene = build_scene(sc, arm=arm, seed=seed)
        if role == "leader":
            return scene.leader_arm, dict(scene.hands)
        return scene.follower_arm, None


TRIAL_SCENES = TrialScenes()


def make_sim_arm(role: str, scenario: str, overrides: dict, seed: int, arm: Any = "seed"
                 ) -> node_plant.SimArm:
    """:func:`encbilat.node.plant.make_sim_arm` with trial/'s scenes."""
    return node_plant.make_sim_arm(role, scenario, overrides, seed, TRIAL_SCENES, arm)
