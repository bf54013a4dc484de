"""The library never imports the web stack (STYLE.md: light import, DESIGN.md §1)."""

from __future__ import annotations

import json
import subprocess
import sys

WEB = ("fastapi", "starlette", "uvicorn", "viser", "sqlite_utils", "httpx", "pydantic",
       "websockets")
LIBRARY = ("encbilat", "encbilat.crypto", "encbilat.control", "encbilat.plant",
           "encbilat.link", "encbilat.node", "encbilat.node.loop", "encbilat.node.cli",
           "encbilat.trial", "encbilat.trial.cli", "encbilat.cli")


def _loaded_after(imports: tuple[str, ...]) -> set[str]:
    code = ("import importlib, json, sys\n"
            f"for m in {list(imports)!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    return set(json.loads(out.stdout))


def test_library_does_not_import_the_web_stack() -> None:
    loaded = _loaded_after(LIBRARY)
    leaked = sorted(m for m in WEB if m in loaded)
    assert leaked == [], f"library imports pulled in {leaked}"


def test_top_level_import_loads_only_the_package() -> None:
    loaded = _loaded_after(("encbilat",))
    assert "encbilat.crypto" not in loaded  # subpackages load on demand
    assert not any(m in loaded for m in WEB)


def test_server_does_import_the_web_stack() -> None:
    """Sanity check of the probe itself: the server package does load fastapi."""
    loaded = _loaded_after(("server.app",))
    assert "fastapi" in loaded
