"""Install hints that work for how carp-bench was installed, and commands that check the
extras they need before their work starts (``carp_bench.extras``)."""

from __future__ import annotations

import importlib.metadata
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from carp_bench import extras
from carp_bench.extras import (EXTRA_MODULES, MissingExtraError, install_hint, install_source,
                               missing_modules, require_extras)

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- the extras table
def _requirement_name(requirement: str) -> str:
    return re.match(r"[A-Za-z0-9_.\-]+", requirement).group().lower().replace("_", "-")


@pytest.mark.needs("all")
def test_the_modules_of_each_extra_are_those_its_requirements_install():
    """Each extra of pyproject.toml, requirement by requirement, against the top-level
    modules the installed distributions provide (every extra is installed here)."""
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert set(declared) == set(EXTRA_MODULES) | {"all"}
    provides: dict[str, set[str]] = {}
    for module, dists in importlib.metadata.packages_distributions().items():
        for dist in dists:
            provides.setdefault(dist.lower().replace("_", "-"), set()).add(module)
    for extra, requirements in declared.items():
        if extra == "all":
            assert requirements == [f"carp-bench[{','.join(EXTRA_MODULES)}]"]
            continue
        names = [_requirement_name(r) for r in requirements]
        assert len(names) == len(EXTRA_MODULES[extra]), extra
        for name, module in zip(names, EXTRA_MODULES[extra]):
            if name in provides:  # (an extra not installed here cannot be checked)
                assert module in provides[name], (extra, name, module)
    assert sum(_requirement_name(r) in provides for reqs in declared.values()
               for r in reqs) > 10


@pytest.mark.needs("viz", "human")
def test_missing_modules_and_require_extras(monkeypatch):
    require_extras("viz", "human", for_what="this test")  # installed: no error
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as an import of it would fail
    monkeypatch.setitem(sys.modules, "pandas", None)
    assert missing_modules("viz", "human") == ["matplotlib", "pandas"]
    with pytest.raises(MissingExtraError) as err:
        require_extras("human", for_what="carp-bench study analyze")
    assert str(err.value) == (
        "carp-bench study analyze needs pandas, matplotlib (the 'human' extra), which are not "
        f"installed: {install_hint('human')}")
    assert isinstance(err.value, ImportError)
    with pytest.raises(ValueError, match=r"extra='gui' is unknown; allowed: \['bench', "):
        require_extras("gui", for_what="x")
    with pytest.raises(ValueError, match="extras=\\(\\) is invalid"):
        install_hint()


# ---------------------------------------------------------------------- the install forms
def _fake_install(tmp_path: Path, monkeypatch, direct_url: dict | None) -> None:
    """A ``carp_bench-9.9.dist-info`` first on ``sys.path``: the metadata pip writes,
    with ``direct_url.json`` (PEP 610) when ``direct_url`` is given."""
    site = tmp_path / "site"
    info = site / "carp_bench-9.9.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: carp-bench\nVersion: 9.9\n")
    (info / "INSTALLER").write_text("pip\n")  # (pip writes it; a build's egg-info has none)
    if direct_url is not None:
        (info / "direct_url.json").write_text(json.dumps(direct_url))
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    assert importlib.metadata.version("carp-bench") == "9.9"


