"""Request bodies of the REST API (pydantic), with the limits that give clear 422s."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Path as FastPath
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    create_model,
    field_validator,
)

from encbilat.plant.nonlinear import COEFFICIENT_RANGES, JOINT_FORMS
from server.trajectories import FILE_NAME_PATTERN

__all__ = ["MAX_DB_ID", "DbId", "LoginBody", "ModelCoefficients", "ModelCreate", "RotateBody",
           "RunCreate", "RunPatch", "ScheduleBody", "TokenCreate"]

MAX_DB_ID = 2**63 - 1
"""Largest id SQLite can store (64-bit signed INTEGER)."""
DbId = Annotated[int, FastPath(ge=0, le=MAX_DB_ID, description="database id")]
"""A path id (run, model, token): out-of-range values get a 422, never reach SQLite."""

Tag = Annotated[str, StringConstraints(min_length=1, max_length=64,
                                       pattern=r"^[A-Za-z0-9_.:+-]+$")]
OverrideValue = float | int | bool | str


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RunCreate(_Body):
    """A new trial. Omitted optional values take the scenario's defaults."""

    scenario: str = Field(min_length=1, max_length=64, examples=["free-motion"])
    kind: Literal["batch", "realtime"] = Field(
        "batch", description="batch = lock-step in a worker process; realtime = node processes")
    mode: Literal["plain", "encrypted"] = "encrypted"
    group: str = Field("ffdhe2048", pattern=r"^(ffdhe(2048|3072|4096)|safe-\d{2,3})$",
                       description="ElGamal group: ffdhe2048/3072/4096 or safe-N (insecure)")
    period_s: float | None = Field(None, ge=0.0005, le=0.5, description="control period T")
    duration_s: float | None = Field(None, gt=0, description="simulated duration in s")
    seed: int = Field(0, ge=0, le=2**63 - 1)
    gamma_c: float | None = Field(None, ge=1.0, le=1e40, description="parameter scaling γ_c")
    gamma_p: float | None = Field(None, ge=1.0, le=1e40, description="signal scaling γ_p")
    overrides: dict[Annotated[str, StringConstraints(min_length=1, max_length=64)],
                    OverrideValue] = Field(default_factory=dict, max_length=64)
    model_id: int | None = Field(None, ge=0, le=MAX_DB_ID, description="stored plant model "
                                 "for f̂ (default: the server's default model, if any)")
    f_model: Literal["identified", "seed", "true", "zero"] | None = Field(
        None, description="built-in f̂ source; overrides any stored model")
    shadow: bool | None = Field(None, description="encrypted: run a plaintext shadow for δ")
    arm: Literal["seed", "three-joint"] = Field(
        "seed", description="simulated arm preset: seed (yaw, pitch) or three-joint (yaw, "
        "shoulder, elbow); see encbilat.plant.presets")
    force: bool = Field(False, description="real-time: start even if the preflight "
                        "estimates that the per-period crypto cannot keep the period "
                        "(recorded on the run)")
    trajectory_id: int | None = Field(
        None, ge=0, le=MAX_DB_ID, description="an uploaded trajectory CSV "
        "(POST /api/v1/trajectories) for the leader's target; implies trajectory 'csv'")
    trajectory_file: str | None = Field(
        None, pattern=FILE_NAME_PATTERN, description="a CSV file name in the server's "
        "data_dir (a bare name, no path); implies trajectory 'csv'")
    tags: list[Tag] = Field(default_factory=list, max_length=32)
    notes: str = Field("", max_length=10_000)

    @field_validator("overrides")
    @classmethod
    def _no_server_paths(cls, v: dict[str, Any]) -> dict[str, Any]:
        # The server never opens a path an API client names (it would read any file the
        # server can read and hand its columns to every viewer).
        if "csv_path" in v:
            raise ValueError(
                "overrides.csv_path: server-side file paths are not accepted; upload the "
                "CSV (POST /api/v1/trajectories) and pass trajectory_id, or name a file in "
                "the server's data_dir with trajectory_file")
        return v


class RunPatch(_Body):
    """Change a run's tags and/or notes."""

    tags: list[Tag] | None = Field(None, max_length=32)
    add_tags: list[Tag] = Field(default_factory=list, max_length=32)
    remove_tags: list[Tag] = Field(default_factory=list, max_length=32)
    notes: str | None = Field(None, max_length=10_000)


class TokenCreate(_Body):
    """A new API token."""

    role: Literal["viewer", "operator", "admin"]
    name: str = Field("token", min_length=1, max_length=100)


class LoginBody(_Body):
    """Console login with an API token."""

    token: str = Field(min_length=1, max_length=200)


class RotateBody(_Body):
    """Which node's keys to rotate."""

    node: Literal["leader", "follower", "both"] = "both"


class ScheduleBody(_Body):
    """Periodic key rotation of the active real-time trial (``None`` = off)."""

    interval_s: float | None = Field(None, ge=1.0, le=86_400.0)


def _joint_model(joint: str) -> type[BaseModel]:
    """Every coefficient of the joint's form: required, finite, within its declared range."""
    ranges = COEFFICIENT_RANGES[JOINT_FORMS[joint]]
    fields: dict[str, Any] = {
        name: (float, Field(ge=lo, le=hi, allow_inf_nan=False,
                            description=f"declared range [{lo:g}, {hi:g}]"))
        for name, (lo, hi) in ranges.items()}
    return create_model(f"{joint.capitalize()}Coefficients", __base__=_Body, **fields)


YawCoefficients = _joint_model("yaw")
PitchCoefficients = _joint_model("pitch")


class ModelCoefficients(_Body):
    """f̂ of both joints (yaw: cable spring + friction; pitch: gravity + friction)."""

    yaw: YawCoefficients  # type: ignore[valid-type]
    pitch: PitchCoefficients  # type: ignore[valid-type]


class ModelCreate(_Body):
    """Identified f̂ coefficients (both joints, complete) with the run they came from."""

    name: str = Field(min_length=1, max_length=100)
    coefficients: ModelCoefficients = Field(examples=[{
        "yaw": {"a_c": 0.06, "b_c": 0.01, "a_f": 0.015, "b_f": 40.0, "c_f": 0.0, "d_f": 0.0},
        "pitch": {"a_g": 0.05, "b_g": 1.0, "c_g": -1.5708, "a_f": 0.005, "b_f": 50.0,
                  "c_f": 0.0, "d_f": 0.01, "e_f": 0.0}}])
    ident_run_id: int | None = Field(None, ge=0, le=MAX_DB_ID)
    notes: str = Field("", max_length=10_000)
    make_default: bool = False


def dump(model: BaseModel) -> dict[str, Any]:
    """``model_dump`` without unset optional values."""
    return model.model_dump(exclude_none=True)
