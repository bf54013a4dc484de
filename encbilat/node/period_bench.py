"""``encbilat bench crypto``: the crypto primitives plus all crypto of one node's period.

The per-group primitives are :mod:`encbilat.crypto.bench`; :func:`node_period` builds a
leader's and a follower's encrypted controllers (control/, the default arm's limits
from plant/), so it sits in the node layer, above both. Prints one JSON object (see
:mod:`encbilat.crypto.bench` for the fields of ``results``).

Run: ``encbilat bench crypto --json`` or ``python bench/crypto.py --json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Sequence
from typing import Any

from encbilat.control import controller_matrix
from encbilat.control.encrypted import SHARED_COLUMNS
from encbilat.control.factory import SideKeys, build_side_controllers
from encbilat.control.params import CONTROLLER_PARAMS
from encbilat.control.preflight import xi_bounds
from encbilat.crypto import bench as crypto_bench
from encbilat.crypto.bench import calibration
from encbilat.crypto.group import get_group
from encbilat.crypto.keys import KeyPair
from encbilat.plant.arm import DEFAULT_ARM

__all__ = ["main", "node_period", "run"]


def node_period(group: str = "ffdhe2048", *, periods: int = 60, period_s: float = 0.01,
                calib: dict[str, Any] | None = None, exponent_bits: int | None = None,
                share_cross: bool = True) -> dict[str, Any]:
    """All crypto of one node in one period, as the real-time loop does it, in-process.

    A leader and a follower side (yaw and pitch encrypted controllers each, the
    project's Φ at ``period_s``) exchange messages for ``periods`` periods; per side
    the thread CPU time of online (outgoing, step), unmask (incoming), refill is
    measured and given in ms and in modmul-times (``calib["modmul_2048_us"]``).
    ``exponent_bits`` overrides the group's key and randomizer length, and
    ``share_cross=False`` gives θ_own and τ̂_e,own their own randomizers instead of the
    cross values' (the levers).
    """
    return _node_period(group, periods, period_s, calib, exponent_bits, share_cross)


def _node_period(group: str, periods: int, period_s: float, calib: dict[str, Any] | None,
                 exponent_bits: int | None, share_cross: bool) -> dict[str, Any]:
    calib = calib or calibration(repeats=3)
    grp = get_group(group)
    if exponent_bits is not None:
        grp = dataclasses.replace(grp, _exp_bits=int(exponent_bits))
    lim = DEFAULT_ARM.limits
    phis = {j: controller_matrix(CONTROLLER_PARAMS[j], period_s) for j in ("yaw", "pitch")}
    bounds = {j: xi_bounds(CONTROLLER_PARAMS[j], period_s, lim[j]) for j in phis}
    kl, kf = KeyPair.generate(grp), KeyPair.generate(grp)
    shared = SHARED_COLUMNS if share_cross else ()
    sides: dict[str, dict[str, Any]]  # encrypted controllers: refill(), pool_misses
    sides = {"leader": build_side_controllers("encrypted", "leader", phis,
                                              keys=SideKeys(kl, kf.public), xi_bounds=bounds,
                                              shadow=False, shared_columns=shared),
             "follower": build_side_controllers("encrypted", "follower", phis,
                                                keys=SideKeys(kf, kl.public),
                                                xi_bounds=bounds, shadow=False,
                                                shared_columns=shared)}
    del kl, kf
    ns = {r: {"online": 0, "unmask": 0, "refill": 0} for r in sides}
    clock = time.thread_time_ns
    msgs: dict[str, dict[str, Any]] = {}
    for k in range(periods + 5):
        for role, ctrls in sides.items():
            t0 = clock()
            out = {j: c.outgoing(0.01 * j.__len__(), k) for j, c in ctrls.items()}
            t1 = clock()
            msgs[role] = out
            if k >= 5:
                ns[role]["online"] += t1 - t0
        for role, ctrls in sides.items():
            peer = msgs["follower" if role == "leader" else "leader"]
            t0 = clock()
            for j, c in ctrls.items():
                c.incoming(peer[j])
            t1 = clock()
            for c in ctrls.values():
                c.step(0.0, 0.0, 0.0)
            t2 = clock()
            for c in ctrls.values():
                c.refill(k + 1)
            t3 = clock()
            if k >= 5:
                ns[role]["unmask"] += t1 - t0
                ns[role]["online"] += t2 - t1
                ns[role]["refill"] += t3 - t2
    mm_us = float(calib["modmul_2048_us"])
    out_: dict[str, Any] = {"group": group, "period_ms": period_s * 1e3, "periods": periods,
                            "exponent_bits": grp.default_exponent_bits,
                            "share_cross_randomizers": share_cross}
    for role, d in ns.items():
        per = {ph: v / periods for ph, v in d.items()}
        out_[role] = {
            "phase_ms": {ph: round(v / 1e6, 4) for ph, v in per.items()},
            "phase_modmuls": {ph: round(v / 1e3 / mm_us, 1) for ph, v in per.items()},
            "total_modmuls": round(sum(per.values()) / 1e3 / mm_us, 1),
            "pool_misses": sum(c.pool_misses for c in sides[role].values()),
        }
    return out_


def run(groups: Sequence[str] = crypto_bench.DEFAULT_GROUPS, *, widths: bool = True,
        **kw: Any) -> dict[str, Any]:
    """The crypto bench: each group's primitives, one node's period and the levers.

    Returns ``{"calibration", "bench", "results", "node_period", "levers"[,
    "table_width_cache"]}`` (see :func:`encbilat.crypto.bench.run`).
    """
    out = crypto_bench.run(groups, widths=widths, **kw)
    out["node_period"] = node_period(calib=out["calibration"])
    # the levers, each against the same period without it (modmul-times per period)
    cal = out["calibration"]
    long_exp = node_period(calib=cal, exponent_bits=256)
    unshared = node_period(calib=cal, share_cross=False)

    def total(n: dict[str, Any]) -> dict[str, Any]:
        return {r: n[r]["total_modmuls"] for r in ("leader", "follower")} | {
            "refill": {r: n[r]["phase_modmuls"]["refill"] for r in ("leader", "follower")}}

    out["levers"] = {
        "exponent_bits": {str(n["exponent_bits"]): total(n)
                          for n in (out["node_period"], long_exp)},
        "shared_cross_randomizers": {"on": total(out["node_period"]),
                                     "off": total(unshared)}}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``encbilat bench crypto [--json] [--groups G,G] [--steps N]``."""
    ap = argparse.ArgumentParser(prog="encbilat bench crypto",
                                 description="benchmark one encrypted controller step")
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--groups", default=",".join(crypto_bench.DEFAULT_GROUPS),
                    help="comma-separated group names (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=None, help="online steps per group")
    ap.add_argument("--exponent-bits", type=int, default=None,
                    help="exponent length (default: the group's)")
    ap.add_argument("--no-widths", action="store_true",
                    help="skip the table width vs cache measurement (6 tables per width)")
    args = ap.parse_args(list(argv) if argv is not None else None)
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    out = run(groups, widths=not args.no_widths, steps=args.steps,
              exponent_bits=args.exponent_bits)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
