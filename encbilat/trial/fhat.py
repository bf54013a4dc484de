"""Where the controllers' f̂(θ, ω) comes from (a trial's ``f_model`` choice).

- ``"identified"`` (default): the seed's identification procedure run on the default
  simulated arm (:func:`encbilat.trial.ident.default_f_hat`, a committed result that a
  test regenerates and compares);
- ``"seed"``: the seed's Table II coefficients, literally;
- ``"true"``: the simulated arm's true terms (an oracle, for comparison);
- ``"zero"``: no compensation;
- anything else: a JSON file ``{joint: model, ...}`` over the arm's joint names (the
  seed's ``{"yaw": {...}, "pitch": {...}}``), as written by :func:`save_f_models`.

Example:
    >>> sorted(resolve_f_models("true"))
    ['pitch', 'yaw']
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from encbilat.errors import ConfigError
from encbilat.plant.arm import ArmParams
from encbilat.plant.nonlinear import (
    SEED_F_PITCH,
    SEED_F_YAW,
    TRUE_F_PITCH,
    TRUE_F_YAW,
    ZERO_F,
    FModel,
    model_from_dict,
)
from encbilat.steprow import JOINTS
from encbilat.trial._f_hat_default import F_HAT

__all__ = ["default_f_hat", "load_f_models", "resolve_f_models", "save_f_models"]


def default_f_hat() -> dict[str, FModel]:
    """f̂ identified on :data:`~encbilat.plant.DEFAULT_ARM`: the committed module
    ``encbilat/trial/_f_hat_default.py`` (rewritten by
    :func:`encbilat.trial.ident.regenerate_default_f_hat`)."""
    return {ax: model_from_dict(dict(d)) for ax, d in F_HAT.items()}


def save_f_models(models: dict[str, FModel], path: str | Path) -> None:
    """Write ``{joint: model.to_dict(), ...}`` (one entry per joint of the arm) as JSON."""
    Path(path).write_text(json.dumps({k: m.to_dict() for k, m in models.items()}, indent=2))


def load_f_models(path: str | Path, joints: Sequence[str] = JOINTS) -> dict[str, FModel]:
    """Read a JSON file written by :func:`save_f_models`: one model per joint of the arm
    (``joints``, default the seed's yaw and pitch), in the arm's joint order.

    Raises:
        ConfigError: no such file, not JSON, not an object, a joint the arm does not
            have, a joint of the arm without a model, or a model that does not parse
            (the error names the joint).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            f"f_model: {str(path)!r} is neither one of identified/seed/true/zero nor a JSON file"
        )
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"f_model: {p} is not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"f_model: {p} must hold an object {{joint: model}}, "
                          f"got {type(data).__name__}")  # fmt: skip
    joints = tuple(joints)
    unknown = [k for k in data if k not in joints]
    if unknown:
        raise ConfigError(f"f_model: {p} has model(s) for {unknown}, which the arm does not "
                          f"have (its joints: {list(joints)})")  # fmt: skip
    missing = [j for j in joints if j not in data]
    if missing:
        raise ConfigError(f"f_model: {p} has no model for joint(s) {missing} "
                          f"(the arm's joints: {list(joints)})")  # fmt: skip
    out: dict[str, FModel] = {}
    for j in joints:
        try:
            out[j] = model_from_dict(data[j])
        except (ConfigError, TypeError, ValueError, KeyError) as exc:
            raise ConfigError(f"f_model: {p}: the model of joint {j!r} is invalid ({exc})") \
                from exc
    return out


def resolve_f_models(choice: str, arm: ArmParams | None = None) -> dict[str, FModel]:
    """f̂ per joint for a ``TrialConfig.f_model`` value.

    With ``arm``, every joint of the arm gets a model: a joint the choice does not name
    (the seed's choices name yaw and pitch) gets its true terms for ``"true"``, none for
    ``"zero"``, else its preset's :attr:`~encbilat.plant.arm.Joint.f_hat`.
    """
    if choice == "identified":
        out = default_f_hat()
    elif choice == "seed":
        out = {"yaw": SEED_F_YAW, "pitch": SEED_F_PITCH}
    elif choice == "true":
        out = {"yaw": TRUE_F_YAW, "pitch": TRUE_F_PITCH}
    elif choice == "zero":
        out = {"yaw": ZERO_F, "pitch": ZERO_F}
    else:
        # a file names every joint of the arm (a clear error otherwise)
        out = load_f_models(choice, JOINTS if arm is None else arm.names)
    for j in () if arm is None else arm.joints:
        if j.name not in out:
            if choice == "true":
                out[j.name] = j.physics.f
            elif choice == "zero" or j.f_hat is None:
                out[j.name] = ZERO_F
            else:
                out[j.name] = j.f_hat
    return out
