"""Submissions: a directory with ``manifest.json`` and the policy.

``manifest.json``::

    {
      "name": "my-advisor",              # [A-Za-z0-9][A-Za-z0-9_.-]*, the result's file name
      "authors": ["Ada Lovelace"],       # a list of names (or one string)
      "contact": "ada@example.org",
      "scenario": "carp/Ring-v0",
      "hold_steps": [50, 70, 100],       # hold lengths the policy is scored at
      "kind": "onnx",                    # onnx | safetensors | entry_point | builtin
      "policy": {"file": "policy.onnx"}, # or per hold length: {"50": {...}, "70": {...}}
      "observe_traits": false,           # optional: append the true traits (oracle)
      "description": "...", "url": "..." # optional
    }

Kinds and their ``policy`` entries:

* ``onnx`` - ``{"file": "x.onnx"}``, run with onnxruntime on CPU (one thread): input
  float32 ``(batch, obs_dim)``, first output the advised speed [m/s] ``(batch,)`` or
  ``(batch, 1)``.
* ``safetensors`` - ``{"file": "x.safetensors", "activation": "tanh", "output":
  "argmax"}``: the MLP layout of :mod:`carp_bench.leaderboard.mlp`.
* ``entry_point`` - ``{"entry_point": "module:callable", "path": ".", "options": {}}``:
  ``path`` (relative to the submission) goes on ``sys.path``; ``callable(scenario=...,
  hold_steps=..., **options)`` returns an :class:`~carp_bench.policies.Advisor`. It runs
  arbitrary code, so it is loaded only with ``trust_code=True`` (``--trust-code``).
* ``builtin`` - ``{"name": "osl", "options": {}}``: a policy registered in the package
  (``carp_bench.policies.register_policy``), e.g. the shipped baselines.

Pickles (``.pkl``, ``.pt``, an SB3 ``.zip``, ...) are refused: unpickling runs whatever
code the file names, so scoring one would let a submission take over the machine. Export
to ONNX or safetensors instead (``carp-bench export-sb3``).

The submission hash (sha256 over every file's relative path and bytes, ``__pycache__``
excluded; for a ``builtin`` with shipped weights also over the folders it loads from
``carp_bench/_baselines/``) is
recorded with the result, so a result names exactly what was scored.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carp_bench.policies import Advisor, make_policy as make_builtin_policy
from carp_bench.scenarios import Scenario

__all__ = ["Submission", "SubmissionError", "load_submission", "KINDS", "REQUIRED_FIELDS",
           "write_manifest", "submission_hash", "PICKLE_MESSAGE"]

KINDS = ("onnx", "safetensors", "entry_point", "builtin")
REQUIRED_FIELDS = ("name", "authors", "contact", "scenario", "hold_steps", "kind", "policy")
_PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".joblib", ".ckpt", ".dill", ".cloudpickle")
_PICKLE_KINDS = ("pickle", "pkl", "torch", "sb3", "stable-baselines3", "joblib")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
PICKLE_MESSAGE = (
    "is a pickle (or contains one). Loading a pickle runs whatever code it names, so the "
    "leaderboard never loads one. Export the policy to a safe format instead: "
    "`carp-bench export-sb3 MODEL.zip OUT_DIR` turns a Stable-Baselines3 model into ONNX "
    "(or --format safetensors); any other network can be written as ONNX (input float32 "
    "(batch, obs_dim), output the advised speed in m/s) or as the safetensors MLP "
    "documented in carp_bench/leaderboard/mlp.py.")


class SubmissionError(ValueError):
    """A submission that cannot be scored; the message says why and how to fix it."""


def _is_pickle(path: Path) -> bool:
    """A pickle by its name, its first bytes (protocol 2-5 opcode) or, for a zip (SB3,
    torch.save), its members. ``.safetensors`` is exempt from the byte test: its 8-byte
    header length can start like a pickle, and it is never unpickled."""
    if path.suffix.lower() in _PICKLE_SUFFIXES:
        return True
    if path.suffix.lower() == ".safetensors":
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    if len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return True
    if zipfile.is_zipfile(path):  # SB3 models and torch.save archives
        try:
            with zipfile.ZipFile(path) as z:
                return any(n.endswith((".pkl", ".pth", "data")) or "/data.pkl" in n
                           for n in z.namelist())
        except zipfile.BadZipFile:
            return False
    return False


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                  and p.suffix != ".pyc")


def submission_hash(root: str | Path) -> str:
    """sha256 over the sorted (relative path, sha256 of bytes) of every file."""
    root = Path(root)
    h = hashlib.sha256()
    for p in _files(root):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).hexdigest().encode() + b"\n")
    return h.hexdigest()


@dataclass(frozen=True)
class Submission:
    """A validated submission directory (nothing of the policy is loaded yet)."""

    root: Path
    manifest: dict
    hash: str
    trust_code: bool = False

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def scenario_id(self) -> str:
        return self.manifest["scenario"]

    @property
    def hold_steps(self) -> tuple[int, ...]:
        return tuple(self.manifest["hold_steps"])

    @property
    def observe_traits(self) -> bool:
        return bool(self.manifest.get("observe_traits", False))

    def policy_spec(self, hold_steps: int) -> dict:
        spec = self.manifest["policy"]
        if all(str(k).isdigit() for k in spec):
            if str(hold_steps) not in spec:
                raise SubmissionError(f"manifest 'policy' has no entry for hold length {hold_steps}")
            return spec[str(hold_steps)]
        return spec

    def public_info(self) -> dict:
        """What a result records about the submission."""
        m = self.manifest
        info = {k: m[k] for k in ("name", "authors", "contact", "kind") if k in m}
        for k in ("description", "url"):
            if k in m:
                info[k] = m[k]
        info["hash"] = self.hash
        return info

    def make_policy(self, scenario: Scenario, hold_steps: int) -> Advisor:
        """The policy for one hold length, loaded from the submission's files."""
        spec = self.policy_spec(hold_steps)
        kind = self.kind
        obs_dim = 3 + (2 if self.observe_traits else 0)
        if kind == "onnx":
            policy: Advisor = OnnxAdvisor(self._file(spec), obs_dim)
        elif kind == "safetensors":
            policy = MlpAdvisor(self._file(spec), obs_dim, spec.get("activation"), spec.get("output"))
        elif kind == "entry_point":
            policy = self._entry_point(spec, scenario, hold_steps)
        else:
            try:
                policy = make_builtin_policy(spec["name"], scenario, hold_steps,
                                             **spec.get("options", {}))
            except ValueError as err:
                raise SubmissionError(f"builtin policy: {err}") from None
        if self.observe_traits and not getattr(policy, "observe_traits", False):
            try:
                policy.observe_traits = True
            except AttributeError:
                pass
        return policy

    def _file(self, spec: dict) -> Path:
        if "file" not in spec:
            raise SubmissionError(f"manifest 'policy' of kind {self.kind!r} needs a 'file'")
        path = (self.root / spec["file"]).resolve()
        if self.root.resolve() not in path.parents:
            raise SubmissionError(f"policy file {spec['file']!r} lies outside the submission")
        if not path.is_file():
            raise SubmissionError(f"policy file {spec['file']!r} does not exist in {self.root}")
        return path

    def _entry_point(self, spec: dict, scenario: Scenario, hold_steps: int) -> Advisor:
        target = spec.get("entry_point", "")
        if not self.trust_code:
            raise SubmissionError(
                f"submission {self.name!r} is a Python entry point ({target!r}): scoring it runs "
                "its code with your permissions. Read the code, then pass --trust-code "
                "(trust_code=True) to score it; or export the policy to ONNX/safetensors.")
        if not re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*", target):
            raise SubmissionError(f"entry_point={target!r} is invalid; allowed: 'module:callable'")
        code_dir = str((self.root / spec.get("path", ".")).resolve())
        if code_dir not in sys.path:
            sys.path.insert(0, code_dir)
        module_name, attr = target.split(":")
        try:
            obj = importlib.import_module(module_name)
            for part in attr.split("."):
                obj = getattr(obj, part)
            policy = obj(scenario=scenario, hold_steps=hold_steps, **spec.get("options", {}))
        except Exception as err:
            raise SubmissionError(f"entry point {target!r} failed to load: "
                                  f"{type(err).__name__}: {err}") from None
        if not callable(getattr(policy, "advise", None)):
            raise SubmissionError(f"entry point {target!r} returned {type(policy).__name__}, "
                                  "which has no advise(observations) method")
        return policy