@pytest.mark.parametrize("direct_url,kind,hint", [
    ({"url": "file:///home/ada/carp%20bench", "dir_info": {"editable": True}}, "editable",
     'pip install -e "/home/ada/carp bench[viz]"'),
    ({"url": "file:///srv/clones/carp-bench", "dir_info": {}}, "path",
     'pip install "/srv/clones/carp-bench[viz]"'),
    ({"url": "file:///tmp/dist/carp_bench-0.1.0-py3-none-any.whl",
      "archive_info": {"hash": "sha256=00"}}, "path",
     'pip install "/tmp/dist/carp_bench-0.1.0-py3-none-any.whl[viz]"'),
    ({"url": "https://github.com/carp-bench/carp-bench.git",
      "vcs_info": {"vcs": "git", "commit_id": "0" * 40}}, "url",
     'pip install "carp-bench[viz] @ git+https://github.com/carp-bench/carp-bench.git"'),
    (None, "index", 'pip install "carp-bench[viz]"'),
], ids=["editable-clone", "clone", "wheel-file", "git-url", "index"])
def test_the_hint_names_the_form_that_works_for_the_install(tmp_path, monkeypatch, direct_url,
                                                             kind, hint):
    _fake_install(tmp_path, monkeypatch, direct_url)
    monkeypatch.setattr(extras, "_checkout_root", lambda: None)  # imported from site-packages
    # a build's egg-info (no INSTALLER) in front of it, as a checkout's after `pip install .`
    leftover = tmp_path / "checkout" / "carp_bench.egg-info"
    leftover.mkdir(parents=True)
    (leftover / "PKG-INFO").write_text("Metadata-Version: 2.1\nName: carp-bench\nVersion: 0.0\n")
    monkeypatch.syspath_prepend(str(leftover.parent))
    importlib.invalidate_caches()
    assert install_source()[0] == kind
    assert install_hint("viz") == hint
    assert install_hint("train", "leaderboard").endswith("[train,leaderboard]\"" if kind != "url"
                                                         else "[train,leaderboard] @ git+https:"
                                                              "//github.com/carp-bench/carp-bench.git\"")


def test_a_checkout_that_pip_has_not_installed_names_the_checkout(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "distributions", lambda **kwargs: iter(()))
    assert install_source() == ("path", str(Path(extras.__file__).resolve().parents[1]))
    assert install_hint("human") == f'pip install "{REPO}[human]"'


@pytest.mark.parametrize("direct_url", [
    {"url": "file:///srv/another-clone", "dir_info": {"editable": True}},
    {"url": "file:///srv/another-clone", "dir_info": {}},
    None,
], ids=["another-editable-clone", "another-clone", "index"])
def test_running_a_checkout_that_is_not_the_installed_one_names_the_checkout(
        tmp_path, monkeypatch, direct_url):
    """The code that runs is this checkout's (the tests import it from here), while pip
    installed carp-bench from elsewhere: the hint installs what runs, not the other one."""
    _fake_install(tmp_path, monkeypatch, direct_url)
    assert install_source() == ("path", str(REPO))
    assert install_hint("viz") == f'pip install "{REPO}[viz]"'


def test_running_the_checkout_that_pip_installed_editable_keeps_it_editable(tmp_path, monkeypatch):
    _fake_install(tmp_path, monkeypatch, {"url": REPO.as_uri(), "dir_info": {"editable": True}})
    assert install_hint("viz") == f'pip install -e "{REPO}[viz]"'


def test_every_install_hint_in_the_package_and_the_docs_comes_from_the_helper():
    """No hard-coded ``pip install 'carp-bench[...]'`` in the package's messages (it fails
    for a clone), and the docs a user of a clone reads give the clone's form first."""
    hard_coded = re.compile(r"""pip install ['"]?carp-bench\[""")
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "carp_bench").rglob("*.py")
                 if hard_coded.search(p.read_text()) and p.name != "extras.py"]
    assert offenders == []
    for doc in ("SUBMITTING.md", "carp_bench/human/README.md"):
        text = (REPO / doc).read_text()
        assert not re.search(r"^pip install ['\"]carp-bench\[", text, re.M), doc
        assert re.search(r"""pip install ['"]?\.\[""", text), doc


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
def test_python_m_carp_bench_extras_lists_every_extra():
    out = subprocess.run([sys.executable, "-m", "carp_bench.extras"], capture_output=True,
                         text=True, check=True, cwd=REPO).stdout
    for extra in (*EXTRA_MODULES, "all"):
        missing = missing_modules(extra)
        state = "installed" if not missing else f"missing {', '.join(missing)}"
        assert re.search(rf"^  {extra} +{re.escape(state)} +{re.escape(install_hint(extra))}$",
                         out, re.M), out


# ---------------------------------------------------------------------- commands check first
#: Run ``carp-bench ARGV`` with the modules of argv[1] unimportable, as on an install
#: without them: ``sys.modules[name] = None`` makes ``import name`` fail and
#: ``importlib.util.find_spec(name)`` say it is not there.
_SHIM = ("import json, sys\n"
         "blocked, argv = json.loads(sys.argv[1]), json.loads(sys.argv[2])\n"
         "for name in blocked:\n"
         "    sys.modules[name] = None\n"
         "from carp_bench.cli import main\n"
         "sys.exit(main(argv))\n")


