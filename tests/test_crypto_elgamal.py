"""Keys, encoding, ciphertexts, reference Enc/Dec, fixed-base tables and the Encryptor."""

from __future__ import annotations

import copy
import pickle

import gmpy2
import pytest
from gmpy2 import mpz
from hypothesis import given, settings
from hypothesis import strategies as st

from encbilat.crypto import (
    QR_MAX_STEP,
    Ciphertext,
    Encoder,
    Encryptor,
    KeyPair,
    PublicKey,
    get_group,
    reference,
)
from encbilat.crypto.fastexp import FixedBaseTable
from encbilat.errors import CiphertextError, ConfigError, OverflowRiskError
from tests._crypto_fixtures import group128

G2048 = get_group("ffdhe2048")


@pytest.fixture(scope="module")
def kp128() -> KeyPair:
    return KeyPair.generate(group128())


@pytest.fixture(scope="module")
def kp2048() -> KeyPair:
    return KeyPair.generate(G2048)


# -- keys ---------------------------------------------------------------------------------


def test_key_exponent_lengths(kp128: KeyPair, kp2048: KeyPair) -> None:
    assert kp2048.exponent_bits == 225 and kp2048._s.bit_length() <= 225
    assert kp128.exponent_bits == 127
    assert KeyPair.generate(G2048, exponent_bits=4096).exponent_bits == 2047  # clamped
    full = KeyPair.generate(G2048, exponent_bits=2047)
    assert full._s < G2048.q
    with pytest.raises(ConfigError, match=">= 64"):
        KeyPair.generate(G2048, exponent_bits=32)
    assert kp2048.public.h == gmpy2.powmod(G2048.g, kp2048._s, G2048.p)


def test_secret_never_shown_or_pickled(kp128: KeyPair) -> None:
    s = str(int(kp128._s))
    hx = format(int(kp128._s), "x")
    for text in (repr(kp128), str(kp128), kp128.describe(), f"{kp128}"):
        assert s not in text and hx not in text
        assert "fingerprint" in text
    with pytest.raises(TypeError, match="secret"):
        pickle.dumps(kp128)
    with pytest.raises(TypeError, match="secret"):
        copy.deepcopy(kp128)
    assert not hasattr(kp128, "__dict__")


def test_fingerprint_and_public_key_bytes(kp128: KeyPair) -> None:
    pk = kp128.public
    assert len(pk.fingerprint) == 16 and int(pk.fingerprint, 16) >= 0
    assert kp128.fingerprint == pk.fingerprint
    other = KeyPair.generate(group128())
    assert other.fingerprint != pk.fingerprint
    back = PublicKey.from_bytes(pk.group, pk.to_bytes())
    assert back == pk and back.fingerprint == pk.fingerprint
    assert PublicKey.from_json(pk.to_json()) == pk
    assert KeyPair.generate(group128(), epoch=3).public.epoch == 3
    bad = pk.to_bytes()[:4] + int(pk.group.p - 1).to_bytes(pk.group.byte_length, "big")
    with pytest.raises(CiphertextError, match="quadratic residue"):
        PublicKey.from_bytes(pk.group, bad)
    with pytest.raises(CiphertextError, match="bytes"):
        PublicKey.from_bytes(pk.group, pk.to_bytes()[:-1])


# -- reference ElGamal ----------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(a=st.integers(min_value=1), b=st.integers(min_value=1))
def test_enc_dec_and_homomorphic_product_128(kp128: KeyPair, a: int, b: int) -> None:
    grp = kp128.group
    ma, mb = gmpy2.powmod(grp.g, a, grp.p), gmpy2.powmod(grp.g, b, grp.p)
    ca, cb = reference.encrypt(kp128.public, ma), reference.encrypt(kp128.public, mb)
    assert reference.decrypt(kp128, ca) == ma
    assert reference.decrypt(kp128, reference.multiply(ca, cb, grp)) == ma * mb % grp.p
    assert reference.decrypt(kp128, ca.multiply(cb, grp)) == ma * mb % grp.p


def test_enc_dec_ffdhe2048(kp2048: KeyPair) -> None:
    enc = Encoder(G2048, 1e16)
    ma, mb = enc.encode(-1.25), enc.encode(3.5)
    ca, cb = reference.encrypt(kp2048.public, ma), reference.encrypt(kp2048.public, mb)
    assert reference.decrypt(kp2048, ca) == ma
    prod = reference.decrypt(kp2048, reference.multiply(ca, cb, G2048))
    assert prod == ma * mb % G2048.p
    assert enc.decode(prod) == enc.decode(ma) * enc.decode(mb)
    assert ca != reference.encrypt(kp2048.public, ma)  # randomized


# -- encoding -------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(x=st.floats(min_value=-1e3, max_value=1e3, allow_nan=False))
def test_encode_decode_round_trip(x: float) -> None:
    grp = group128()
    enc = Encoder(grp, 1e16)
    m = enc.encode(x)
    assert 1 <= m < grp.p and grp.is_element(m)
    a = enc.decode(m)
    assert abs(a - round(x * 1e16)) <= QR_MAX_STEP
    # within 1/γ (rounding) plus the QR step, and the float error of γx itself
    step = abs(a - round(x * 1e16))
    assert abs(enc.decode_real(m) - x) <= (0.5 + step) / 1e16 + abs(x) * 2e-16