def _check_manifest(m: dict, root: Path) -> None:
    missing = [k for k in REQUIRED_FIELDS if k not in m]
    if missing:
        raise SubmissionError(f"{root / 'manifest.json'} lacks the field(s) {missing}; "
                              f"required: {list(REQUIRED_FIELDS)}")
    if not isinstance(m["name"], str) or not _NAME.fullmatch(m["name"]):
        raise SubmissionError(f"name={m['name']!r} is invalid; allowed: letters, digits, '_', '.', "
                              "'-' (1-64 characters, starting with a letter or digit)")
    authors = m["authors"]
    if isinstance(authors, str):
        m["authors"] = authors = [authors]
    if not authors or not all(isinstance(a, str) and a.strip() for a in authors):
        raise SubmissionError("authors is invalid; allowed: a non-empty list of names")
    if not isinstance(m["contact"], str) or not m["contact"].strip():
        raise SubmissionError("contact is invalid; allowed: an e-mail address or URL")
    holds = m["hold_steps"]
    if (not isinstance(holds, list) or not holds
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in holds)):
        raise SubmissionError(f"hold_steps={holds!r} is invalid; allowed: a list of ints, e.g. "
                              "[50, 70, 100]")
    kind = m["kind"]
    if isinstance(kind, str) and kind.lower() in _PICKLE_KINDS:
        raise SubmissionError(f"kind={kind!r} {PICKLE_MESSAGE}")
    if kind not in KINDS:
        raise SubmissionError(f"kind={kind!r} is invalid; allowed: {list(KINDS)}")
    if not isinstance(m["policy"], dict) or not m["policy"]:
        raise SubmissionError("policy is invalid; allowed: an object such as {\"file\": "
                              "\"policy.onnx\"} (or one per hold length)")
    policy = m["policy"]
    if all(str(k).isdigit() for k in policy):  # one entry per hold length
        missing = [h for h in holds if str(h) not in policy]
        if missing or not all(isinstance(v, dict) for v in policy.values()):
            raise SubmissionError(f"policy has entries for hold lengths {sorted(policy)}; "
                                  f"allowed: one object per hold length in hold_steps {holds}"
                                  + (f" (missing {missing})" if missing else ""))


