"""Preflight of a real-time trial: can this machine do the config's crypto every period?

Before a real-time run starts, :func:`estimate` times the REAL per-period crypto code of
one side — for every joint: pre-decrypt the peer's packet
(``EncryptedJointController.incoming``), the encrypted step (``step``: encrypt ξ, the
encrypted product, decrypt ψ), the outgoing ciphertexts (``outgoing``) and the
randomizer refill (``refill``) — on both sides' controllers built exactly as a trial
builds them (:func:`encbilat.control.factory.build_side_controllers`), for a few
periods. Whatever that code costs after an optimisation is what the estimate says.

The estimate is the lower quartile of the timed periods per side (the slower side
counts): on a shared machine a period that another process preempted measures the
other process, not this code. It is cached per (mode, group, joints) for
``CACHE_TTL_S``: the cost does not depend on the period (Φ's values do not change the
exponent lengths) and ``safe-N`` groups of one size cost the same. A verdict of
"infeasible" is measured twice (the lower estimate counts) before it refuses a run.
A config is feasible when the estimate fits in ``budget`` × the period
(the rest of the period is plant I/O, the link, jitter); otherwise the API answers 422
with the estimate and the shortest feasible period, unless the request says
``force: true`` (recorded on the run).

Example::

    >>> from server.preflight import estimate
    >>> est = estimate(mode="plain", group=None, period_s=0.01)
    >>> est["feasible"], est["per_period_ms"] < 1.0
    (True, True)
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from typing import Any

from encbilat.control.bilateral import controller_matrix
from encbilat.control.factory import SideKeys, build_side_controllers
from encbilat.control.interface import PooledController
from encbilat.control.preflight import xi_bounds
from encbilat.crypto import KeyPair, generate_group, get_group
from encbilat.crypto.overflow import check_overflow
from encbilat.plant.arm import ArmParams
from encbilat.plant.presets import resolve_arm

__all__ = ["clear_cache", "estimate", "measure_ms"]

CACHE_TTL_S = 600.0
_WARMUP = 2  # periods that fill caches and pools first: not counted
_CACHE: dict[tuple[str, str | None, str, tuple[str, ...]], dict[str, Any]] = {}
_LOCK = threading.Lock()


def clear_cache() -> None:
    """Forget every cached measurement (the next estimate times the code again)."""
    with _LOCK:
        _CACHE.clear()


def _group_for(name: str) -> Any:
    if name.startswith("safe-"):
        return generate_group(int(name.split("-", 1)[1]))
    return get_group(name)


def measure_ms(mode: str, group: str | None, *, arm: str | ArmParams | dict = "seed",
               periods: int = 12, period_s: float = 0.01) -> dict[str, Any]:
    """Time the per-period crypto of one side on this machine (not cached), for every
    joint of ``arm`` (a preset name, an arm object or ``ArmParams``; default the seed's).

    Returns ``per_period_ms`` (lower quartile over ``periods`` periods of the slower side),
    ``max_ms``, ``samples`` and ``setup_ms`` (key generation and Enc(Φ), paid once
    before the trial starts).
    """
    spec = resolve_arm(arm)
    joints = spec.names
    params = spec.controller_params
    phis = {j: controller_matrix(params[j], period_s) for j in joints}
    t_setup = time.perf_counter()
    if mode == "encrypted":
        grp = _group_for(str(group))
        kl, kf = KeyPair.generate(grp, epoch=0), KeyPair.generate(grp, epoch=0)
        bounds = {j: xi_bounds(params[j], period_s, spec.limits[j]) for j in joints}
        kw: dict[str, Any] = {"xi_bounds": bounds}
        gam = _gammas(phis, bounds, grp)
        kw.update(gamma_c=gam, gamma_p=gam)
        ctrl = {"leader": build_side_controllers("encrypted", "leader", phis, joints=joints,
                                                 keys=SideKeys(kl, kf.public), **kw),
                "follower": build_side_controllers("encrypted", "follower", phis,
                                                   joints=joints, keys=SideKeys(kf, kl.public),
                                                   **kw)}
    else:
        ctrl = {r: build_side_controllers("plain", r, phis, joints=joints)
                for r in ("leader", "follower")}
    setup_ms = (time.perf_counter() - t_setup) * 1e3
    theta = {"leader": 0.1, "follower": 0.09}
    times: dict[str, list[float]] = {"leader": [], "follower": []}
    for k in range(periods + _WARMUP):
        msgs = {r: {j: ctrl[r][j].outgoing(theta[r]) for j in joints} for r in ctrl}
        for role, peer in (("leader", "follower"), ("follower", "leader")):
            t0 = time.perf_counter()
            for j in joints:
                c = ctrl[role][j]
                c.incoming(msgs[peer][j])
                c.step(theta[role], 0.0, 0.0)
                c.outgoing(theta[role])
                if isinstance(c, PooledController):
                    c.refill()
            if k >= _WARMUP:
                times[role].append((time.perf_counter() - t0) * 1e3)
    per_side = {r: float(statistics.quantiles(v, n=4)[0]) if len(v) > 1 else v[0]
                for r, v in times.items()}
    return {"per_period_ms": max(per_side.values()), "per_side_ms": per_side,
            "joints": list(joints),
            "max_ms": max(max(v) for v in times.values()), "samples": periods,
            "setup_ms": setup_ms}


def _gammas(phis: dict[str, Any], bounds: dict[str, Any], grp: Any) -> float:
    """The trial's γ (1e16) unless the group is too small for it (safe-N): then lower."""
    gamma = 1e16
    while gamma > 1.0 and not all(check_overflow(phis[j], gamma, gamma, bounds[j], grp).fits
                                  for j in phis):
        gamma /= 10.0
    return gamma


def estimate(*, mode: str, group: str | None, period_s: float, budget: float = 0.9,
             arm: str | ArmParams | dict = "seed", periods: int = 12, refresh: bool = False
             ) -> dict[str, Any]:
    """The preflight verdict for a real-time config (measured once per key, then cached)
    on the run's arm (every joint's controllers; default the seed's two joints).

    ``refresh`` measures again (e.g. after the machine's load changed).

    Returns a JSON-able dict: ``per_period_ms``, ``period_ms``, ``budget``,
    ``feasible``, ``shortest_feasible_period_s``, ``cached``, ``group``, ``mode``.
    """
    spec = resolve_arm(arm)
    joints = spec.names
    key = (mode, group if mode == "encrypted" else None, spec.name, joints)
    period_ms = float(period_s) * 1e3
    with _LOCK:
        hit = None if refresh else _CACHE.get(key)
    if hit is not None and time.time() - hit["measured_at"] > CACHE_TTL_S:
        hit = None
    cached = hit is not None
    if hit is None:
        hit = {**measure_ms(mode, key[1], arm=spec, periods=periods),
               "confirmed": False, "measured_at": time.time()}
    if hit["per_period_ms"] > budget * period_ms and not hit["confirmed"]:
        # Before a refusal, measure again; the lower estimate counts (noise only adds).
        again = measure_ms(mode, key[1], arm=spec, periods=periods)
        if again["per_period_ms"] < hit["per_period_ms"]:
            hit = {**again, "measured_at": time.time()}
        hit["confirmed"] = True
        cached = False
    with _LOCK:
        _CACHE[key] = hit
    cost = float(hit["per_period_ms"])
    shortest = math.ceil(cost / budget * 2.0) / 2.0 / 1e3  # ms, rounded up to 0.5 ms
    return {
        "mode": mode, "group": key[1], "arm": spec.name, "joints": list(joints),
        "per_period_ms": round(cost, 4), "max_ms": round(float(hit["max_ms"]), 4),
        "per_side_ms": {r: round(v, 4) for r, v in hit["per_side_ms"].items()},
        "setup_ms": round(float(hit["setup_ms"]), 1), "samples": hit["samples"],
        "period_ms": period_ms, "budget": budget,
        "feasible": cost <= budget * period_ms,
        "shortest_feasible_period_s": max(shortest, 0.0005),
        "cached": cached, "measured_at": hit["measured_at"],
    }
