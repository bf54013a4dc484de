"""Groups: RFC 7919 constants, fresh safe primes, JSON round trip, validation, CLI."""

from __future__ import annotations

import json

import gmpy2
import pytest
from gmpy2 import mpz

from encbilat.crypto import GROUP_NAMES, Group, generate_group, get_group
from encbilat.crypto.cli import main as group_cli
from encbilat.errors import CiphertextError, ConfigError
from tests._crypto_fixtures import group128

RFC = [("ffdhe2048", 2048, 560316), ("ffdhe3072", 3072, 2625351), ("ffdhe4096", 4096, 5736041)]


@pytest.mark.parametrize(("name", "n", "c"), RFC)
def test_rfc7919_constant_matches_formula(name: str, n: int, c: int) -> None:
    ctx = gmpy2.get_context()
    old = ctx.precision
    ctx.precision = n + 256
    try:
        e = gmpy2.exp(1)
        p = (mpz(2) ** n - mpz(2) ** (n - 64)
             + (mpz(gmpy2.floor(e * mpz(2) ** (n - 130))) + c) * mpz(2) ** 64 - 1)
    finally:
        ctx.precision = old
    grp = get_group(name)
    assert grp.p == p
    assert format(int(grp.p), "X").startswith("FFFFFFFFFFFFFFFFADF85458A2BB4A9A")


@pytest.mark.parametrize(("name", "n", "_c"), RFC)
def test_rfc7919_is_safe_prime_with_generator_of_order_q(name: str, n: int, _c: int) -> None:
    grp = get_group(name)
    assert grp.bits == n and grp.byte_length == n // 8 and grp.secure
    assert gmpy2.is_prime(grp.p, 5) and gmpy2.is_prime(grp.q, 5)
    assert grp.p == 2 * grp.q + 1 and grp.p % 8 == 7
    assert grp.g == 2 and gmpy2.powmod(grp.g, grp.q, grp.p) == 1 and grp.g != 1
    assert grp.is_element(2) and not grp.is_element(grp.p - 1)  # -1 is a non-residue


def test_default_exponent_bits() -> None:
    assert [get_group(n).default_exponent_bits for n in ("ffdhe2048", "ffdhe3072",
                                                        "ffdhe4096")] == [225, 275, 325]
    # RFC 7919 §5.2: at least twice the group's security strength (103/125/150 bits)
    for name, strength in (("ffdhe2048", 103), ("ffdhe3072", 125), ("ffdhe4096", 150)):
        assert get_group(name).default_exponent_bits >= 2 * strength
    assert group128().default_exponent_bits == 127  # full length for the seed group


@pytest.mark.parametrize("bits", [32, 33, 64, 128, 200, 256])
def test_generate_group_is_safe_prime_insecure(bits: int) -> None:
    grp = generate_group(bits)
    assert grp.bits == bits and grp.secure is False and grp.name == f"safe-{bits}"
    assert gmpy2.is_prime(grp.p, 30) and gmpy2.is_prime(grp.q, 30)
    assert gmpy2.powmod(grp.g, grp.q, grp.p) == 1 and grp.g != 1


def test_fresh_groups_differ_and_names() -> None:
    a, b = get_group("safe-128"), get_group("safe-128")
    assert a.p != b.p and not a.secure
    assert get_group("safe-64").bits == 64
    assert GROUP_NAMES == ("safe-128", "ffdhe2048", "ffdhe3072", "ffdhe4096")
    for bad in ("safe-16", "safe-1024", "ffdhe1024", "nope"):
        with pytest.raises(ConfigError, match="expected"):
            get_group(bad)
    with pytest.raises(ConfigError, match=r"32\.\.512"):
        generate_group(600)


@pytest.mark.parametrize("name", ["safe-128", "ffdhe2048"])
def test_json_round_trip(name: str) -> None:
    grp = group128() if name == "safe-128" else get_group(name)
    d = json.loads(json.dumps(grp.to_json()))
    back = Group.from_json(d)
    assert back == grp and back.secure == grp.secure
    assert back.default_exponent_bits == grp.default_exponent_bits


def test_from_json_rejects_invalid() -> None:
    grp = group128()
    d = grp.to_json()
    with pytest.raises(ConfigError, match="not a safe prime"):
        Group.from_json({**d, "p": format(int(grp.p) + 2, "x")})
    with pytest.raises(ConfigError, match="order-q"):
        Group.from_json({**d, "g": format(int(grp.p) - 1, "x")})  # -1 has order 2
    with pytest.raises(ConfigError, match="claims secure"):
        Group.from_json({**d, "secure": True})
    with pytest.raises(ConfigError, match="missing field"):
        Group.from_json({"p": d["p"]})
    with pytest.raises(ConfigError, match="hexadecimal"):
        Group.from_json({**d, "p": "xyz"})
    with pytest.raises(ConfigError, match="RFC 7919"):
        Group.from_json({**d, "name": "ffdhe2048"})
    with pytest.raises(ConfigError, match="at least 32 bits"):
        Group.from_json({"p": "17", "g": "4"})


def test_validate_element() -> None:
    grp = group128()
    assert grp.validate_element(4) == 4
    for bad, msg in [(0, "1 <= c < p"), (grp.p, "1 <= c < p"), (grp.p - 1, "quadratic")]:
        with pytest.raises(CiphertextError, match=msg):
            grp.validate_element(bad)
    assert not grp.is_element("x") and not grp.is_element(0)
    with pytest.raises(CiphertextError, match="bytes"):
        grp.element_from_bytes(b"\x01")


def test_cli_generate_show_validate(tmp_path, capsys) -> None:
    out = tmp_path / "g.json"
    assert group_cli(["generate", "--bits", "64", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "INSECURE" in err
    assert Group.from_json(json.loads(out.read_text())).bits == 64
    assert group_cli(["validate", str(out)]) == 0
    cap = capsys.readouterr()
    assert cap.out.startswith("valid: safe-64") and "INSECURE" in cap.err
    assert group_cli(["show", "ffdhe2048"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["bits"] == 2048 and cap.err == ""
    assert group_cli(["show", str(out)]) == 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"p": format(2**64 + 1, "x"), "g": "2"}))
    with pytest.raises(ConfigError, match="safe prime"):
        group_cli(["validate", str(bad)])


def test_cli_via_dispatcher(tmp_path, capsys) -> None:
    from encbilat.cli import main

    out = tmp_path / "g.json"
    assert main(["group", "generate", "--bits", "48", "--out", str(out)]) == 0
    (tmp_path / "bad.json").write_text("{")
    assert main(["group", "validate", str(tmp_path / "bad.json")]) == 2
    assert "not JSON" in capsys.readouterr().err
