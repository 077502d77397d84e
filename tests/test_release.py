"""The release: ``python -m build`` gives an sdist and a wheel that carries the shipped
baselines and protocols, and the wheel, installed in a fresh virtual environment outside
the checkout, runs the README's first command."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest
from needs import skip_without

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
VERSION = PYPROJECT["project"]["version"]


def _clean_env() -> dict:
    """This environment without the checkout on the import path, so that only what the
    fresh venv installed is imported."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _run(argv, cwd: Path, timeout: float = 300, check: bool = True):
    done = subprocess.run([str(a) for a in argv], cwd=cwd, env=_clean_env(), capture_output=True,
                          text=True, timeout=timeout)
    if check and done.returncode != 0:
        raise AssertionError(f"{argv} exited {done.returncode}:\n{done.stdout}\n{done.stderr}")
    return done


def _shipped_files() -> set[str]:
    """The shipped baselines (weights, configs, READMEs) and protocols in the checkout:
    what the wheel must carry."""
    out = set()
    for folder in ("carp_bench/_baselines", "carp_bench/leaderboard/protocols"):
        out |= {p.relative_to(REPO).as_posix() for p in (REPO / folder).rglob("*")
                if p.is_file() and p.suffix not in (".py", ".pyc")
                and "__pycache__" not in p.parts}
    return out


def _has_build_requirements() -> bool:
    """Whether this environment satisfies pyproject's ``[build-system] requires``."""
    import importlib.metadata

    from packaging.requirements import Requirement

    for text in PYPROJECT["build-system"]["requires"]:
        requirement = Requirement(text)
        try:
            installed = importlib.metadata.version(requirement.name)
        except importlib.metadata.PackageNotFoundError:
            return False
        if installed not in requirement.specifier:
            return False
    return True


def test_version_is_single_sourced_from_pyproject(capsys):
    import importlib.metadata

    import carp_bench
    from carp_bench.cli import main

    assert re.fullmatch(r"\d+\.\d+\.\d+", VERSION)
    assert carp_bench.__version__ == importlib.metadata.version("carp-bench")
    assert '__version__ = "' not in (REPO / "carp_bench" / "__init__.py").read_text()
    with pytest.raises(SystemExit):
        main(["--version"])
    assert capsys.readouterr().out == f"carp-bench {carp_bench.__version__}\n"


@pytest.mark.slow
def test_the_wheel_installs_in_a_fresh_venv_and_runs_the_readme_command(tmp_path):
    skip_without("dev", modules=("build",))  # python -m build
    # build from a copy of the sources, so that no egg-info or build/ lands in the checkout
    # (an egg-info on sys.path would stand in for the installed distribution's metadata)
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "carp_bench", src / "carp_bench",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp_path / "dist"
    # the build requirements from this environment where it has them (offline), else in
    # build's isolated environment (from the registry or pip's cache)
    isolation = ["--no-isolation"] if _has_build_requirements() else []
    _run([sys.executable, "-m", "build", *isolation, "--outdir", dist, src], tmp_path,
         timeout=600)
    wheel = dist / f"carp_bench-{VERSION}-py3-none-any.whl"
    assert wheel.is_file() and (dist / f"carp_bench-{VERSION}.tar.gz").is_file(), \
        sorted(os.listdir(dist))

    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = _shipped_files()
    assert any(n.endswith(".safetensors") for n in shipped)
    assert any(n.startswith("carp_bench/leaderboard/protocols/") for n in shipped)
    assert shipped <= names, sorted(shipped - names)
    metadata = Parser().parsestr(zipfile.ZipFile(wheel).read(
        f"carp_bench-{VERSION}.dist-info/METADATA").decode())
    assert metadata["Version"] == VERSION
    core = [r for r in metadata.get_all("Requires-Dist") if "extra ==" not in r]
    from packaging.requirements import Requirement

    def parsed(requirements):
        return {Requirement(r).name: Requirement(r).specifier for r in requirements}

    assert parsed(core) == parsed(PYPROJECT["project"]["dependencies"])
    assert "numba" in parsed(core)

    # a plain venv (no system site-packages) outside the checkout: the wheel without
    # dependencies, then the core dependencies it declares, from the registry or pip's cache.
    # This environment's pip installs into it (``pip --python``), so the venv is made
    # without a pip of its own (ensurepip's install of one took a third of this test's
    # set-up; the venv's packages are the same, pip aside).
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path)
    python = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", python, "install", "--quiet"]
    _run([*pip, "--no-deps", wheel], tmp_path)
    _run([*pip, *core], tmp_path, timeout=600)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    where = _run([python, "-c", "import carp_bench; print(carp_bench.__file__); "
                  "print(carp_bench.__version__)"], cwd).stdout.split()
    assert Path(where[0]).is_relative_to(venv) and where[1] == VERSION

    # the README's first command, its scoring part
    done = _run([venv / "bin" / "carp-bench", "evaluate", "osl", "--scenario", "carp/Ring-v0",
                 "--hold-steps", "50", "--episodes", "2", "--seed", "0", "--no-progress"], cwd)
    assert "carp/Ring-v0  backend=numba  seed=0" in done.stdout, done.stdout
    row = re.search(r"^osl +50 +2 +(\d+\.\d+) ", done.stdout, re.M)
    assert row and 0 < float(row.group(1)) < 20, done.stdout
    # a shipped baseline's weights, from the wheel's package data
    done = _run([venv / "bin" / "carp-bench", "evaluate", "pcp", "--hold-steps", "50",
                 "--episodes", "1", "--no-progress"], cwd)
    assert re.search(r"^pcp +50 +1 +\d+\.\d+ ", done.stdout, re.M), done.stdout

    # no matplotlib here: the penetration sweep stops before it starts, with the hint for
    # an install from this wheel file
    out = cwd / "pen"
    done = _run([venv / "bin" / "carp-bench", "penetration", "--policy", "osl", "--rates", "0.5",
                 "--episodes", "1", "--out", out], cwd, check=False)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert f'pip install "{wheel}[viz]"' in done.stderr, done.stderr
    assert not out.exists()
