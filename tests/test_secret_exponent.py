"""The secret exponent ``s`` is read only inside :class:`encbilat.crypto.keys.KeyPair`.

Every use of it (decryption, the unmasking ``c1^s``, the cross key's DH value, the key
update) goes through the key class's methods. Checked over the shipped code with
:mod:`ast` (an attribute ``._s``, or ``getattr(x, "_s")``), and by a plain grep.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import gmpy2

from encbilat.crypto import get_group
from encbilat.crypto.dynamic import update_key
from encbilat.crypto.keys import KeyPair

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ("encbilat", "server", "bench", "scripts")
KEY_MODULE = "encbilat/crypto/keys.py"


def _files() -> list[Path]:
    return [p for base in SHIPPED for p in sorted((ROOT / base).rglob("*.py"))]


def _secret_reads(tree: ast.AST, allowed_class: str | None) -> list[int]:
    """Line numbers of ``._s`` / ``getattr(.., "_s")`` outside ``allowed_class``."""
    bad: list[int] = []

    def visit(node: ast.AST, inside: bool) -> None:
        if isinstance(node, ast.ClassDef) and node.name == allowed_class:
            inside = True
        if not inside:
            if isinstance(node, ast.Attribute) and node.attr == "_s":
                bad.append(node.lineno)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                    and node.func.id in ("getattr", "setattr", "hasattr") \
                    and any(isinstance(a, ast.Constant) and a.value == "_s"
                            for a in node.args[1:2]):
                bad.append(node.lineno)
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(tree, False)
    return bad


def test_no_secret_exponent_outside_the_key_class() -> None:
    found = {}
    for path in _files():
        rel = path.relative_to(ROOT).as_posix()
        bad = _secret_reads(ast.parse(path.read_text()),
                            "KeyPair" if rel == KEY_MODULE else None)
        if bad:
            found[rel] = bad
    assert found == {}, f"the secret exponent is read outside KeyPair: {found}"


def test_grep_finds_dot_s_only_in_the_key_module() -> None:
    pat = re.compile(r"\._s\b")
    hits = sorted(p.relative_to(ROOT).as_posix() for p in _files() if pat.search(p.read_text()))
    assert hits == [KEY_MODULE]


def test_the_probe_catches_a_read() -> None:
    tree = ast.parse("class KeyPair:\n    def f(self): return self._s\n"
                     "def g(kp): return kp._s + getattr(kp, '_s') + 'x'.endswith('_s')\n")
    assert _secret_reads(tree, "KeyPair") == [3, 3]
    assert _secret_reads(tree, None) == [2, 3, 3]


def test_key_methods_agree_with_textbook_elgamal() -> None:
    grp = get_group("ffdhe2048")
    kp = KeyPair(grp, 123456789)
    p, g = grp.p, grp.g
    c1 = gmpy2.powmod(g, 987, p)
    assert kp.power(c1) == gmpy2.powmod(c1, 123456789, p)
    assert kp.powers([c1, g]) == [gmpy2.powmod(c1, 123456789, p), kp.public.h]
    assert kp.powers([]) == []
    m = 42
    c2 = m * gmpy2.powmod(kp.public.h, 987, p) % p
    assert kp.decrypt_element(c1, c2) == m
    new, _ = update_key(kp, 5)
    assert new.epoch == kp.epoch + 1
    assert new.public.h == gmpy2.powmod(g, 123456789 + 5, p)
