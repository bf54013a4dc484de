"""Plant models: identified f̂ coefficients, their identification run, the default."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, status

from encbilat.errors import ConfigError
from encbilat.plant.nonlinear import check_model_coefficients
from server import crud
from server.deps import CtxDep, DbDep, OperatorDep, ViewerDep
from server.schemas import DbId, ModelCreate

router = APIRouter(prefix="/models", tags=["models"])


@router.get("")
def list_models(db: DbDep, _: ViewerDep) -> list[dict[str, Any]]:
    """Every stored plant model (newest first)."""
    return crud.list_models(db)


@router.get("/identification-runs")
def identification_runs(db: DbDep, _: ViewerDep) -> list[dict[str, Any]]:
    """Runs whose scenario is an identification experiment (name contains 'ident')."""
    return [r for r in crud.list_runs(db, limit=500)[0] if "ident" in r["scenario"]]


@router.get("/default")
def default_model(db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """The model new trials use (``{"model": null}`` when none is chosen)."""
    return {"model": crud.get_default_model(db)}


@router.get("/{model_id}")
def get_model(model_id: DbId, db: DbDep, _: ViewerDep) -> dict[str, Any]:
    """One plant model."""
    m = crud.get_model(db, model_id)
    if m is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"model {model_id} not found")
    return m


@router.post("", status_code=status.HTTP_201_CREATED)
def create_model(body: ModelCreate, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Store fitted coefficients (optionally making them the default).

    ``coefficients`` is ``{joint: {"form": ..., <coefficient>: number}}`` for the joints
    of any arm; each is stored with its form (a seed-shaped yaw/pitch without one takes
    the seed's form). A run uses the entries of its arm's joints and ignores the rest.
    """
    def tx(db: Any) -> dict[str, Any]:
        if body.ident_run_id is not None and crud.get_run(db, body.ident_run_id) is None:
            raise LookupError(f"ident_run_id {body.ident_run_id} is not a run")
        mid = crud.create_model(db, name=body.name,
                                coefficients=body.coefficients.model_dump(),
                                ident_run_id=body.ident_run_id, notes=body.notes,
                                operator=who.actor)
        if body.make_default:
            crud.set_default_model(db, mid)
        crud.audit(db, actor=who.actor, action="model.create", target=str(mid),
                   detail={"name": body.name, "default": body.make_default})
        return crud.get_model(db, mid) or {}

    try:
        return ctx.storage.write(tx)
    except LookupError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, detail=str(exc)) from None


@router.post("/{model_id}/default")
def make_default(model_id: DbId, ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Choose the default model for new trials."""
    def tx(db: Any) -> bool:
        model = crud.get_model(db, model_id)
        if model is None:
            return False
        # A model stored before validation existed may be incomplete: it must not
        # become the f̂ of every later trial.
        check_model_coefficients(model.get("coefficients"))
        crud.set_default_model(db, model_id)
        crud.audit(db, actor=who.actor, action="model.default", target=str(model_id))
        return True

    try:
        found = ctx.storage.write(tx)
    except ConfigError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            detail=f"model {model_id} cannot be the default: {exc}") from None
    if not found:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"model {model_id} not found")
    return {"default_model_id": model_id}


@router.delete("/default")
def clear_default(ctx: CtxDep, who: OperatorDep) -> dict[str, Any]:
    """Use the trial's built-in f̂ again (no default model)."""
    ctx.storage.write(lambda db: (crud.set_default_model(db, None), crud.audit(
        db, actor=who.actor, action="model.default", target="none")))
    return {"default_model_id": None}
