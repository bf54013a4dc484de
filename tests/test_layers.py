"""Layers only point down, and no project import hides inside a function.

Order (DESIGN.md §1): errors/types → crypto → control → plant → link → node → trial →
server. The library's top-level tools (``encbilat.cli``, ``client``, ``sweep_cli``,
``bench_cli``, ``labproc``) sit between trial and server. Checked with :mod:`ast` over
every module of ``encbilat/`` and ``server/`` (both module- and function-level imports).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ORDER = ["errors", "types", "crypto", "control", "plant", "link", "node", "trial", "app",
         "server"]

# The only third-party modules imported inside functions: optional extras or heavy
# modules that a rarely used path needs (so ``import encbilat`` and the server start stay
# light). Standard-library modules are also allowed there.
OPTIONAL_HEAVY = {
    "pyarrow", "pandas", "polars", "dask", "distributed", "playwright",  # optional extras
    "matplotlib", "matplotlib.pyplot",  # plots (trial/plot.py, ident_cli.py)
    "scipy.optimize",  # the identification fit only
    "httpx",  # client.py: ``import encbilat`` stays free of web libraries
    "uvicorn",  # server/cli.py: only when serving
    "fastapi.staticfiles",  # server/app.py: only when the console is mounted
    "orjson",  # server/export.py: fast JSON exports (export's file)
    "websockets", "websockets.asyncio.server",  # the scene relay's upstream (scene*.py)
    "msgspec.msgpack",  # viser_proxy.py: only when decoding relayed frames
}

# Upward imports not yet moved down, pinned exactly: the test fails when one is added,
# and when one is fixed (delete its entry then). None are left (issue 12).
KNOWN_UPWARD: dict[str, set[str]] = {}

# Bottom-layer value types next to errors/types: the record row, the records and the
# safety states, which the node, the trial and the server all share.
BOTTOM = {"steprow", "safety_state", "record"}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "server":
        return "server"
    if parts[0] != "encbilat":
        return None
    if len(parts) == 1:
        return "errors"  # encbilat/__init__: the version and nothing else
    if parts[1] in BOTTOM:
        return "types"
    return parts[1] if parts[1] in ORDER else "app"


def _modules() -> list[tuple[str, str, ast.Module]]:
    out = []
    for base in ("encbilat", "server"):
        for path in sorted((ROOT / base).rglob("*.py")):
            rel = path.relative_to(ROOT)
            parts = list(rel.with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((rel.as_posix(), ".".join(parts), ast.parse(path.read_text())))
    return out


MODULES = _modules()


def _imports(tree: ast.Module) -> list[tuple[ast.stmt, list[str], bool]]:
    """(statement, imported module names, inside a function?) for every import."""
    in_func: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            in_func.update(id(s) for s in ast.walk(node) if isinstance(s, ast.Import |
                                                                      ast.ImportFrom))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.append((node, [a.name for a in node.names], id(node) in in_func))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node, [node.module], id(node) in in_func))
    return out


def test_the_check_sees_every_layer():
    seen = {_layer(m) for _, m, _ in MODULES}
    assert set(ORDER) - {"errors"} <= seen | {"types"}, seen
    assert "encbilat/types.py" in {f for f, _, _ in MODULES}


@pytest.mark.parametrize("path,module,tree", MODULES, ids=[m[0] for m in MODULES])
def test_no_module_imports_a_higher_layer(path: str, module: str, tree: ast.Module):
    own = ORDER.index(_layer(module) or "server")
    bad = [f"line {st.lineno}: {name} ({_layer(name)})"
           for st, names, _ in _imports(tree) for name in names
           if _layer(name) is not None and ORDER.index(_layer(name) or "") > own]
    known = KNOWN_UPWARD.get(path, set())
    up = {name for st, names, _ in _imports(tree) for name in names
          if _layer(name) is not None and ORDER.index(_layer(name) or "") > own}
    assert up == known, f"{path} ({_layer(module)}) imports up: {bad} (known: {known})"


@pytest.mark.parametrize("path,module,tree", MODULES, ids=[m[0] for m in MODULES])
def test_no_function_level_import_of_a_project_module(path: str, module: str,
                                                      tree: ast.Module):
    bad = [f"line {st.lineno}: {name}" for st, names, inside in _imports(tree) if inside
           for name in names if _layer(name) is not None
           and name not in KNOWN_UPWARD.get(path, set())]
    assert not bad, f"{path}: imports inside functions (hoist them; no circle needs it): {bad}"


def test_function_level_third_party_imports_are_the_listed_optional_heavy_ones():
    """Inside functions only the standard library and :data:`OPTIONAL_HEAVY`."""
    import sys

    bad = []
    for path, _, tree in MODULES:
        for st, names, inside in _imports(tree):
            for name in names:
                if not inside or _layer(name) is not None:
                    continue
                if name.split(".")[0] in sys.stdlib_module_names or name in OPTIONAL_HEAVY \
                        or name.split(".")[0] in OPTIONAL_HEAVY:
                    continue
                bad.append(f"{path}:{st.lineno}: {name}")
    assert not bad, f"imports inside functions that are not listed as optional/heavy: {bad}"
