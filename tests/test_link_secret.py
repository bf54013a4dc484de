"""Link secret files, HKDF-SHA256 (RFC 5869 vectors) and per-direction keys."""

from __future__ import annotations

import os

import pytest

from encbilat.errors import ConfigError
from encbilat.link import (
    derive_direction_keys,
    hkdf_sha256,
    load_link_secret,
    new_link_secret,
    new_session_id,
    write_link_secret,
)
from encbilat.link.secret import hkdf_expand, hkdf_extract

# RFC 5869 appendix A, test cases 1-3 (SHA-256).
RFC5869 = [
    (
        "0b" * 22,
        "000102030405060708090a0b0c",
        "f0f1f2f3f4f5f6f7f8f9",
        42,
        "077709362c2e32df0ddc3f0dc47bba6390b6c73bb50f9c3122ec844ad7c2b3e5",
        "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf"
        "34007208d5b887185865",
    ),
    (
        bytes(range(0x00, 0x50)).hex(),
        bytes(range(0x60, 0xB0)).hex(),
        bytes(range(0xB0, 0x100)).hex(),
        82,
        "06a6b88c5853361a06104c9ceb35b45cef760014904671014a193f40c15fc244",
        "b11e398dc80327a1c8e7f78c596a49344f012eda2d4efad8a050cc4c19afa97c"
        "59045a99cac7827271cb41c65e590e09da3275600c2f09b8367793a9aca3db71"
        "cc30c58179ec3e87c14c01d5c1f3434f1d87",
    ),
    (
        "0b" * 22,
        "",
        "",
        42,
        "19ef24a32c717b167f33a91d6f648bdf96596776afdb6377ac434c1c293ccb04",
        "8da4e775a563c18f715f802a063c5a31b8a11f5c5ee1879ec3454e5f3c738d2d"
        "9d201395faa4b61a96c8",
    ),
]


@pytest.mark.parametrize("ikm,salt,info,length,prk,okm", RFC5869, ids=["tc1", "tc2", "tc3"])
def test_hkdf_matches_rfc5869(ikm, salt, info, length, prk, okm):
    ikm_b, salt_b, info_b = bytes.fromhex(ikm), bytes.fromhex(salt), bytes.fromhex(info)
    assert hkdf_extract(salt_b, ikm_b).hex() == prk
    assert hkdf_expand(bytes.fromhex(prk), info_b, length).hex() == okm
    assert hkdf_sha256(ikm_b, salt=salt_b, info=info_b, length=length).hex() == okm


def test_hkdf_rejects_bad_length():
    with pytest.raises(ConfigError, match=r"1\.\.8160"):
        hkdf_expand(b"\x00" * 32, b"", 8161)


def test_direction_keys_differ_per_direction_and_session():
    secret = new_link_secret()
    s1, s2 = new_session_id(), new_session_id()
    k1 = derive_direction_keys(secret, s1)
    k2 = derive_direction_keys(secret, s2)
    assert len(k1.leader_to_follower) == 32
    assert k1.leader_to_follower != k1.follower_to_leader
    assert k1.leader_to_follower != k2.leader_to_follower
    assert k1.sending("leader") == k1.receiving("follower")
    assert k1.sending("follower") == k1.receiving("leader")
    assert derive_direction_keys(secret, s1) == k1
    # the key material never appears in repr
    assert k1.leader_to_follower.hex() not in repr(k1)
    assert "secret" in repr(k1)


def test_direction_key_uses_documented_hkdf_labels():
    secret, sid = new_link_secret(), new_session_id()
    keys = derive_direction_keys(secret, sid)
    assert keys.leader_to_follower == hkdf_sha256(
        secret, salt=sid, info=b"encbilat v1 leader->follower"
    )
    assert keys.follower_to_leader == hkdf_sha256(
        secret, salt=sid, info=b"encbilat v1 follower->leader"
    )


@pytest.mark.parametrize(
    "secret,sid,match",
    [
        (b"short", bytes(16), "exactly 32 bytes, got 5"),
        (bytes(32), bytes(15), "session id must be 16 bytes"),
        ("x" * 32, bytes(16), "exactly 32 bytes, got str"),
    ],
)
def test_derive_refuses_bad_inputs(secret, sid, match):
    with pytest.raises(ConfigError, match=match):
        derive_direction_keys(secret, sid)


def test_new_link_secret_is_random_32_bytes():
    a, b = new_link_secret(), new_link_secret()
    assert len(a) == 32 and a != b


def test_write_then_load_roundtrip(tmp_path):
    secret = new_link_secret()
    path = write_link_secret(tmp_path / "link.key", secret)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_link_secret(path) == secret


def test_load_accepts_hex_with_newline(tmp_path):
    secret = new_link_secret()
    path = tmp_path / "hex.key"
    path.write_text(secret.hex() + "\n")
    path.chmod(0o600)
    assert load_link_secret(path) == secret


def test_write_refuses_to_overwrite(tmp_path):
    path = write_link_secret(tmp_path / "k", new_link_secret())
    with pytest.raises(ConfigError, match="never overwritten"):
        write_link_secret(path, new_link_secret())


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o700 | 0o004])
def test_load_refuses_group_or_other_access(tmp_path, mode):
    path = write_link_secret(tmp_path / "k", new_link_secret())
    path.chmod(mode)
    with pytest.raises(ConfigError, match=r"expected 0600\. Fix: chmod 600"):
        load_link_secret(path)


@pytest.mark.parametrize("content", [b"", b"\x01" * 31, b"\x01" * 33, b"zz" * 32, b"\x00" * 500])
def test_load_refuses_wrong_length(tmp_path, content):
    path = tmp_path / "k"
    path.write_bytes(content)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match="expected exactly 32 raw bytes"):
        load_link_secret(path)


def test_load_refuses_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read link secret file"):
        load_link_secret(tmp_path / "nope")


def test_load_refuses_directory(tmp_path):
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(ConfigError, match=r"not a regular file|cannot read"):
        load_link_secret(d)


def test_load_refuses_symlink(tmp_path):
    real = write_link_secret(tmp_path / "real", new_link_secret())
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(ConfigError, match="cannot read link secret file"):
        load_link_secret(link)


def test_load_refuses_unreadable_file(tmp_path, monkeypatch):
    # Permission bits cannot stop root (the test user here), so make open() fail as it
    # would for a non-root user without read permission.
    path = write_link_secret(tmp_path / "k", new_link_secret())

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("encbilat.link.secret.os.open", denied)
    with pytest.raises(ConfigError, match=r"cannot read link secret file .*Permission denied"):
        load_link_secret(path)


def test_load_reports_actual_size(tmp_path):
    path = tmp_path / "k"
    path.write_bytes(b"\x00" * 500)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match="holds 500 bytes"):
        load_link_secret(path)