def _cases(out: Path) -> list:
    """``(argv, blocked modules, extras the hint names, what must not exist afterwards)``."""
    return [
        (["penetration", "--policy", "osl", "--rates", "0.5", "--episodes", "1", "--out",
          str(out)], ["matplotlib"], ("viz",), out),
        (["drive", "--policy", "osl", "--headless", "--input", "scripted", "--speedup", "inf",
          "--trial-s", "1", "--warmup-s", "1", "--out", str(out / "d.npz")], ["pygame"],
         ("human",), out),
        (["study", "analyze", str(out), "--out", str(out / "a")], ["statsmodels"], ("human",),
         out / "a"),
        (["train", "pcp", "--updates", "1", "--run-dir", str(out)], ["torch"], ("train",), out),
        (["train-shared", "--timesteps", "64", "--out", str(out)], ["stable_baselines3"],
         ("train",), out),
        (["reproduce", "table1", "--from-scratch", "--budget", "tiny", "--out", str(out)],
         ["torch"], ("train",), out),
        (["plot", "dti-latents", "--out", str(out / "p.png")], ["matplotlib"], ("viz",), out),
        (["osl-sweep", "--speeds", "7,8", "--episodes", "1", "--json", str(out / "c.json"),
          "--plot", str(out / "c.png")], ["matplotlib"], ("viz",), out),
        (["export-sb3", str(out / "m.zip"), str(out), "--name", "x", "--authors", "a",
          "--contact", "a@b.c"], ["onnx"], ("train", "leaderboard"), out),
        (["leaderboard", "--leaderboard-dir", str(out)], ["matplotlib"], ("viz",), out),
        (["submit", "--builtin", "osl", "--leaderboard-dir", str(out)], ["matplotlib"],
         ("viz",), out),
        (["evaluate", "osl", "--backend", "sumo", "--episodes", "1", "--json",
          str(out / "e.json")], ["libsumo"], ("sumo",), out),
        (["penetration", "--policy", "osl", "--rates", "0.5", "--episodes", "1", "--executor",
          "ray", "--out", str(out)], ["ray"], ("ray",), out),
    ]


@pytest.mark.slow  # a fresh interpreter per command: integration tests (whole suite, CI)
@pytest.mark.parametrize("case", range(13), ids=lambda i: _cases(Path("x"))[i][0][0]
                         + "-" + _cases(Path("x"))[i][1][0])
def test_a_command_checks_its_extras_before_it_starts(tmp_path, case):
    argv, blocked, needed, untouched = _cases(tmp_path / "out")[case]
    done = subprocess.run([sys.executable, "-c", _SHIM, json.dumps(blocked), json.dumps(argv)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr, done.stderr
    assert blocked[0] in done.stderr and install_hint(*needed) in done.stderr, done.stderr
    assert done.stdout == ""  # nothing ran: no table, no "wrote"
    assert not untouched.exists()


@pytest.mark.needs("human", modules=("pygame",))
def test_require_extras_can_ask_for_some_modules_of_an_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "statsmodels", None)
    require_extras("human", for_what="a drive", modules=("pygame",))  # statsmodels not needed
    with pytest.raises(MissingExtraError, match=r"^an analysis needs statsmodels \(the 'human'"):
        require_extras("human", for_what="an analysis", modules=("statsmodels", "pandas"))
    with pytest.raises(ValueError, match=r"modules=\['torch'\] are not modules of the extras"):
        require_extras("human", for_what="x", modules=("torch",))


def test_a_bare_folder_of_a_modules_name_is_not_that_module_installed(tmp_path, monkeypatch):
    """A folder named like a module, on the import path (a checkout's ``build/`` in the
    working directory, beside a missing ``build`` package) is a namespace package to
    Python, not the distribution: the module stays missing until it has a file."""
    import importlib

    monkeypatch.setitem(EXTRA_MODULES, "probe", ("carp_probe_module",))
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "carp_probe_module").mkdir()
    importlib.invalidate_caches()
    assert missing_modules("probe") == ["carp_probe_module"]
    (tmp_path / "carp_probe_module" / "__init__.py").write_text("")
    importlib.invalidate_caches()
    assert missing_modules("probe") == []
