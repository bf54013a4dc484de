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

Run: ``encbilat bench crypto --json`` or ``python bench/crypto.py --json`` (both go
through :mod:`encbilat.node.period_bench`, which adds one node's whole period).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import gmpy2
import numpy as np

from encbilat.crypto import reference
from encbilat.crypto.encoding import signed_decode
from encbilat.crypto.encryptor import Encryptor
from encbilat.crypto.fastexp import FixedBaseTable, table_for
from encbilat.crypto.group import get_group
from encbilat.crypto.keys import KeyPair, random_exponents
from encbilat.crypto.matrix import ControllerSide, EncryptedMatrix
from encbilat.crypto.overflow import check_overflow
from encbilat.crypto.plant import PlantSide

__all__ = ["bench_group", "calibration", "run", "table_width_cache"]

DEFAULT_GROUPS = ("safe-128", "ffdhe2048", "ffdhe3072")
_STEPS = {"safe-128": 1000, "ffdhe2048": 300, "ffdhe3072": 150, "ffdhe4096": 60}
_REF_STEPS = {"safe-128": 50, "ffdhe2048": 10, "ffdhe3072": 5, "ffdhe4096": 3}


def calibration(*, repeats: int = 5) -> dict[str, Any]:
    """How fast this machine is right now: every bench JSON starts with this object.

    Measures, on the calling thread's CPU clock (``time.thread_time_ns``, so time the
    process spent descheduled does not count), the median over ``repeats`` runs of

    - ``modmul_2048_us``: one 2048-bit modular multiplication ``a·b mod p``
      (ffdhe2048, a chain of 2000);
    - ``fixed_base_exp_us``: one fixed-base exponentiation ``g^r`` with a 256-bit
      exponent from the window table (the path every randomizer takes; the table is
      the process-wide one for ``g``, built here if needed).

    Figures in "modmul-times" elsewhere divide CPU time by ``modmul_2048_us``; they
    compare across hours and days of a machine whose speed varies (2× measured).

    Example:
        >>> c = calibration(repeats=1)
        >>> c["modmul_2048_us"] > 0 and c["fixed_base_exp_us"] > c["modmul_2048_us"]
        True
    """
    import os
    from datetime import UTC, datetime


    grp = get_group("ffdhe2048")
    p = grp.p
    table = table_for(grp.g, p, grp.default_exponent_bits)
    rng = np.random.default_rng()
    a = gmpy2.mpz(int(rng.integers(1, 2**62))) ** 40 % p
    b = gmpy2.mpz(int(rng.integers(1, 2**62))) ** 40 % p
    mm: list[float] = []
    fb: list[float] = []
    for _ in range(max(1, repeats)):
        x = a
        t0 = time.thread_time_ns()
        for _ in range(2000):
            x = x * b % p
        mm.append((time.thread_time_ns() - t0) / 2000 / 1e3)
        rs = random_exponents(grp, grp.default_exponent_bits, 100)
        t0 = time.thread_time_ns()
        table.pow_many(rs)
        fb.append((time.thread_time_ns() - t0) / 100 / 1e3)
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "modmul_2048_us": round(statistics.median(mm), 4),
        "fixed_base_exp_us": round(statistics.median(fb), 3),
        "fixed_base_exp_modmuls": round(statistics.median(fb) / statistics.median(mm), 2),
        "fixed_base_table_width": table.width,
        "exponent_bits": grp.default_exponent_bits,
        "clock": "thread CPU time",
        "load_avg": load,
        "at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def table_width_cache(widths: Sequence[int] = (8, 10, 11, 12), *, nodes: int = 2,
                      exps: int = 400) -> list[dict[str, Any]]:
    """Fixed-base exponentiation per table width with ``nodes`` nodes' tables resident.

    A node holds three tables (g, its own key, the peer's key); here ``3 × nodes``
    tables of each width are built in one process and exponentiations cycle through
    them in random order, so each lookup competes for the cache as on a machine that
    runs both nodes. Returns per width: multiplications per exponentiation, µs per
    exponentiation and per multiplication (thread CPU time), MB per table, build ms.
    """
    import secrets

    grp = get_group("ffdhe2048")
    p = grp.p
    eb = grp.default_exponent_bits
    bases = [gmpy2.powmod(grp.g, secrets.randbits(256), p) for _ in range(3 * nodes)]
    out = []
    for w in widths:
        t0 = time.thread_time_ns()
        tables = [FixedBaseTable(b, p, eb, w) for b in bases]
        build_ms = (time.thread_time_ns() - t0) / 1e6 / len(tables)
        order = np.random.default_rng(0).integers(0, len(tables), size=exps // 4)
        t0 = time.thread_time_ns()
        for i in order:
            tables[int(i)].pow_many(random_exponents(grp, eb, 4))
        us = (time.thread_time_ns() - t0) / (4 * len(order)) / 1e3
        out.append({"width": w, "tables_resident": len(tables),
                    "exponent_bits": eb, "mults_per_exp": tables[0].multiplications,
                    "fixed_base_exp_us": round(us, 2),
                    "us_per_mult": round(us / tables[0].multiplications, 3),
                    "table_mb": round(tables[0].memory_bytes / 1e6, 2),
                    "build_ms": round(build_ms, 1)})
        del tables
    return out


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
    # lever (a): the peer's values unmasked with h^r from our own table (r known
    # through the shared cross key) instead of c1^s
    prf: list[float] = []
    for _ in range(10):
        rs = random_exponents(grp, ebits, 4)
        cts = [peer.encrypt_with(0.5, pr) for pr in peer.randomizer_pairs(rs)]
        t0 = time.thread_time_ns()
        plant.prepare_foreign_known(cts, rs)
        prf.append((time.thread_time_ns() - t0) / 1e3 / 4)
    # lever (b): subgroup membership by the Jacobi symbol (p a safe prime) vs x^q
    # (these three on the thread's CPU clock: a preemption does not count)
    xs = [peer.encrypt(0.25).c2 for _ in range(20)]
    t0 = time.thread_time_ns()
    for x in xs:
        grp.validate_element(x)
    jac_us = (time.thread_time_ns() - t0) / 1e3 / len(xs)
    t0 = time.thread_time_ns()
    for x in xs[:5]:
        gmpy2.powmod(x, grp.q, grp.p)
    pow_us = (time.thread_time_ns() - t0) / 1e3 / 5
    return {
        "fixed_base_exp_us": round(statistics.median(fb), 2),
        "table_width": table.width,
        "table_mb": round(table.memory_bytes / 1e6, 2),
        "table_build_ms": round(build_ms, 1),
        "unmask_us": round(statistics.median(single), 1),
        "unmask_batched_us_per_value": round(statistics.median(batch), 1),
        "unmask_cross_key_us_per_value": round(statistics.median(prf), 1),
        "validate_jacobi_us": round(jac_us, 2),
        "validate_powmod_q_us": round(pow_us, 1),
    }


def run(groups: Sequence[str] = DEFAULT_GROUPS, *, widths: bool = True,
        **kw: Any) -> dict[str, Any]:
    """Benchmark each group's primitives: ``{"calibration", "bench", "results"[,
    "table_width_cache"]}``.

    The whole ``encbilat bench crypto`` (with one node's period and the levers) is
    :func:`encbilat.node.period_bench.run`: it needs the controllers, a layer above.
    """
    out: dict[str, Any] = {"calibration": calibration(), "bench": "crypto"}
    out["results"] = [bench_group(g, **kw) for g in groups]
    if widths:
        out["table_width_cache"] = table_width_cache()
    return out
