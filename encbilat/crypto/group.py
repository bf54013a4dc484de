"""Safe-prime groups for ElGamal: RFC 7919 constants and fresh (insecure) primes.

A :class:`Group` is a safe prime :math:`p = 2q + 1` (``q`` prime) and a generator ``g`` of
the subgroup of quadratic residues :math:`\\mathcal{M} = QR_p` of order ``q``. The
plaintext space and every ciphertext component live in that subgroup.

Two sources:

- RFC 7919 groups ``ffdhe2048``, ``ffdhe3072``, ``ffdhe4096`` (``g = 2``; 2 is a QR
  because :math:`p \\equiv 7 \\pmod 8`), embedded as hex constants computed once from
  :math:`p = 2^n - 2^{n-64} + (\\lfloor 2^{n-130} e \\rfloor + c)\\,2^{64} - 1`.
- Fresh safe primes of 32–512 bits (``safe-N``) for reproducing the seed paper
  (128 bit). These are **insecure** demonstrations: ``group.secure is False``.

Example:
    >>> g = get_group("ffdhe2048")
    >>> g.bits, g.secure, g.default_exponent_bits
    (2048, True, 225)
    >>> small = generate_group(64)
    >>> small.secure, small.bits
    (False, 64)
    >>> Group.from_json(small.to_json()) == small
    True
"""

from __future__ import annotations

import math
import re
import secrets
import threading
from dataclasses import dataclass, field
from typing import Any

import gmpy2
import numpy as np
from gmpy2 import mpz

from encbilat.errors import CiphertextError, ConfigError

__all__ = [
    "FFDHE_NAMES",
    "GROUP_NAMES",
    "MAX_FRESH_BITS",
    "MIN_FRESH_BITS",
    "SECURE_MIN_BITS",
    "Group",
    "generate_group",
    "get_group",
    "is_quadratic_residue",
]

#: Names offered to users (``safe-128`` is generated fresh on every request).
GROUP_NAMES: tuple[str, ...] = ("safe-128", "ffdhe2048", "ffdhe3072", "ffdhe4096")
#: The embedded RFC 7919 groups.
FFDHE_NAMES: tuple[str, ...] = ("ffdhe2048", "ffdhe3072", "ffdhe4096")
MIN_FRESH_BITS = 32
MAX_FRESH_BITS = 512
#: Groups with a smaller modulus are labelled insecure (RFC 7919's smallest group).
SECURE_MIN_BITS = 2048

# RFC 7919 Appendix A, computed once offline with the formula in the module docstring
# (gmpy2 mpfr, 6000-bit e); tests/test_crypto_group.py recomputes and compares.
_FFDHE2048_HEX = (
    "FFFFFFFFFFFFFFFFADF85458A2BB4A9AAFDC5620273D3CF1D8B9C583CE2D3695"
    "A9E13641146433FBCC939DCE249B3EF97D2FE363630C75D8F681B202AEC4617A"
    "D3DF1ED5D5FD65612433F51F5F066ED0856365553DED1AF3B557135E7F57C935"
    "984F0C70E0E68B77E2A689DAF3EFE8721DF158A136ADE73530ACCA4F483A797A"
    "BC0AB182B324FB61D108A94BB2C8E3FBB96ADAB760D7F4681D4F42A3DE394DF4"
    "AE56EDE76372BB190B07A7C8EE0A6D709E02FCE1CDF7E2ECC03404CD28342F61"
    "9172FE9CE98583FF8E4F1232EEF28183C3FE3B1B4C6FAD733BB5FCBC2EC22005"
    "C58EF1837D1683B2C6F34A26C1B2EFFA886B423861285C97FFFFFFFFFFFFFFFF"
)