def test_encode_negative_and_zero() -> None:
    grp = group128()
    enc = Encoder(grp, 1.0)
    assert enc.encode(0.0) == 1 and enc.decode(enc.encode(0.0)) == 1  # nearest QR of 0
    assert enc.decode(enc.encode(-1.0)) != -1  # -1 is a non-residue (p ≡ 3 mod 4)
    for a in range(-200, 201):
        q = enc.decode(enc.encode(float(a)))
        assert grp.is_element(q % grp.p)
        if a > 0 and gmpy2.jacobi(a, grp.p) == 1:
            assert q == a
        if a < 0 and gmpy2.jacobi(-a, grp.p) == -1:
            assert q == a
        # nearest: no QR strictly closer
        d = abs(q - a)
        for b in range(a - d + 1, a + d):
            assert b == 0 or not grp.is_element(b % grp.p)
    enc16 = Encoder(grp, 1e16)
    assert abs(enc16.decode_real(enc16.encode(-2.5e-3)) + 2.5e-3) < 1e-14
    assert enc16.decode(enc16.encode(1e-20)) == 1


def test_encoder_rejects_bad_values() -> None:
    grp = group128()
    with pytest.raises(ConfigError, match="gamma"):
        Encoder(grp, 0.0)
    with pytest.raises(ConfigError, match="finite"):
        Encoder(grp, 1e16).encode(float("nan"))
    with pytest.raises(OverflowRiskError, match="lower γ"):
        Encoder(grp, 1e16).encode(1e30)


def test_decode_signed_boundary() -> None:
    grp = group128()
    enc = Encoder(grp, 1.0)
    assert enc.decode(grp.q) == int(grp.q) and enc.decode(grp.q + 1) == int(grp.q + 1 - grp.p)


# -- ciphertext wire form -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_ciphertext_bytes_and_validation(name: str, kp128: KeyPair, kp2048: KeyPair) -> None:
    kp = kp128 if name == "safe-128" else kp2048
    grp = kp.group
    ct = reference.encrypt(kp.public, Encoder(grp, 1e6).encode(0.5))
    data = ct.to_bytes(grp)
    assert len(data) == 2 * grp.byte_length
    assert Ciphertext.from_bytes(grp, data) == ct
    n = grp.byte_length
    nonres = int(grp.p - 1)
    bad = {
        "zero": (0).to_bytes(n, "big") + data[n:],
        "p": int(grp.p).to_bytes(n, "big") + data[n:],
        "nonres": data[:n] + nonres.to_bytes(n, "big"),
    }
    for key, blob in bad.items():
        with pytest.raises(CiphertextError, match=r"1 <= c < p|quadratic"):
            Ciphertext.from_bytes(grp, blob)
    for blob in (data[:-1], data + b"\x00", b""):
        with pytest.raises(CiphertextError, match="bytes"):
            Ciphertext.from_bytes(grp, blob)
    with pytest.raises(CiphertextError):
        Ciphertext(mpz(0), ct.c2).validated(grp)


# -- fast path building blocks --------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(e=st.integers(min_value=0, max_value=2**256 - 1))
def test_fixed_base_table_matches_powmod(e: int) -> None:
    t = _table_2048()
    assert t.pow(e) == gmpy2.powmod(G2048.g, e, G2048.p)


def _table_2048(cache: dict = {}) -> FixedBaseTable:
    if "t" not in cache:
        cache["t"] = FixedBaseTable(G2048.g, G2048.p, 256)
    return cache["t"]


def test_fixed_base_table_wide_exponents() -> None:
    grp = group128()
    t = FixedBaseTable(grp.g, grp.p, 700)  # w = 4 path
    for e in (0, 1, 15, 16, 2**699 + 12345, 2**700 - 1):
        assert t.pow(e) == gmpy2.powmod(grp.g, e, grp.p)
    with pytest.raises(ValueError, match="exponent"):
        t.pow(2**700)


def test_encryptor_pool(kp2048: KeyPair) -> None:
    enc = Encryptor(kp2048.public, 1e16, pool_capacity=5)
    assert enc.pool_size == 0
    assert enc.refill() == 5 and enc.pool_size == 5
    cts = [enc.encrypt(v) for v in (1.0, -2.0, 0.0, 3.25, -1e-3, 7.0)]
    assert enc.pool_size == 0 and enc.pool_misses == 1
    vals = [enc.encoder.decode_real(reference.decrypt(kp2048, c)) for c in cts]
    assert vals == pytest.approx([1.0, -2.0, 1e-16, 3.25, -1e-3, 7.0], abs=1e-14)
    assert len({c.c1 for c in cts}) == len(cts)  # randomizers never reused
    assert enc.refill(2) == 2 and enc.refill(1) == 0
