"""Request bodies of the REST API (pydantic), with the limits that give clear 422s."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Path as FastPath
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    RootModel,
    StringConstraints,
    ValidationError,
    ValidatorFunctionWrapHandler,
    WrapValidator,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from encbilat.plant.nonlinear import COEFFICIENT_RANGES, JOINT_FORMS, seed_shape_missing
from server.trajectories import FILE_NAME_PATTERN

__all__ = ["MAX_DB_ID", "CableFrictionCoefficients", "DbId", "GravityFrictionCoefficients",
           "JointCoefficients", "LoginBody", "ModelCoefficients", "ModelCreate", "RotateBody",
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


def _form_model(form: str, title: str) -> type[BaseModel]:
    """One joint of ``form``: the form's tag and every coefficient of it, required, finite,
    within its declared range."""
    ranges = COEFFICIENT_RANGES[form]
    fields: dict[str, Any] = {
        "form": (Literal[form], Field(description="the f̂ form (discriminator); yaw and "
                                      "pitch may omit it (the seed's forms)")),
        **{name: (float, Field(ge=lo, le=hi, allow_inf_nan=False,
                               description=f"declared range [{lo:g}, {hi:g}]"))
           for name, (lo, hi) in ranges.items()}}
    return create_model(title, __base__=_Body, **fields)


CableFrictionCoefficients = _form_model("cable_friction", "CableFrictionCoefficients")
GravityFrictionCoefficients = _form_model("gravity_friction", "GravityFrictionCoefficients")
if set(COEFFICIENT_RANGES) != {"cable_friction", "gravity_friction"}:
    # the union below lists the forms: a new one would otherwise be refused as unknown
    raise RuntimeError("server.schemas: a new f̂ form needs its coefficients model here")


def _strip_form_from_loc(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    # The discriminated union puts the tag into each error's location
    # (coefficients.yaw.cable_friction.a_c); the field a client sent is
    # coefficients.yaw.a_c, and a missing tag gets a message that names the fix.
    if isinstance(value, dict) and "form" not in value:
        raise PydanticCustomError(
            "form_missing", "form: missing; name the joint's form, one of {forms} (only "
            "yaw and pitch may omit it: they take the seed's forms)",
            {"forms": sorted(COEFFICIENT_RANGES)})
    try:
        return handler(value)
    except ValidationError as exc:
        tag = value.get("form") if isinstance(value, dict) else None
        errors: list[InitErrorDetails] = []
        for e in exc.errors():
            loc = tuple(e["loc"])
            if loc and loc[0] == tag:
                loc = loc[1:]
            detail = InitErrorDetails(type=e["type"], loc=loc, input=e["input"])
            if "ctx" in e:
                detail["ctx"] = e["ctx"]
            errors.append(detail)
        try:
            stripped = ValidationError.from_exception_data(exc.title, errors)
        except (KeyError, TypeError, ValueError):  # an error type it cannot rebuild
            raise exc from None
        raise stripped from None


JointCoefficients = Annotated[
    CableFrictionCoefficients | GravityFrictionCoefficients,  # type: ignore[valid-type]
    Field(discriminator="form"), WrapValidator(_strip_form_from_loc)]
"""One joint's f̂: ``{"form": "cable_friction" | "gravity_friction", <coefficients>}``."""

JointName = Annotated[str, StringConstraints(pattern=r"^_*[a-z][a-z0-9_]*$", max_length=64)]
"""A joint name as :class:`encbilat.plant.arm.Joint` requires (a lower-case identifier)."""


class ModelCoefficients(RootModel[dict[JointName, JointCoefficients]]):
    """f̂ of every joint of an arm, ``{joint: {"form": ..., <coefficient>: number}}``.

    Forms: ``cable_friction`` (yaw: cable spring + friction), ``gravity_friction``
    (pitch, shoulder, elbow: gravity + friction). The seed's shape (yaw and pitch
    without ``form``) is still accepted: each takes its seed form, and such a model
    has both joints.
    """

    root: dict[JointName, JointCoefficients] = Field(min_length=1, max_length=64)

    @model_validator(mode="before")
    @classmethod
    def _seed_forms(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        missing = seed_shape_missing(data)
        if missing is not None:
            raise ValidationError.from_exception_data("ModelCoefficients", [InitErrorDetails(
                type=PydanticCustomError(
                    "joint_missing", "missing; a model whose yaw/pitch omit 'form' (the "
                    "seed's shape) has both yaw and pitch"), loc=(missing,), input=data)])
        legacy = [j for j in JOINT_FORMS if isinstance(data.get(j), dict)
                  and "form" not in data[j]]
        return {**data, **{j: {"form": JOINT_FORMS[j], **data[j]} for j in legacy}}


class ModelCreate(_Body):
    """Identified f̂ coefficients (every joint of an arm, complete) with their run."""

    name: str = Field(min_length=1, max_length=100)
    coefficients: ModelCoefficients = Field(examples=[{
        "yaw": {"a_c": 0.06, "b_c": 0.01, "a_f": 0.015, "b_f": 40.0, "c_f": 0.0, "d_f": 0.0},
        "pitch": {"a_g": 0.05, "b_g": 1.0, "c_g": -1.5708, "a_f": 0.005, "b_f": 50.0,
                  "c_f": 0.0, "d_f": 0.01, "e_f": 0.0}}, {
        "yaw": {"form": "cable_friction", "a_c": 0.06, "b_c": 0.01, "a_f": 0.015,
                "b_f": 40.0, "c_f": 0.0, "d_f": 0.0},
        "shoulder": {"form": "gravity_friction", "a_g": 0.05, "b_g": 1.0, "c_g": -1.5708,
                     "a_f": 0.005, "b_f": 50.0, "c_f": 0.0, "d_f": 0.01, "e_f": 0.0},
        "elbow": {"form": "gravity_friction", "a_g": 0.02, "b_g": 1.0, "c_g": -1.5708,
                  "a_f": 0.003, "b_f": 50.0, "c_f": 0.0, "d_f": 0.005, "e_f": 0.0}}])
    ident_run_id: int | None = Field(None, ge=0, le=MAX_DB_ID)
    notes: str = Field("", max_length=10_000)
    make_default: bool = False


def dump(model: BaseModel) -> dict[str, Any]:
    """``model_dump`` without unset optional values."""
    return model.model_dump(exclude_none=True)