_FFDHE3072_HEX = (
    "FFFFFFFFFFFFFFFFADF85458A2BB4A9AAFDC5620273D3CF1D8B9C583CE2D3695"
    "A9E13641146433FBCC939DCE249B3EF97D2FE363630C75D8F681B202AEC4617A"
    "D3DF1ED5D5FD65612433F51F5F066ED0856365553DED1AF3B557135E7F57C935"
    "984F0C70E0E68B77E2A689DAF3EFE8721DF158A136ADE73530ACCA4F483A797A"
    "BC0AB182B324FB61D108A94BB2C8E3FBB96ADAB760D7F4681D4F42A3DE394DF4"
    "AE56EDE76372BB190B07A7C8EE0A6D709E02FCE1CDF7E2ECC03404CD28342F61"
    "9172FE9CE98583FF8E4F1232EEF28183C3FE3B1B4C6FAD733BB5FCBC2EC22005"
    "C58EF1837D1683B2C6F34A26C1B2EFFA886B4238611FCFDCDE355B3B6519035B"
    "BC34F4DEF99C023861B46FC9D6E6C9077AD91D2691F7F7EE598CB0FAC186D91C"
    "AEFE130985139270B4130C93BC437944F4FD4452E2D74DD364F2E21E71F54BFF"
    "5CAE82AB9C9DF69EE86D2BC522363A0DABC521979B0DEADA1DBF9A42D5C4484E"
    "0ABCD06BFA53DDEF3C1B20EE3FD59D7C25E41D2B66C62E37FFFFFFFFFFFFFFFF"
)

_FFDHE4096_HEX = (
    "FFFFFFFFFFFFFFFFADF85458A2BB4A9AAFDC5620273D3CF1D8B9C583CE2D3695"
    "A9E13641146433FBCC939DCE249B3EF97D2FE363630C75D8F681B202AEC4617A"
    "D3DF1ED5D5FD65612433F51F5F066ED0856365553DED1AF3B557135E7F57C935"
    "984F0C70E0E68B77E2A689DAF3EFE8721DF158A136ADE73530ACCA4F483A797A"
    "BC0AB182B324FB61D108A94BB2C8E3FBB96ADAB760D7F4681D4F42A3DE394DF4"
    "AE56EDE76372BB190B07A7C8EE0A6D709E02FCE1CDF7E2ECC03404CD28342F61"
    "9172FE9CE98583FF8E4F1232EEF28183C3FE3B1B4C6FAD733BB5FCBC2EC22005"
    "C58EF1837D1683B2C6F34A26C1B2EFFA886B4238611FCFDCDE355B3B6519035B"
    "BC34F4DEF99C023861B46FC9D6E6C9077AD91D2691F7F7EE598CB0FAC186D91C"
    "AEFE130985139270B4130C93BC437944F4FD4452E2D74DD364F2E21E71F54BFF"
    "5CAE82AB9C9DF69EE86D2BC522363A0DABC521979B0DEADA1DBF9A42D5C4484E"
    "0ABCD06BFA53DDEF3C1B20EE3FD59D7C25E41D2B669E1EF16E6F52C3164DF4FB"
    "7930E9E4E58857B6AC7D5F42D69F6D187763CF1D5503400487F55BA57E31CC7A"
    "7135C886EFB4318AED6A1E012D9E6832A907600A918130C46DC778F971AD0038"
    "092999A333CB8B7A1A1DB93D7140003C2A4ECEA9F98D0ACC0A8291CDCEC97DCF"
    "8EC9B55A7F88A46B4DB5A851F44182E1C68A007E5E655F6AFFFFFFFFFFFFFFFF"
)

#: (n, c) of the RFC 7919 formula, hex of p, and the short-exponent default (bits):
#: RFC 7919 §5.2's figures, 225/275/325 bits (twice the group's security strength,
#: so Pollard's kangaroo on the exponent costs no less than the index calculus on p).
#: Security argument: README "Crypto" (short exponents). Every fixed-base
#: exponentiation costs ceil(bits / w) multiplications, so 225 instead of 256 bits is
#: 19 instead of 22 at w = 12.
_FFDHE: dict[str, tuple[int, int, str, int]] = {
    "ffdhe2048": (2048, 560316, _FFDHE2048_HEX, 225),
    "ffdhe3072": (3072, 2625351, _FFDHE3072_HEX, 275),
    "ffdhe4096": (4096, 5736041, _FFDHE4096_HEX, 325),
}
_FFDHE_BY_P: dict[int, str] = {}

