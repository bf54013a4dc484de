"""Fit a plant model on the server from identification runs (encbilat.trial.ident)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel, ConfigDict, Field

from encbilat.errors import ConfigError
from encbilat.plant.presets import resolve_arm
from encbilat.trial.ident import arm_forms, fit_from_records
from server import crud
from server.deps import CtxDep, OperatorDep
from server.schemas import DbId

router = APIRouter(prefix="/models", tags=["models"])


class ModelFit(BaseModel):
    """Which identification runs to fit, and whether to store the model."""

    model_config = ConfigDict(extra="forbid")

    static_run_id: DbId
    velocity_run_id: DbId
    name: str = Field("fitted", min_length=1, max_length=100)
    save: bool = True
    make_default: bool = False


def _run(db: Any, run_id: int, field: str, kind: str) -> dict[str, Any]:
    run = crud.get_run(db, run_id)
    if run is None:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"{field}: run {run_id} does not exist")
    if run["scenario"] != kind and (run.get("config") or {}).get("scenario") != kind:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=(
            f"{field}: run {run_id} is a {run['scenario']!r} run; expected an {kind!r} run"))
    if run["status"] != "completed":
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=(
            f"{field}: run {run_id} is {run['status']}; fit from a completed run"))
    return run


def _columns(db: Any, run_id: int) -> dict[str, np.ndarray]:
    cols, arr = crud.read_samples(db, run_id)
    return {c: arr[:, i] for i, c in enumerate(cols)}


def _arm_name(run: dict[str, Any]) -> str:
    # runs stored before arms existed ran on the seed arm
    return str((run.get("config") or {}).get("arm") or "seed")


@router.post("/fit", status_code=status.HTTP_201_CREATED)
def fit_model(body: ModelFit, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Fit f̂ (every joint of the runs' arm) from an ident-static and an ident-velocity
    run on the same arm; store it.

    The response has the coefficients (``{joint: {"form": ..., ...}}``, as stored), the
    fit residuals (Nm) and the measured points (static means; velocity samples minus the
    static part) to plot the fit over.
    """

    with ctx.storage.reader() as db:
        s_run = _run(db, body.static_run_id, "static_run_id", "ident-static")
        v_run = _run(db, body.velocity_run_id, "velocity_run_id", "ident-velocity")
        arm_name = _arm_name(s_run)
        if _arm_name(v_run) != arm_name:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=(
                f"velocity_run_id: run {body.velocity_run_id} ran on the arm "
                f"{_arm_name(v_run)!r}, the static run {body.static_run_id} on {arm_name!r}; "
                "fit from two runs on the same arm"))
        static = _columns(db, body.static_run_id)
        velocity = _columns(db, body.velocity_run_id)
    try:
        arm = resolve_arm(arm_name)
        fit = fit_from_records(static, velocity, arm=arm)
    except (ConfigError, RuntimeError, ValueError) as exc:  # curve_fit: RuntimeError
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"the fit failed: {exc}") from None
    # Stored and returned with each joint's form: a model of any arm says how to read it.
    forms = arm_forms(arm)
    fit["models"] = {j: {"form": forms[j], **c} for j, c in fit["models"].items()}
    out: dict[str, Any] = {**fit, "arm": arm_name, "model": None}
    if body.save:
        def tx(db: Any) -> dict[str, Any] | None:
            notes = (f"fitted on the server ({arm_name} arm) from runs "
                     f"{body.static_run_id} (static) and "
                     f"{body.velocity_run_id} (velocity); residual RMS (Nm): "
                     f"{crud.clean_json(fit['residuals'])}")
            mid = crud.create_model(db, name=body.name, coefficients=fit["models"],
                                    ident_run_id=body.static_run_id, notes=notes,
                                    operator=who.actor)
            if body.make_default:
                crud.set_default_model(db, mid)
            crud.audit(db, actor=who.actor, action="model.fit", target=str(mid),
                       detail={"arm": arm_name, "static_run_id": body.static_run_id,
                               "velocity_run_id": body.velocity_run_id,
                               "default": body.make_default})
            return crud.get_model(db, mid)

        out["model"] = ctx.storage.write(tx)
    return crud.clean_json(out)
