"""Tests that need an optional extra skip, saying which modules are missing and the
``pip install`` that adds them, where that extra is not installed: mark a test (or a
class, or a module's ``pytestmark``) ``@pytest.mark.needs("train")``, or, in a module
whose imports need the extra, call :func:`module_needs` above those imports; a test
that needs one on one path calls :func:`skip_without` there.
(``tests/conftest.py`` applies the mark.) The README's test command installs every
extra, and there nothing skips for this."""

from __future__ import annotations

import pytest

from carp_bench.extras import install_hint, missing_modules


def missing_reason(*extras: str, modules: tuple[str, ...] | None = None) -> str | None:
    """Why a test that needs ``extras`` (with ``modules``: only those of their modules)
    cannot run here; ``None`` where it can."""
    missing = [m for m in missing_modules(*extras) if modules is None or m in modules]
    if not missing:
        return None
    names = ", ".join(repr(e) for e in extras)
    return (f"needs {', '.join(missing)} (the {names} extra{'s' if len(extras) > 1 else ''})"
            f": {install_hint(*extras)}")


def skip_without(*extras: str, modules: tuple[str, ...] | None = None) -> None:
    """Skip the calling test, saying why, unless ``extras`` (or ``modules`` of them) are
    installed: for a test that needs them on one path only."""
    why = missing_reason(*extras, modules=modules)
    if why is not None:
        pytest.skip(why)


def module_needs(*extras: str) -> None:
    """Skip the calling test module, saying why, unless ``extras`` are installed."""
    why = missing_reason(*extras)
    if why is not None:
        pytest.skip(why, allow_module_level=True)
