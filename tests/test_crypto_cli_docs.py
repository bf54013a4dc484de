"""The bench dispatcher, the bench/crypto.py wrapper, doctests and light imports."""

from __future__ import annotations

import doctest
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from encbilat import bench_cli
from encbilat.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
KEYS = {"group", "exponent_bits", "step_online_ms_median", "step_online_ms_p99",
        "offline_ms_per_step", "reference_step_ms_median", "plain_step_us_median",
        "max_abs_error"}


def test_bench_crypto_json_via_cli(capsys) -> None:
    assert cli_main(["bench", "crypto", "--json", "--groups", "safe-128", "--steps", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["results"]
    assert KEYS <= set(row) and row["group"] == "safe-128" and row["exponent_bits"] == 127
    assert row["max_abs_error"] <= 1e-12 and row["reference_bit_exact"] is True
    assert row["step_online_ms_median"] > 0 and row["secure"] is False


def test_bench_wrapper_script() -> None:
    res = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "crypto.py"), "--json", "--groups", "safe-64",
         "--steps", "3"], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["results"][0]["group"] == "safe-64"


def test_bench_dispatcher_errors(capsys, monkeypatch) -> None:
    assert bench_cli.main(["nope"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err
    monkeypatch.setitem(bench_cli.BENCHES, "realtime", "encbilat.node.no_such_bench")
    assert bench_cli.main(["realtime", "--json"]) == 2
    assert "not available" in capsys.readouterr().err
    assert bench_cli.main([]) == 2


MODULES = ["encbilat.crypto", "encbilat.crypto.group", "encbilat.crypto.keys",
           "encbilat.crypto.encoding", "encbilat.crypto.ciphertext",
           "encbilat.crypto.reference", "encbilat.crypto.fastexp",
           "encbilat.crypto.encryptor", "encbilat.crypto.matrix", "encbilat.crypto.plant",
           "encbilat.crypto.overflow", "encbilat.crypto.dynamic"]


@pytest.mark.parametrize("name", MODULES)
def test_doctests_and_docstrings(name: str) -> None:
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.IGNORE_EXCEPTION_DETAIL)
    assert res.failed == 0
    assert mod.__doc__
    for pub in getattr(mod, "__all__", []):
        obj = getattr(mod, pub)
        if callable(obj) and not isinstance(obj, type(mod)):
            assert obj.__doc__, f"{name}.{pub} has no docstring"


def test_crypto_import_is_light() -> None:
    code = ("import sys, encbilat.crypto; "
            "print(sorted(m for m in ('fastapi','viser','sqlite_utils','scipy') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True, cwd=ROOT)
    assert res.stdout.strip() == "[]"
