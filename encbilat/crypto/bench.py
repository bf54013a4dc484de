"""Benchmark of one encrypted controller step (seed size: 7×11 dense Φ, 77 products).

Prints one JSON object::

    {"results": [{"group", "exponent_bits", "step_online_ms_median", "step_online_ms_p99",
                  "offline_ms_per_step", "reference_step_ms_median",
                  "plain_step_us_median", "max_abs_error", ...}, ...]}

*online* = encrypt ξ (11) + 77 products + decrypt/sum (the time inside a control
period); *offline* = :meth:`PlantSide.refill` per step (between periods);
*reference* = textbook Enc (2 powmods) / Dec (1 powmod) with the same exponent lengths.
Each row also has ``primitives``: one fixed-base exponentiation from the window table
(fresh exponents), the table's width / size / build time, and the peer unmasking
``c1^s`` (one :meth:`PlantSide.prepare_foreign`, and per value in a batch of 4 with
:meth:`PlantSide.prepare_foreign_many`).

Run: ``encbilat bench crypto --json`` or ``python bench/crypto.py --json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from encbilat.crypto import reference
from encbilat.crypto.encoding import signed_decode
from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.fastexp import FixedBaseTable
from encbilat.crypto.group import get_group
from encbilat.crypto.keys import KeyPair, random_exponents
from encbilat.crypto.matrix import ControllerSide, EncryptedMatrix
from encbilat.crypto.overflow import check_overflow
from encbilat.crypto.plant import PlantSide

__all__ = ["bench_group", "main", "run"]

DEFAULT_GROUPS = ("safe-128", "ffdhe2048", "ffdhe3072")
_STEPS = {"safe-128": 1000, "ffdhe2048": 300, "ffdhe3072": 150, "ffdhe4096": 60}
_REF_STEPS = {"safe-128": 50, "ffdhe2048": 10, "ffdhe3072": 5, "ffdhe4096": 3}


def _p99(xs: list[float]) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, round(0.99 * (len(s) - 1)))]


def bench_group(name: str, *, steps: int | None = None, ref_steps: int | None = None,
                exponent_bits: int | None = None, seed: int = 1) -> dict[str, Any]:
    """Measure one group; returns the result row (times in ms / µs)."""
    rng = np.random.default_rng(seed)
    grp = get_group(name)
    kp = KeyPair.generate(grp, exponent_bits=exponent_bits)
    phi = rng.uniform(-3.0, 3.0, size=(7, 11))  # dense: all 77 products happen
    bound = np.full(11, 10.0)
    gamma = 1e16  # the seed's value; lowered by powers of 10 only if the group is too small
    while not check_overflow(phi, gamma, gamma, bound, grp).fits and gamma > 1.0:
        gamma /= 10.0
    t0 = time.perf_counter()
    plant = PlantSide(kp, phi, gamma_c=gamma, gamma_p=gamma, xi_bound=bound,
                      exponent_bits=exponent_bits, pool_steps=1)
    setup_ms = (time.perf_counter() - t0) * 1e3
    ctrl = ControllerSide(EncryptedMatrix.from_bytes(plant.encrypted_matrix().to_bytes()))
    n = steps or _STEPS.get(name, 50)
    online: list[float] = []
    offline: list[float] = []
    max_err = 0.0
    xis = rng.uniform(-10.0, 10.0, size=(n, 11))
    for k in range(n):
        xi = xis[k % n]
        t0 = time.perf_counter()
        enc = plant.encrypt_inputs(xi)
        prods = ctrl.multiply(enc)
        psi = plant.decrypt_sum(prods)
        t1 = time.perf_counter()
        plant.refill()
        t2 = time.perf_counter()
        online.append((t1 - t0) * 1e3)
        offline.append((t2 - t1) * 1e3)
        max_err = max(max_err, float(np.max(np.abs(psi - phi @ xi))))
    # Reference: same exponent lengths, every Enc 2 powmods, every Dec 1 powmod.
    pk = kp.public
    ebits = plant.exponent_bits
    ref: list[float] = []
    enc_c, enc_p = plant.encoder_c, plant.encoder_p
    ref_cts = [reference.encrypt(pk, enc_c.encode(v), ebits) for v in phi.ravel()]
    ref_exact = True
    for k in range(ref_steps or _REF_STEPS.get(name, 3)):
        xi = xis[k % n]
        t0 = time.perf_counter()
        cx = [reference.encrypt(pk, enc_p.encode(v), ebits) for v in xi]
        sums = []
        ints = []
        for i in range(7):
            row = 0
            for j in range(11):
                v = signed_decode(reference.decrypt(kp, reference.multiply(
                    ref_cts[i * 11 + j], cx[j], grp)), grp)
                ints.append(v)
                row += v
            sums.append(row / plant.scale)
        ref.append((time.perf_counter() - t0) * 1e3)
        plant.decrypt_sum(ctrl.multiply(plant.encrypt_inputs(xi)))
        plant.refill()
        ref_exact &= tuple(ints) == plant.last_decoded_ints
    plain: list[float] = []
    for k in range(2000):
        xi = xis[k % n]
        t0 = time.perf_counter()
        phi @ xi
        plain.append((time.perf_counter() - t0) * 1e6)
    prim = _primitives(grp, kp, plant, ebits)
    on_med = statistics.median(online)
    ref_med = statistics.median(ref)
    return {
        "group": name,
        "group_bits": grp.bits,
        "secure": grp.secure,
        "exponent_bits": ebits,
        "gamma": gamma,
        "steps": n,
        "step_online_ms_median": round(on_med, 4),
        "step_online_ms_p99": round(_p99(online), 4),
        "offline_ms_per_step": round(statistics.median(offline), 4),
        "reference_step_ms_median": round(ref_med, 3),
        "speedup_online_vs_reference": round(ref_med / on_med, 1),
        "plain_step_us_median": round(statistics.median(plain), 3),
        "max_abs_error": max_err,
        "reference_bit_exact": bool(ref_exact),
        "setup_ms": round(setup_ms, 2),
        "pool_misses": plant.pool_misses,
        "primitives": prim,
    }


def _primitives(grp: Any, kp: KeyPair, plant: PlantSide, ebits: int) -> dict[str, Any]:
    """Micro-timings of the fast path's building blocks (µs; medians)."""
    t0 = time.perf_counter()
    table = FixedBaseTable(kp.public.h, grp.p, ebits)
    build_ms = (time.perf_counter() - t0) * 1e3
    fb: list[float] = []
    for _ in range(30):
        rs = random_exponents(grp, ebits, 9)
        t0 = time.perf_counter()
        table.pow_many(rs)
        fb.append((time.perf_counter() - t0) * 1e6 / 9)
    peer = Encryptor(kp.public, plant.encoder_p.gamma)
    single: list[float] = []
    batch: list[float] = []
    for _ in range(10):
        cts = [peer.encrypt(0.5) for _ in range(4)]
        t0 = time.perf_counter()
        plant.prepare_foreign(cts[0])
        single.append((time.perf_counter() - t0) * 1e6)
        t0 = time.perf_counter()
        plant.prepare_foreign_many(cts)
        batch.append((time.perf_counter() - t0) * 1e6 / 4)
    return {
        "fixed_base_exp_us": round(statistics.median(fb), 2),
        "table_width": table.width,
        "table_mb": round(table.memory_bytes / 1e6, 2),
        "table_build_ms": round(build_ms, 1),
        "unmask_us": round(statistics.median(single), 1),
        "unmask_batched_us_per_value": round(statistics.median(batch), 1),
    }


def run(groups: Sequence[str] = DEFAULT_GROUPS, **kw: Any) -> dict[str, Any]:
    """Benchmark each group; returns ``{"results": [...]}``."""
    return {"results": [bench_group(g, **kw) for g in groups]}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``encbilat bench crypto [--json] [--groups G,G] [--steps N]``."""
    ap = argparse.ArgumentParser(prog="encbilat bench crypto",
                                 description="benchmark one encrypted controller step")
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--groups", default=",".join(DEFAULT_GROUPS),
                    help="comma-separated group names (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=None, help="online steps per group")
    ap.add_argument("--exponent-bits", type=int, default=None,
                    help="exponent length (default: the group's)")
    args = ap.parse_args(list(argv) if argv is not None else None)
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    out = run(groups, steps=args.steps, exponent_bits=args.exponent_bits)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