def load_submission(path: str | Path, trust_code: bool = False) -> Submission:
    """Validate the submission at ``path`` (a directory, or its manifest.json)."""
    root = Path(path)
    if root.is_file() and root.name == "manifest.json":
        root = root.parent
    if root.is_file():
        if _is_pickle(root):
            raise SubmissionError(f"{root} {PICKLE_MESSAGE}")
        raise SubmissionError(f"{root} is a file; allowed: a submission directory with "
                              "manifest.json (see carp_bench/leaderboard/submission.py)")
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise SubmissionError(f"{root} has no manifest.json")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SubmissionError(f"{manifest_path} is not valid JSON: {err}") from None
    if not isinstance(manifest, dict):
        raise SubmissionError(f"{manifest_path} must hold a JSON object")
    _check_manifest(manifest, root)
    if manifest["kind"] != "entry_point":
        for p in _files(root):
            if _is_pickle(p):
                raise SubmissionError(f"{p.relative_to(root)} {PICKLE_MESSAGE}")
    digest = submission_hash(root)
    if manifest["kind"] == "builtin":
        digest = _builtin_hash(digest, manifest["policy"])
    sub = Submission(root=root, manifest=manifest, hash=digest, trust_code=bool(trust_code))
    if sub.kind in ("onnx", "safetensors", "builtin"):
        # Open every policy file now, so a corrupt one is refused before any episode runs.
        from carp_bench.scenarios import get_scenario

        try:
            scenario = get_scenario(sub.scenario_id)
        except ValueError as err:
            raise SubmissionError(str(err)) from None
        if sub.kind == "builtin":
            _import_policy_modules()
        for h in sub.hold_steps:
            sub.make_policy(scenario, h)
    return sub


def _import_policy_modules() -> None:
    """Register the built-in policies (the baselines), as the CLI does."""
    from carp_bench.baselines import load_builtin_policies

    load_builtin_policies()


