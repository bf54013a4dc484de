"""Docstring coverage of the public library API, and every library doctest run.

Covers the subpackages encbilat.crypto, .control, .plant, .link and .trial: every
module has a docstring, every class and function named in an ``__all__`` has one, and
each module's doctests pass (none is skipped: ``+SKIP`` is not allowed).
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil
from types import ModuleType

import pytest

PACKAGES = ("encbilat.crypto", "encbilat.control", "encbilat.plant", "encbilat.link",
            "encbilat.trial", "encbilat.node")  # fmt: skip


def _module_names() -> list[str]:
    names: list[str] = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names.append(pkg_name)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg_name + ".")]
    return names


MODULES = _module_names()
PUBLIC_MODULES = [n for n in MODULES if not any(p.startswith("_") for p in n.split("."))]


def _is_documentable(obj: object) -> bool:
    return inspect.isclass(obj) or inspect.isfunction(obj) or inspect.isbuiltin(obj)


def test_module_discovery_is_not_empty():
    # a broken walk would make every other test here vacuous
    for expected in ("encbilat.crypto.plant", "encbilat.control.encrypted",
                     "encbilat.plant.arm", "encbilat.link.packet", "encbilat.trial.runner",
                     "encbilat.trial.rotation"):  # fmt: skip
        assert expected in MODULES
    assert len(PUBLIC_MODULES) >= 40


@pytest.mark.parametrize("name", PUBLIC_MODULES)
def test_public_module_has_docstring(name):
    mod = importlib.import_module(name)
    doc = (mod.__doc__ or "").strip()
    assert doc, f"module {name} has no docstring"
    assert len(doc.splitlines()[0]) > 10, f"module {name}: first docstring line is too short"


def _all_names(mod: ModuleType) -> list[str]:
    names = getattr(mod, "__all__", None)
    return list(names) if names is not None else []


@pytest.mark.parametrize("name", PUBLIC_MODULES)
def test_everything_in_all_exists_and_is_documented(name):
    mod = importlib.import_module(name)
    missing_doc = []
    for attr in _all_names(mod):
        assert hasattr(mod, attr), f"{name}.__all__ names {attr!r}, which does not exist"
        obj = getattr(mod, attr)
        if isinstance(obj, ModuleType):
            assert (obj.__doc__ or "").strip(), f"{name}.{attr} (module) has no docstring"
        elif _is_documentable(obj) and not (inspect.getdoc(obj) or "").strip():
            missing_doc.append(attr)
    assert not missing_doc, f"{name}: no docstring on {missing_doc}"


def test_packages_export_a_public_api():
    for pkg_name in PACKAGES:
        names = _all_names(importlib.import_module(pkg_name))
        assert names, f"{pkg_name} has no __all__"
        assert len(names) == len(set(names)), f"{pkg_name}.__all__ has duplicates"


def _public_members(cls: type) -> list[tuple[str, object]]:
    out = []
    for key, value in vars(cls).items():
        if key.startswith("_"):
            continue
        if isinstance(value, property):
            out.append((key, value.fget))
        elif isinstance(value, staticmethod | classmethod):
            out.append((key, value.__func__))
        elif inspect.isfunction(value):
            out.append((key, value))
    return out


@pytest.mark.parametrize("name", PUBLIC_MODULES)
def test_public_methods_are_documented(name):
    mod = importlib.import_module(name)
    missing = []
    for attr in _all_names(mod):
        obj = getattr(mod, attr)
        if inspect.isclass(obj) and obj.__module__ == name:
            missing += [f"{attr}.{k}" for k, f in _public_members(obj)
                        if not (getattr(f, "__doc__", None) or "").strip()]  # fmt: skip
    assert not missing, f"{name}: no docstring on {missing}"


@pytest.mark.parametrize("name", MODULES)
def test_doctests_pass(name):
    mod = importlib.import_module(name)
    try:
        source = inspect.getsource(mod)
    except (OSError, TypeError):
        source = ""
    assert "+SKIP" not in source, f"{name}: doctests must run, not be skipped"
    finder = doctest.DocTestFinder(exclude_empty=True)
    tests = finder.find(mod, name)
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for t in tests:
        runner.run(t, out=report.append)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{name}: doctest failures\n" + "".join(report)
    n_examples = sum(len(t.examples) for t in tests)
    if ">>> " in (mod.__doc__ or ""):
        assert n_examples > 0 and result.attempted == n_examples, (
            f"{name}: its docstring shows examples but none ran"
        )
