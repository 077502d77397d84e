"""The optional extras (``pyproject.toml``'s ``[project.optional-dependencies]``), which
modules each provides, and install hints that work for how carp-bench was installed.

A hint names the form pip accepts for this install: ``pip install "PATH[extra]"`` when
carp-bench was installed from a folder, a clone or a wheel file (``pip install -e
"PATH[extra]"`` when that install is editable, so that it stays editable),
``pip install "carp-bench[extra] @ git+URL"`` from a VCS URL, and
``pip install "carp-bench[extra]"`` from a package index. pip records the first three in
the distribution's ``direct_url.json`` (PEP 610); an install from an index has none.
Running a checkout's code (from its folder, or on ``PYTHONPATH``) that is not what pip
installed, or that pip has not installed at all, the hint names the checkout.

    >>> require_extras("viz", for_what="the penetration plot")   # doctest: +SKIP
    Traceback (most recent call last):
    ...
    carp_bench.extras.MissingExtraError: the penetration plot needs matplotlib (the 'viz'
    extra), which is not installed: pip install "/home/me/carp-bench[viz]"

``python -m carp_bench.extras`` prints every extra, whether it is installed, and its hint.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
from pathlib import Path
from urllib.parse import unquote, urlparse
from urllib.request import url2pathname

__all__ = ["DISTRIBUTION", "EXTRA_MODULES", "BACKEND_EXTRAS", "MissingExtraError",
           "install_hint", "install_source", "missing_modules", "require_extras",
           "require_backend"]

#: The distribution name on an index (what ``importlib.metadata`` looks up).
DISTRIBUTION = "carp-bench"

#: Extra -> the top-level modules its requirements provide (in ``pyproject.toml``'s
#: order); an extra counts as installed when every one of them can be found. The
#: ``all`` extra is every other one. tests/test_extras.py holds this table to pyproject.
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "sumo": ("libsumo", "sumo", "sumolib", "traci"),
    "train": ("torch", "stable_baselines3", "sb3_contrib", "supersuit", "safetensors",
              "tensorboard"),
    "viz": ("matplotlib",),
    "leaderboard": ("onnx", "onnxruntime", "safetensors", "onnxscript", "matplotlib"),
    "ray": ("ray",),
    "dev": ("pytest", "pytest_timeout", "xdist", "build", "flit_core"),
    "human": ("pygame", "statsmodels", "pandas", "matplotlib"),
    "fast": ("numba",),
    "bench": ("highway_env",),
    "highway": ("highway_env",),
    "docs": ("sphinx", "furo", "myst_parser", "sphinx_copybutton", "selenium"),
}

#: Simulation backend -> the extra it needs (backends not named need none).
BACKEND_EXTRAS: dict[str, str] = {"sumo": "sumo", "traci": "sumo", "highway": "highway",
                                  "numba": "fast"}


class MissingExtraError(ImportError):
    """An optional extra that some work needs is not installed; the message ends with
    the install hint (:func:`install_hint`). The CLI prints it and exits with status 2."""


def _installed_distribution():
    """The installed distribution of carp-bench, or None: the first of the name on
    ``sys.path`` that an installer wrote (its ``INSTALLER`` file, which pip writes). A
    build's ``carp_bench.egg-info`` left in a checkout (``pip install .`` writes one
    there) has none, and comes first on ``sys.path`` when the checkout is the working
    folder: it would hide the installed one behind it."""
    for dist in importlib.metadata.distributions(name=DISTRIBUTION):
        if dist.read_text("INSTALLER"):
            return dist
    return None


def _direct_url() -> dict | None:
    """The installed distribution's ``direct_url.json`` (PEP 610), or None: installed
    from an index, or not installed."""
    dist = _installed_distribution()
    text = dist.read_text("direct_url.json") if dist is not None else None
    if not text:
        return None
    try:
        data = json.loads(text)
    except ValueError:
        return None
    return data if isinstance(data, dict) and isinstance(data.get("url"), str) else None


def _checkout_root() -> Path | None:
    """The folder with ``pyproject.toml`` above the imported package (running from a
    checkout that pip has not installed), or None."""
    root = Path(__file__).resolve().parent.parent
    return root if (root / "pyproject.toml").is_file() else None


def install_source() -> tuple[str, str]:
    """What carp-bench was installed from: ``("path", PATH)`` (a folder, a clone or a
    wheel file), ``("editable", PATH)`` (``pip install -e PATH``), ``("url", REQ)`` (a
    VCS or archive URL, as pip takes it after ``@``, e.g. ``git+https://...``), or
    ``("index", "carp-bench")``. Running from a checkout (the imported package lies in a
    folder with ``pyproject.toml``) that is not the installed distribution's source, or
    that pip has not installed: ``("path", the checkout)``, the code that runs."""
    kind, source = _recorded_source()
    root = _checkout_root()
    if root is not None and not (kind in ("path", "editable") and Path(source).resolve() == root):
        return "path", str(root)
    return kind, source


def _recorded_source() -> tuple[str, str]:
    """What the installed distribution's metadata says it was installed from (the forms of
    :func:`install_source`), ``("index", "carp-bench")`` when it says nothing."""
    direct = _direct_url()
    if direct is not None:
        url = direct["url"]
        vcs = direct.get("vcs_info")
        if isinstance(vcs, dict) and vcs.get("vcs"):
            return "url", f"{vcs['vcs']}+{url}"
        parsed = urlparse(url)
        if parsed.scheme == "file":
            editable = bool((direct.get("dir_info") or {}).get("editable"))
            return "editable" if editable else "path", url2pathname(unquote(parsed.path))
        return "url", url
    return "index", DISTRIBUTION


def install_hint(*extras: str) -> str:
    """The ``pip install`` command that adds ``extras`` to this install, e.g.
    ``pip install "/home/me/carp-bench[viz]"`` from a clone or
    ``pip install "carp-bench[viz]"`` from an index. ``ValueError`` for an unknown extra."""
    if not extras:
        raise ValueError("extras=() is invalid; allowed: one or more of "
                         f"{sorted(EXTRA_MODULES) + ['all']}")
    for extra in extras:
        _modules(extra)
    spec = ",".join(dict.fromkeys(extras))
    kind, source = install_source()
    if kind in ("path", "editable"):  # -e keeps an editable install editable
        return f'pip install {"-e " if kind == "editable" else ""}"{source}[{spec}]"'
    if kind == "url":
        return f'pip install "{DISTRIBUTION}[{spec}] @ {source}"'
    return f'pip install "{DISTRIBUTION}[{spec}]"'


def _modules(extra: str) -> tuple[str, ...]:
    if extra == "all":
        return tuple(dict.fromkeys(m for mods in EXTRA_MODULES.values() for m in mods))
    if extra not in EXTRA_MODULES:
        raise ValueError(f"extra={extra!r} is unknown; allowed: "
                         f"{sorted(EXTRA_MODULES) + ['all']}")
    return EXTRA_MODULES[extra]


def missing_modules(*extras: str) -> list[str]:
    """The modules of ``extras`` that cannot be found here (without importing them)."""
    missing = []
    for extra in extras:
        for name in _modules(extra):
            if name not in missing and not _findable(name):
                missing.append(name)
    return missing


def _findable(name: str) -> bool:
    # a module or package with a file; a bare folder of that name on sys.path (a
    # namespace package: a checkout's build/, say, in the working directory) is not one
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):  # a broken package, or sys.modules[name] = None
        return False
    return spec is not None and spec.origin is not None


def require_extras(*extras: str, for_what: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise :class:`MissingExtraError` unless every module of ``extras`` is installed
    (with ``modules``: those of them, the ones the work needs).

    Call it before long work starts. ``for_what`` names the work in the message, e.g.
    ``"carp-bench penetration's plot"``; the message lists the missing modules, the
    extras and the :func:`install_hint` for this install.
    """
    missing = missing_modules(*extras)
    if modules is not None:
        unknown = [m for m in modules if m not in {n for e in extras for n in _modules(e)}]
        if unknown:
            raise ValueError(f"modules={unknown!r} are not modules of the extras {extras}")
        missing = [m for m in missing if m in modules]
    if missing:
        names = ", ".join(repr(e) for e in extras)
        raise MissingExtraError(
            f"{for_what} needs {', '.join(missing)} (the {names} extra"
            f"{'s' if len(extras) > 1 else ''}), which {'is' if len(missing) == 1 else 'are'} "
            f"not installed: {install_hint(*extras)}")


def require_backend(backend: str, for_what: str | None = None) -> None:
    """:func:`require_extras` of the extra a simulation ``backend`` needs, if any."""
    extra = BACKEND_EXTRAS.get(backend)
    if extra is not None:
        require_extras(extra, for_what=for_what or f"backend={backend!r}")


def _main() -> int:
    kind, source = install_source()
    print(f"carp-bench installed from ({kind}): {source}")
    for extra in (*EXTRA_MODULES, "all"):
        missing = missing_modules(extra)
        state = "installed" if not missing else f"missing {', '.join(missing)}"
        print(f"  {extra:<12} {state:<40} {install_hint(extra)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