def _shipped_dirs(name: str) -> list[str]:
    """The folders under ``carp_bench/_baselines/`` a learned baseline loads: its own, the
    PCP's for a residual policy, the DTI encoders' for PeRP."""
    try:
        from carp_bench.baselines import DTI_TRAITS, RESIDUAL_VARIANTS
    except ImportError:  # pragma: no cover - the baselines module is part of the package
        return [name]
    dirs = [name]
    if name in RESIDUAL_VARIANTS:
        dirs.append("pcp")
    if name == "perp":
        dirs += [f"dti-{t}" for t in DTI_TRAITS]
    return dirs


def _builtin_hash(files_hash: str, policy: dict) -> str:
    """A builtin's hash: its manifest, and the weights the package ships for it.

    When ``carp_bench/_baselines/<name>/`` exists (a learned baseline), the files of the
    folders it loads (:func:`_shipped_dirs`) are covered too, so retrained weights give a
    new hash, and weights of other baselines do not.
    """
    names = [policy.get("name")] if "name" in policy else [v.get("name") for v in policy.values()]
    shipped = Path(__file__).resolve().parents[1] / "_baselines"
    h = hashlib.sha256(files_hash.encode())
    found = False
    for name in names:
        if not isinstance(name, str) or not (shipped / name).is_dir():
            continue
        for d in _shipped_dirs(name):
            if (shipped / d).is_dir():
                h.update(f"{d}:{submission_hash(shipped / d)}".encode())
                found = True
    return h.hexdigest() if found else files_hash


def write_manifest(root: str | Path, **fields) -> Path:
    """Write ``root/manifest.json`` (keys sorted, so it hashes the same every time)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    path = root / "manifest.json"
    path.write_text(json.dumps(fields, indent=2, sort_keys=True) + "\n")
    return path


# ---------------------------------------------------------------------- safe-format policies
class OnnxAdvisor(Advisor):
    """An ONNX graph ``obs (B, obs_dim) float32 -> advised speed (B,) [m/s]``."""

    name = "onnx"

    def __init__(self, path: Path, obs_dim: int) -> None:
        try:
            import onnxruntime as ort
        except ImportError as err:  # pragma: no cover - depends on the install
            raise SubmissionError("ONNX policies need onnxruntime: pip install "
                                  "'carp-bench[leaderboard]'") from err
        if _is_pickle(path):
            raise SubmissionError(f"{path.name} {PICKLE_MESSAGE}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1  # deterministic, and one core per worker
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as err:
            raise SubmissionError(f"{path.name} is not a valid ONNX model onnxruntime can run: "
                                  f"{str(err).splitlines()[0][:300]}") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise SubmissionError(f"{path.name} has {len(inputs)} inputs; allowed: 1 "
                                  "(observations, float32 (batch, obs_dim))")
        self.input_name = inputs[0].name
        shape = inputs[0].shape
        if len(shape) != 2 or (isinstance(shape[1], int) and shape[1] != obs_dim):
            raise SubmissionError(f"{path.name} takes input of shape {shape}; allowed: "
                                  f"(batch, {obs_dim})")
        self.file = path.name
        self.sha256 = hashlib.sha256(path.read_bytes()).hexdigest()

    def advise(self, observations):
        obs = np.asarray(observations, dtype=np.float32)
        return np.asarray(self.session.run(None, {self.input_name: obs})[0], dtype=np.float64)

    def describe(self):
        return {"name": self.name, "file": self.file, "sha256": self.sha256}


class MlpAdvisor(Advisor):
    """The safetensors MLP of :mod:`carp_bench.leaderboard.mlp`, run with numpy."""

    name = "safetensors-mlp"

    def __init__(self, path: Path, obs_dim: int, activation: str | None = None,
                 output: str | None = None) -> None:
        from carp_bench.leaderboard.mlp import load_safetensors

        try:
            self.mlp = load_safetensors(path, activation, output)
        except ValueError as err:
            raise SubmissionError(str(err)) from None
        if self.mlp.obs_dim != obs_dim:
            raise SubmissionError(f"{path.name}: layers.0.weight takes {self.mlp.obs_dim} inputs; "
                                  f"allowed: {obs_dim} (the observation size)")
        self.file = path.name
        self.sha256 = hashlib.sha256(path.read_bytes()).hexdigest()

    def advise(self, observations):
        return self.mlp(observations)

    def describe(self):
        return {"name": self.name, "file": self.file, "sha256": self.sha256,
                "activation": self.mlp.activation, "output": self.mlp.output,
                "layers": [list(w.shape) for w in self.mlp.weights]}