_SAFE_NAME = re.compile(r"^safe-(\d+)$")
_MR_REPS = 32


def is_quadratic_residue(x: int, p: int) -> bool:
    """True if ``x`` is a nonzero quadratic residue modulo the odd prime ``p``."""
    return gmpy2.jacobi(x, p) == 1


@dataclass(frozen=True, slots=True)
class Group:
    """A safe-prime group ``p = 2q + 1`` with generator ``g`` of the order-``q`` QR subgroup.

    Attributes:
        name: ``"ffdhe2048"`` etc., or ``"safe-N"`` for a fresh prime of N bits.
        p: the safe prime (``gmpy2.mpz``).
        q: ``(p - 1) // 2``, prime; the order of the plaintext space.
        g: generator of the quadratic residues (order ``q``).
        secure: False for every group below 2048 bits (demonstration only).

    Construct with :func:`get_group`, :func:`generate_group` or :meth:`from_json`;
    the constructor itself does not re-run the primality tests.
    """

    name: str
    p: Any
    q: Any
    g: Any
    secure: bool
    _exp_bits: int = field(default=0, repr=False, compare=False)

    @property
    def bits(self) -> int:
        """Bit length of ``p``."""
        return int(self.p.bit_length())

    @property
    def byte_length(self) -> int:
        """Length in bytes of one serialized group element (big-endian, fixed)."""
        return (self.bits + 7) // 8

    @property
    def default_exponent_bits(self) -> int:
        """Default length of secret keys and ElGamal randomizers (a group parameter).

        RFC 7919 groups: the §5.2 short-exponent figure (ffdhe2048 225, ffdhe3072 275,
        ffdhe4096 325 bits). Fresh ``safe-N`` groups: full length (``|q|``).
        """
        return self._exp_bits or int(self.q.bit_length())

    @property
    def full_exponent_bits(self) -> int:
        """Bit length of ``q`` (a full-length exponent)."""
        return int(self.q.bit_length())

    def is_element(self, x: Any) -> bool:
        """True if ``x`` is an element of the plaintext/ciphertext group (1 ≤ x < p, QR)."""
        try:
            xi = mpz(x)
        except (TypeError, ValueError):
            return False
        return 1 <= xi < self.p and gmpy2.jacobi(xi, self.p) == 1

    def validate_element(self, x: Any, what: str = "group element") -> Any:
        """Return ``x`` as ``mpz`` if it is a group element, else raise :class:`CiphertextError`.

        Example:
            >>> grp = get_group("ffdhe2048")
            >>> grp.validate_element(0)
            Traceback (most recent call last):
            ...
            encbilat.errors.CiphertextError: ...
        """
        try:
            xi = mpz(x)
        except (TypeError, ValueError) as exc:
            raise CiphertextError(
                f"{what}: expected an integer, got {type(x).__name__}"
            ) from exc
        if not 1 <= xi < self.p:
            raise CiphertextError(
                f"{what}: expected 1 <= c < p ({self.name}, {self.bits} bit), got a value "
                f"{'<= 0' if xi < 1 else '>= p'}; the data is corrupt or for another group"
            )
        if gmpy2.jacobi(xi, self.p) != 1:
            raise CiphertextError(
                f"{what}: expected a quadratic residue mod p (subgroup of order q), got a "
                "non-residue; the data was tampered with or is not an ElGamal ciphertext"
            )
        return xi

    def element_to_bytes(self, x: Any) -> bytes:
        """Fixed-length big-endian encoding of one element (``byte_length`` bytes)."""
        return int(x).to_bytes(self.byte_length, "big")

    def element_from_bytes(self, data: bytes, what: str = "group element") -> Any:
        """Inverse of :meth:`element_to_bytes`, with validation."""
        if len(data) != self.byte_length:
            raise CiphertextError(
                f"{what}: expected {self.byte_length} bytes for {self.name}, got {len(data)}"
            )
        return self.validate_element(int.from_bytes(data, "big"), what)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (hex strings); reload with :meth:`from_json`."""
        return {
            "name": self.name,
            "p": format(int(self.p), "x"),
            "g": format(int(self.g), "x"),
            "bits": self.bits,
            "secure": self.secure,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Group:
        """Load and validate a group (safe prime, ``g`` of order ``q``).

        Raises:
            ConfigError: missing fields, bad hex, not a safe prime, bad generator, or a
                ``secure`` claim that does not hold.
        """
        if not isinstance(d, dict):
            raise ConfigError(f"group JSON: expected an object, got {type(d).__name__}")
        try:
            p = mpz(int(str(d["p"]), 16))
            g = mpz(int(str(d["g"]), 16))
        except KeyError as exc:
            raise ConfigError(
                f"group JSON: missing field {exc.args[0]!r}; expected 'p' and 'g' as hex"
            ) from exc
        except ValueError as exc:
            raise ConfigError("group JSON: 'p' and 'g' must be hexadecimal strings") from exc
        group = _build(p, g, name=d.get("name"), validate=True)
        claimed = d.get("secure")
        if claimed is True and not group.secure:
            raise ConfigError(
                f"group JSON claims secure=true but p has {group.bits} bits "
                f"(< {SECURE_MIN_BITS}); such groups are demonstration-only. Fix the file."
            )
        return group


def _check_safe_prime(p: Any, g: Any) -> None:
    if p.bit_length() < MIN_FRESH_BITS or p % 2 == 0:
        raise ConfigError(
            f"group: p must be an odd safe prime of at least {MIN_FRESH_BITS} bits, "
            f"got {p.bit_length()} bits"
        )
    q = (p - 1) // 2
    if not gmpy2.is_prime(q, _MR_REPS) or not gmpy2.is_prime(p, _MR_REPS):
        raise ConfigError(
            f"group: p ({p.bit_length()} bit) is not a safe prime (p and (p-1)/2 must both "
            "be prime); regenerate it with 'encbilat group generate'"
        )
    if not 2 <= g <= p - 2 or gmpy2.powmod(g, q, p) != 1:
        raise ConfigError(
            "group: g must generate the order-q subgroup of quadratic residues "
            "(2 <= g <= p-2 and g^q = 1 mod p); use g = 4 or g = 2 when p = 7 mod 8"
        )


def _build(p: Any, g: Any, *, name: Any = None, validate: bool) -> Group:
    ff = _ffdhe_by_p().get(int(p))
    if ff is not None and int(g) == 2:
        return get_group(ff)
    if validate:
        _check_safe_prime(p, g)
    bits = int(p.bit_length())
    label = name if isinstance(name, str) and name else f"safe-{bits}"
    if label in FFDHE_NAMES:
        raise ConfigError(
            f"group JSON: named {label!r} but p/g differ from RFC 7919's {label}; "
            "rename the group or restore the RFC constants"
        )
    return Group(name=label, p=p, q=(p - 1) // 2, g=g, secure=bits >= SECURE_MIN_BITS)


def _ffdhe_by_p() -> dict[int, str]:
    if not _FFDHE_BY_P:
        for name, (_, _, hx, _) in _FFDHE.items():
            _FFDHE_BY_P[int(hx, 16)] = name
    return _FFDHE_BY_P


_cache: dict[str, Group] = {}
_cache_lock = threading.Lock()


def get_group(name: str) -> Group:
    """Return a named group.

    ``"ffdhe2048" | "ffdhe3072" | "ffdhe4096"`` give the embedded RFC 7919 groups (cached);
    ``"safe-N"`` with 32 ≤ N ≤ 512 gives a FRESH insecure safe-prime group each call.

    Raises:
        ConfigError: unknown name or N out of range.
    """
    if name in _FFDHE:
        with _cache_lock:
            grp = _cache.get(name)
            if grp is None:
                _, _, hx, ebits = _FFDHE[name]
                p = mpz(int(hx, 16))
                grp = Group(name=name, p=p, q=(p - 1) // 2, g=mpz(2), secure=True,
                            _exp_bits=ebits)
                _cache[name] = grp
            return grp
    m = _SAFE_NAME.match(name) if isinstance(name, str) else None
    if m is None:
        raise ConfigError(
            f"unknown group {name!r}; expected one of {', '.join(GROUP_NAMES)} "
            f"or 'safe-N' with {MIN_FRESH_BITS} <= N <= {MAX_FRESH_BITS}"
        )
    return generate_group(int(m.group(1)))


_SMALL_PRIMES: np.ndarray | None = None


def _small_primes(limit: int = 1 << 15) -> np.ndarray:
    global _SMALL_PRIMES
    if _SMALL_PRIMES is None:
        sieve = np.ones(limit, dtype=bool)
        sieve[:2] = False
        for i in range(2, math.isqrt(limit) + 1):
            if sieve[i]:
                sieve[i * i :: i] = False
        _SMALL_PRIMES = np.flatnonzero(sieve)[1:]  # odd primes only
    return _SMALL_PRIMES


def generate_group(bits: int) -> Group:
    """Generate a fresh safe-prime group of exactly ``bits`` bits (INSECURE, demo only).

    Candidates ``q ≡ 3 (mod 4)`` (so ``p = 2q+1 ≡ 7 (mod 8)`` and ``g = 2`` is a QR) are
    sieved against the odd primes below 2^15 for both ``q`` and ``2q+1``, then tested with
    ``gmpy2.is_prime``. A 128-bit group takes a few milliseconds.

    Raises:
        ConfigError: ``bits`` outside 32…512.
    """
    if isinstance(bits, bool) or not isinstance(bits, int) or not (
        MIN_FRESH_BITS <= bits <= MAX_FRESH_BITS
    ):
        raise ConfigError(
            f"group bits: expected an integer {MIN_FRESH_BITS}..{MAX_FRESH_BITS}, got {bits!r}; "
            "for real security use ffdhe2048/ffdhe3072/ffdhe4096"
        )
    primes = _small_primes()
    qbits = bits - 1
    window = 1 << 13
    limit_primes = primes[primes < (1 << max(qbits - 2, 3))]
    while True:
        # q0 random with top bit set, q0 ≡ 3 (mod 4); candidates q = q0 + 4k.
        q0 = (secrets.randbits(qbits - 1) | (1 << (qbits - 1)) | 3)
        if (q0 + 4 * window).bit_length() != qbits:
            continue
        ok = np.ones(window, dtype=bool)
        for ell in limit_primes.tolist():
            inv4 = pow(4, -1, ell)
            # q ≡ 0 (mod ℓ)
            k1 = (-q0 * inv4) % ell
            ok[k1::ell] = False
            # 2q + 1 ≡ 0 (mod ℓ)  <=>  q ≡ -1/2 (mod ℓ)
            k2 = ((-pow(2, -1, ell) - q0) * inv4) % ell
            ok[k2::ell] = False
        for k in np.flatnonzero(ok).tolist():
            q = mpz(q0 + 4 * k)
            p = 2 * q + 1
            if gmpy2.powmod(2, p - 1, p) != 1 or not gmpy2.is_prime(q, 1):
                continue
            if gmpy2.is_prime(q, _MR_REPS) and gmpy2.is_prime(p, _MR_REPS):
                return Group(name=f"safe-{bits}", p=p, q=q, g=mpz(2), secure=False)
