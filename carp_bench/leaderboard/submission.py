"""Submissions: a directory with ``manifest.json`` and the policy.

``manifest.json``::

    {
      "name": "my-advisor",              # [A-Za-z0-9][A-Za-z0-9_.-]{0,63}, the result's file name
      "authors": ["Ada Lovelace"],       # a list of 1-20 names (or one string), <= 100 chars each
      "contact": "ada@example.org",      # an e-mail address or an http(s) URL, <= 200 chars
      "scenario": "carp/Ring-v0",
      "hold_steps": [50, 70, 100],       # hold lengths the policy is scored at
      "kind": "onnx",                    # onnx | safetensors | entry_point | builtin | trained
      "policy": {"file": "policy.onnx"}, # or per hold length: {"50": {...}, "70": {...}}
      "observe_traits": false,           # optional: append the true traits (oracle)
      "observe_history": false,          # optional: append the last hold's per-step states
                                         # (scored only on a protocol that allows it)
      "description": "...", "url": "..." # optional: <= 500 chars; an http(s) URL
    }

Every text field is one line without control, bidi-override or other invisible format
characters (Unicode category Cf, e.g. zero-width spaces); no other
top-level field is allowed. The full contract for a submitter (observation layout and
units, output, limits, torch -> ONNX and safetensors examples) is ``SUBMITTING.md``.

Limits: the files of a submission are at most :data:`MAX_SUBMISSION_BYTES` (32 MiB) in
all and :data:`MAX_SUBMISSION_FILES` (200) files; ``manifest.json`` at most 64 KiB.

At load time every ONNX, safetensors and built-in policy is probed with a batch of valid
observations (drawn from the scenario's observation space): an output that is not a
float speed per observation, shape ``(B,)`` or ``(B, 1)``, is refused before any episode
runs. (Entry points are checked at every call by the runner instead: probing one would
run its code, and spend its state, outside the scorer.)

Names: a name already on the board for a different submission, and the name of a
built-in policy for anything but that built-in, are refused by ``carp-bench submit``
(:func:`check_board_entry`; ``--replace`` overrides the first, nothing the second).

Kinds and their ``policy`` entries:

* ``onnx`` - ``{"file": "x.onnx"}``, run with onnxruntime on CPU (one thread): one input
  float32 ``(batch, obs_dim)`` (a float64 input is refused), first output the advised
  speed [m/s], float32 or float64, ``(batch,)`` or ``(batch, 1)``.
* ``safetensors`` - ``{"file": "x.safetensors", "activation": "tanh", "output":
  "argmax"}``: the MLP layout of :mod:`carp_bench.mlp` (the shipped baselines' format),
  with an output that advises a speed (``speed_mps`` or ``argmax``).
* ``entry_point`` - ``{"entry_point": "module:callable", "path": ".", "options": {}}``:
  ``path`` (relative to the submission) goes on ``sys.path``; ``callable(scenario=...,
  hold_steps=..., **options)`` returns an :class:`~carp_bench.policies.Advisor`. It runs
  arbitrary code, so it is loaded only with ``trust_code=True`` (``--trust-code``).
* ``builtin`` - ``{"name": "osl", "options": {}}``: a policy registered in the package
  (``carp_bench.policies.register_policy``), e.g. the shipped baselines.
* ``trained`` - ``{"path": "d50"}`` (default ``d<δ>``): a learned baseline as training
  writes it (``policy.safetensors`` + ``config.json``; a residual's base PCP and DTI
  models inside the submission, given relative to the folder in its config), e.g. a
  folder of ``carp-bench reproduce table1 --from-scratch``.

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
import unicodedata
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carp_bench.policies import Advisor, make_policy as make_builtin_policy
from carp_bench.scenarios import Scenario

__all__ = ["Submission", "SubmissionError", "load_submission", "KINDS", "REQUIRED_FIELDS",
           "OPTIONAL_FIELDS", "write_manifest", "submission_hash", "PICKLE_MESSAGE",
           "MAX_SUBMISSION_BYTES", "MAX_SUBMISSION_FILES", "MAX_MANIFEST_BYTES",
           "OUTPUT_CONTRACT", "check_board_entry", "reserved_names", "shorten",
           "check_manifest_fields"]

KINDS = ("onnx", "safetensors", "entry_point", "builtin", "trained")
REQUIRED_FIELDS = ("name", "authors", "contact", "scenario", "hold_steps", "kind", "policy")
OPTIONAL_FIELDS = ("observe_traits", "observe_history", "description", "url")
#: Total size of a submission's files [bytes]; an advisor MLP needs a few kB.
MAX_SUBMISSION_BYTES = 32 * 1024 * 1024
#: Number of files in a submission directory.
MAX_SUBMISSION_FILES = 200
#: Size of ``manifest.json`` [bytes].
MAX_MANIFEST_BYTES = 64 * 1024
#: Longest text of each field [characters].
_MAX_CHARS = {"name": 64, "author": 100, "contact": 200, "description": 500, "url": 200,
              "scenario": 100, "file": 200, "entry_point": 200, "path": 200, "builtin": 64}
_MAX_AUTHORS = 20
#: What every policy must answer, quoted in the refusals.
OUTPUT_CONTRACT = ("advisor output: the advised speed in m/s, one float per observation, "
                   "shape (B,) or (B, 1), float32 or float64, for an input of float32 "
                   "observations (B, obs_dim); see SUBMITTING.md")
_PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".joblib", ".ckpt", ".dill", ".cloudpickle")
_PICKLE_KINDS = ("pickle", "pkl", "torch", "sb3", "stable-baselines3", "joblib")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
PICKLE_MESSAGE = (
    "is a pickle (or contains one). Loading a pickle runs whatever code it names, so the "
    "leaderboard never loads one. Export the policy to a safe format instead: "
    "`carp-bench export-sb3 MODEL.zip OUT_DIR --name NAME --authors \"A. Author\" "
    "--contact you@example.org` (optional: --format safetensors, --scenario carp/Ring-v0, "
    "--hold-steps 50 70 100, --algo PPO|A2C|DQN|TRPO) turns a Stable-Baselines3 model into "
    "a submission directory; any other network can be written as ONNX (input float32 "
    "(batch, obs_dim), output the advised speed in m/s) or as the safetensors MLP; "
    "SUBMITTING.md shows both.")


class SubmissionError(ValueError):
    """A submission that cannot be scored; the message says why and how to fix it."""


def shorten(value, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters with the full length said, so that a
    submitter's 10,000-character field is never echoed back whole."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


#: Characters refused in any text field: C0/C1 controls (newlines, tabs, escapes), line
#: and paragraph separators, and the bidi overrides and isolates that can reorder text.
_BAD_CHARS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069"
                        "\ufeff]")
_URL = re.compile(r"https?://[^\s/?#]+[^\s]*", re.IGNORECASE)


def _format_character(value: str) -> str | None:
    """The first format character (Unicode category Cf: zero-width space, joiners, word
    joiner, direction marks, the byte-order mark, ...) of ``value``, or None. They are
    invisible, so a text holding one can look exactly like another."""
    return next((ch for ch in value if unicodedata.category(ch) == "Cf"), None)


def _check_no_format_character(value: str, field: str) -> None:
    ch = _format_character(value)
    if ch is not None:
        raise SubmissionError(
            f"{field}={shorten(value, 60)} holds the invisible format character "
            f"U+{ord(ch):04X} ({unicodedata.name(ch, 'unnamed')}); allowed: text without "
            "format characters (Unicode category Cf: zero-width spaces and joiners, "
            "direction marks, byte-order marks)")
_EMAIL = re.compile(r"[^@\s]+@[^@\s]+\.[^@\s]+")


def _text(value, field: str, limit_key: str | None = None, what: str = "a string") -> str:
    """A one-line text field, validated: a string, within its length bound, no control
    characters. The error names ``field`` and the allowed values."""
    limit = _MAX_CHARS[limit_key or field]
    if not isinstance(value, str):
        raise SubmissionError(f"{field} is a {type(value).__name__} ({shorten(value, 40)}); "
                              f"allowed: {what} of at most {limit} characters")
    if not value.strip():
        raise SubmissionError(f"{field} is empty; allowed: {what} of at most {limit} characters")
    if len(value) > limit:
        raise SubmissionError(f"{field} has {len(value)} characters ({shorten(value, 40)}); "
                              f"allowed: {what} of at most {limit} characters")
    bad = _BAD_CHARS.search(value)
    if bad:
        raise SubmissionError(f"{field}={shorten(value, 60)} holds the control character "
                              f"U+{ord(bad.group()):04X}; allowed: {what} on one line, without "
                              "control or bidi-override characters")
    _check_no_format_character(value, field)
    return value


def _url(value, field: str) -> str:
    _text(value, field, "url", "an http(s) URL")
    if not _URL.fullmatch(value):
        raise SubmissionError(f"{field}={shorten(value, 60)} is not an http(s) URL; allowed "
                              "schemes: http, https (e.g. https://example.org/my-advisor)")
    return value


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


def submission_hash(root: str | Path, skip: tuple[str, ...] = ()) -> str:
    """sha256 over the sorted (relative path, sha256 of bytes) of every file (but those
    named in ``skip``)."""
    root = Path(root)
    h = hashlib.sha256()
    for p in _files(root):
        if p.name in skip:
            continue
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

    @property
    def observe_history(self) -> bool:
        """Whether the policy observes the ego's last hold of per-step states (SPEC
        section 10); only a protocol with ``observe_history`` scores it."""
        return bool(self.manifest.get("observe_history", False))

    def obs_dim(self, hold_steps: int) -> int:
        """Length of the observation the policy gets at ``hold_steps``."""
        from carp_bench.envs.observations import advisor_obs_dim

        return advisor_obs_dim(self.observe_traits, hold_steps if self.observe_history else 0)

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
        obs_dim = self.obs_dim(hold_steps)
        if kind == "onnx":
            policy: Advisor = OnnxAdvisor(self._file(spec), obs_dim)
        elif kind == "safetensors":
            policy = MlpAdvisor(self._file(spec), obs_dim, spec.get("activation"), spec.get("output"))
        elif kind == "entry_point":
            policy = self._entry_point(spec, scenario, hold_steps)
        elif kind == "trained":
            from carp_bench.baselines import load_trained

            folder = self.root / spec.get("path", f"d{int(hold_steps)}")
            try:
                policy = load_trained(folder, hold_steps, scenario, within=self.root)
            except ValueError as err:
                raise SubmissionError(f"trained policy: {err}") from None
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
        elif getattr(policy, "observe_traits", False) and not self.observe_traits:
            # the board marks a policy that observes the true traits privileged, by the
            # manifest's field: one that does so undeclared would rank as an advisor's
            raise SubmissionError(
                f"the {kind} policy of {self.name!r} observes the driver's true traits (its "
                "observe_traits is true) but the manifest does not declare it; allowed: "
                "\"observe_traits\": true in manifest.json (the board marks it privileged)")
        if self.observe_history and not getattr(policy, "observe_history", False):
            try:
                policy.observe_history = True
            except AttributeError:
                pass
        elif getattr(policy, "observe_history", False) and not self.observe_history:
            raise SubmissionError(
                f"the {kind} policy of {self.name!r} observes the history (its "
                "observe_history is true) but the manifest does not declare it; allowed: "
                "\"observe_history\": true in manifest.json (scored on a protocol that "
                "allows it, e.g. carp/Ring-v0/history-leaderboard)")
        return policy

    def _file(self, spec: dict) -> Path:
        if "file" not in spec:
            raise SubmissionError(f"manifest 'policy' of kind {self.kind!r} needs a 'file'")
        path = (self.root / spec["file"]).resolve()
        if self.root.resolve() not in path.parents:
            raise SubmissionError(f"policy file {shorten(spec['file'], 80)} lies outside the "
                                  "submission; allowed: a path inside the submission directory")
        if not path.is_file():
            raise SubmissionError(f"policy file {shorten(spec['file'], 80)} does not exist in "
                                  f"{self.root}")
        return path

    def _entry_point(self, spec: dict, scenario: Scenario, hold_steps: int) -> Advisor:
        target = spec.get("entry_point", "")
        if not self.trust_code:
            raise SubmissionError(
                f"submission {self.name!r} is a Python entry point ({shorten(target, 80)}): "
                "scoring it runs "
                "its code with your permissions. Read the code, then pass --trust-code "
                "(trust_code=True) to score it; or export the policy to ONNX/safetensors.")
        if not re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*", target):
            raise SubmissionError(f"entry_point={shorten(target, 80)} is invalid; allowed: "
                                  "'module:callable'")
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


def check_manifest_fields(m: dict, root: Path) -> None:
    """Validate every submitter-controlled field of the manifest ``m`` of the submission
    at ``root`` (types, lengths, characters, URL schemes), as :func:`load_submission`
    does, without reading a file; each error (:class:`SubmissionError`) names the field
    and the allowed values."""
    missing = [k for k in REQUIRED_FIELDS if k not in m]
    if missing:
        raise SubmissionError(f"{root / 'manifest.json'} lacks the field(s) {missing}; "
                              f"required: {list(REQUIRED_FIELDS)}")
    unknown = sorted(k for k in m if k not in REQUIRED_FIELDS + OPTIONAL_FIELDS)
    if unknown:
        raise SubmissionError(f"manifest has the unknown field(s) "
                              f"{shorten(unknown, 120)}; allowed: "
                              f"{list(REQUIRED_FIELDS + OPTIONAL_FIELDS)}")
    for key in ("name", "kind"):  # before their patterns, so the error names the character
        if isinstance(m[key], str):
            _check_no_format_character(m[key], key)
    if not isinstance(m["name"], str) or not _NAME.fullmatch(m["name"]):
        raise SubmissionError(f"name={shorten(m['name'], 60)} is invalid; allowed: letters, "
                              "digits, '_', '.', '-' (1-64 characters, starting with a letter "
                              "or digit)")
    authors = m["authors"]
    if isinstance(authors, str):
        m["authors"] = authors = [authors]
    if not isinstance(authors, list) or not authors or len(authors) > _MAX_AUTHORS:
        raise SubmissionError(f"authors={shorten(authors, 60)} is invalid; allowed: a list of "
                              f"1-{_MAX_AUTHORS} names (or one name as a string)")
    for i, a in enumerate(authors):
        _text(a, f"authors[{i}]", "author", "a name")
    contact = _text(m["contact"], "contact", what="an e-mail address or http(s) URL")
    if not (_EMAIL.fullmatch(contact) or _URL.fullmatch(contact)):
        raise SubmissionError(f"contact={shorten(contact, 60)} is invalid; allowed: an e-mail "
                              "address (you@example.org) or an http(s) URL")
    _text(m["scenario"], "scenario", what="a scenario id such as 'carp/Ring-v0'")
    if "description" in m:
        _text(m["description"], "description", what="one line of text")
    if "url" in m:
        _url(m["url"], "url")
    for flag in ("observe_traits", "observe_history"):
        if flag in m and not isinstance(m[flag], bool):
            raise SubmissionError(f"{flag}={shorten(m[flag], 40)} is invalid; "
                                  "allowed: true or false")
    holds = m["hold_steps"]
    if (not isinstance(holds, list) or not holds or len(holds) > 100
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in holds)):
        raise SubmissionError(f"hold_steps={shorten(holds, 60)} is invalid; allowed: a list of "
                              "ints, e.g. [50, 70, 100]")
    kind = m["kind"]
    if isinstance(kind, str) and kind.lower() in _PICKLE_KINDS:
        raise SubmissionError(f"kind={kind!r} {PICKLE_MESSAGE}")
    if kind not in KINDS:
        raise SubmissionError(f"kind={shorten(kind, 40)} is invalid; allowed: {list(KINDS)}")
    if not isinstance(m["policy"], dict) or not m["policy"]:
        raise SubmissionError("policy is invalid; allowed: an object such as {\"file\": "
                              "\"policy.onnx\"} (or one per hold length)")
    policy = m["policy"]
    for key in policy:
        _check_no_format_character(str(key), f"policy key {str(key)!r}")
    if all(str(k).isdigit() for k in policy):  # one entry per hold length
        missing = [h for h in holds if str(h) not in policy]
        if missing or not all(isinstance(v, dict) for v in policy.values()):
            raise SubmissionError(f"policy has entries for hold lengths "
                                  f"{shorten(sorted(policy), 60)}; allowed: one object per hold "
                                  f"length in hold_steps {holds}"
                                  + (f" (missing {missing})" if missing else ""))
        for h, spec in policy.items():
            _check_policy_spec(spec, kind, f"policy[{h!r}]")
    else:
        _check_policy_spec(policy, kind, "policy")


#: The keys a ``policy`` object of each kind may hold.
_SPEC_KEYS = {"onnx": ("file",), "safetensors": ("file", "activation", "output"),
              "entry_point": ("entry_point", "path", "options"), "builtin": ("name", "options"),
              "trained": ("path",)}


def _check_policy_spec(spec: dict, kind: str, field: str) -> None:
    from carp_bench.mlp import ACTIVATIONS, ADVICE_OUTPUTS

    _check_texts_within(spec, field)  # every key and string, options' included
    unknown = sorted(str(k) for k in spec if k not in _SPEC_KEYS[kind])
    if unknown:
        raise SubmissionError(f"{field} has the unknown key(s) {shorten(unknown, 100)}; "
                              f"allowed for kind {kind!r}: {list(_SPEC_KEYS[kind])}")
    if "file" in spec:
        _text(spec["file"], f"{field}.file", "file", "a path relative to the submission")
    for key, allowed in (("activation", ACTIVATIONS), ("output", ADVICE_OUTPUTS)):
        if key in spec and spec[key] not in allowed:
            raise SubmissionError(f"{field}.{key}={shorten(spec[key], 40)} is invalid; "
                                  f"allowed: {list(allowed)}")
    if "entry_point" in spec:
        _text(spec["entry_point"], f"{field}.entry_point", "entry_point", "'module:callable'")
    if "path" in spec:
        _text(spec["path"], f"{field}.path", "path", "a folder relative to the submission")
    if kind == "builtin":
        _text(spec.get("name"), f"{field}.name", "builtin", "a registered policy name")
    if "options" in spec:
        if not isinstance(spec["options"], dict):
            raise SubmissionError(f"{field}.options={shorten(spec['options'], 40)} is invalid; "
                                  "allowed: an object of keyword arguments")
        if len(json.dumps(spec["options"])) > 10_000:
            raise SubmissionError(f"{field}.options is longer than 10000 characters as JSON; "
                                  "allowed: a few keyword arguments (put data in a file)")


def _check_texts_within(value, field: str) -> None:
    """No format character in any key or string inside the JSON value ``value`` (walked
    without recursion, however deeply it nests)."""
    stack = [(value, field)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, str):
            _check_no_format_character(item, where)
        elif isinstance(item, dict):
            for key, inner in item.items():
                _check_no_format_character(str(key), f"{where} key {str(key)!r}")
                stack.append((inner, f"{where}.{key}"))
        elif isinstance(item, list):
            stack.extend((inner, f"{where}[{i}]") for i, inner in enumerate(item))


def _check_sizes(root: Path) -> list[Path]:
    """The submission's files, refused when there are too many or they are too big (the
    sizes are read from the file system, before a byte is loaded)."""
    files = []
    total = 0
    for p in root.rglob("*"):
        if p.is_symlink():
            raise SubmissionError(
                f"{p.relative_to(root)} in {root} is a symbolic link; allowed: plain files and "
                "folders only (a link can point outside the submission, and its hash would "
                "then cover files that are not part of it)")
        if "__pycache__" in p.parts or p.suffix == ".pyc" or not p.is_file():
            continue
        files.append(p)
        if len(files) > MAX_SUBMISSION_FILES:
            raise SubmissionError(f"{root} holds more than {MAX_SUBMISSION_FILES} files; allowed: "
                                  f"at most {MAX_SUBMISSION_FILES} (the manifest and the policy)")
        total += p.stat().st_size
        if total > MAX_SUBMISSION_BYTES:
            biggest = max(files, key=lambda f: f.stat().st_size)
            raise SubmissionError(
                f"the files of {root} exceed {MAX_SUBMISSION_BYTES // 2**20} MiB "
                f"(the largest: {biggest.relative_to(root)}, "
                f"{biggest.stat().st_size / 2**20:.1f} MiB); allowed: at most "
                f"{MAX_SUBMISSION_BYTES // 2**20} MiB in all (MAX_SUBMISSION_BYTES; an advisor "
                "MLP needs a few kB: store float32, drop optimiser state and unused heads)")
    return files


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
    if manifest_path.stat().st_size > MAX_MANIFEST_BYTES:
        raise SubmissionError(f"{manifest_path} has {manifest_path.stat().st_size} bytes; "
                              f"allowed: at most {MAX_MANIFEST_BYTES} (MAX_MANIFEST_BYTES)")
    _check_sizes(root)
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SubmissionError(f"{manifest_path} is not valid JSON: {shorten(str(err), 200)}") from None
    if not isinstance(manifest, dict):
        raise SubmissionError(f"{manifest_path} must hold a JSON object")
    check_manifest_fields(manifest, root)
    if manifest["kind"] != "entry_point":
        for p in _files(root):
            if _is_pickle(p):
                raise SubmissionError(f"{p.relative_to(root)} {PICKLE_MESSAGE}")
    digest = submission_hash(root)
    if manifest["kind"] == "builtin":
        digest = _builtin_hash(digest, manifest["policy"])
    sub = Submission(root=root, manifest=manifest, hash=digest, trust_code=bool(trust_code))
    from carp_bench.scenarios import get_scenario

    try:
        scenario = get_scenario(sub.scenario_id)
    except ValueError as err:
        raise SubmissionError(str(err)) from None
    unknown = [h for h in sub.hold_steps if h not in scenario.hold_steps_allowed]
    if unknown:  # (a protocol scores some of the allowed ones; none scores these)
        raise SubmissionError(f"hold_steps={list(sub.hold_steps)} is invalid: {unknown} is not a "
                              f"hold length of {scenario.id}; allowed: a list of "
                              f"{list(scenario.hold_steps_allowed)}")
    if sub.kind in ("onnx", "safetensors", "builtin", "trained"):
        # Open every policy file now, so a corrupt one is refused before any episode runs.
        if sub.kind == "builtin":
            _import_policy_modules()
        for h in sub.hold_steps:
            policy = sub.make_policy(scenario, h)
            probe_policy(policy, scenario,
                         sub.observe_traits or bool(getattr(policy, "observe_traits", False)),
                         f"{sub.kind} policy at hold length {h}",
                         history_steps=h if sub.observe_history else 0)
    return sub


#: Batch sizes of the load-time probe: one observation, and an odd batch that no fixed
#: batch dimension of an exported graph matches by chance.
PROBE_BATCHES = (1, 7)


def probe_observations(scenario: Scenario, observe_traits: bool, n: int,
                       seed: int = 0, history_steps: int = 0) -> np.ndarray:
    """``n`` valid advisor observations ``(n, obs_dim)`` float32, drawn from the scenario's
    observation space (every entry in [0, 1]; the first row all 0, the last all 1), with
    ``history_steps`` steps of history."""
    from carp_bench.envs.spaces import advisor_observation_space

    space = advisor_observation_space(observe_traits, history_steps)
    space.seed(seed)
    obs = np.stack([space.sample() for _ in range(n)]).astype(np.float32)
    obs[0] = 0.0
    if n > 1:
        obs[-1] = 1.0
    return obs


def probe_policy(policy: Advisor, scenario: Scenario, observe_traits: bool, what: str,
                 history_steps: int = 0) -> None:
    """Call ``policy.advise`` on batches of valid observations and refuse an answer that
    breaks the output contract (:data:`OUTPUT_CONTRACT`) before any episode runs.

    Refused: an exception, a non-numeric or non-float dtype (e.g. int64 argmax indices),
    a shape other than ``(B,)`` / ``(B, 1)`` (e.g. ``(B, 36)`` logits), and non-finite
    speeds from a policy that does not declare ``nan_means_no_advice``.
    """
    for n in PROBE_BATCHES:
        obs = probe_observations(scenario, observe_traits, n, history_steps=history_steps)
        try:
            policy.reset(n)
            out = policy.advise(obs)
        except SubmissionError:
            raise
        except Exception as err:
            raise SubmissionError(f"{what} raised {type(err).__name__} on {n} valid "
                                  f"observation(s) of shape {obs.shape}: "
                                  f"{shorten(str(err), 200)}; {OUTPUT_CONTRACT}") from None
        arr = np.asarray(out) if isinstance(out, (np.ndarray, list, tuple)) else None
        if arr is None or arr.dtype.kind not in "f":
            got = (type(out).__name__ if arr is None else f"dtype {arr.dtype}")
            raise SubmissionError(f"{what} returned {got} for observations {obs.shape}; "
                                  f"{OUTPUT_CONTRACT}")
        if arr.shape not in ((n,), (n, 1)):
            raise SubmissionError(f"{what} returned shape {arr.shape} for observations "
                                  f"{obs.shape}; allowed: ({n},) or ({n}, 1) ({OUTPUT_CONTRACT})")
        if not getattr(policy, "nan_means_no_advice", False) and not np.isfinite(arr).all():
            raise SubmissionError(f"{what} returned non-finite speeds for valid observations; "
                                  f"{OUTPUT_CONTRACT}")
    policy.reset(1)


def reserved_names() -> dict[str, str]:
    """The names only built-ins may take: the registered policies' names, casefolded, to
    the policy's name."""
    from carp_bench.policies import policy_names

    _import_policy_modules()
    return {n.casefold(): n for n in policy_names()}


def check_board_entry(sub: Submission, result_file: str | Path, *,
                      replace: bool = False) -> str | None:
    """Refuse a submission that would take a name it has no claim to.

    * The name of a registered policy (``osl``, ``pcp``, ..., compared without case) is
      reserved for that built-in: a submission of kind ``builtin`` whose policy is that
      registered policy (what ``carp-bench submit --builtin NAME`` writes).
    * A result file at ``result_file`` (or one whose name differs only in case) that
      holds a published result of a *different* submission (another hash or other
      authors) is not replaced unless ``replace`` (``--replace``).

    Returns a note to print when an entry is replaced, else None; raises
    :class:`SubmissionError` naming the parameter to pass.
    """
    reserved = reserved_names()
    owner = reserved.get(sub.name.casefold())
    if owner is not None:
        names = [v.get("name") for v in sub.manifest["policy"].values()] \
            if all(str(k).isdigit() for k in sub.manifest["policy"]) else \
            [sub.manifest["policy"].get("name")]
        if not (sub.kind == "builtin" and set(names) == {owner} and sub.name == owner):
            raise SubmissionError(
                f"name={sub.name!r} is reserved for the built-in policy {owner!r}; allowed: a "
                "name that no registered policy has (e.g. "
                f"'{sub.name.lower()}-yourteam'); the built-in itself is scored with "
                f"`carp-bench submit --builtin {owner}`")
    path = Path(result_file)
    candidates = [path] if path.exists() else []
    if path.parent.is_dir():
        candidates += [p for p in path.parent.glob("*.json")
                       if p.name.casefold() == path.name.casefold() and p != path]
    for existing in candidates:
        try:
            old = json.loads(existing.read_text())
            old_sub = old["submission"]
            published = bool(old["protocol"].get("published", False))
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue  # not a result: nothing is claimed
        if not published:
            continue  # a trial run claims no name
        same = (old_sub.get("hash") == sub.hash and old_sub.get("authors") == sub.manifest["authors"]
                and existing == path)
        if same:
            continue
        who = ", ".join(map(str, old_sub.get("authors", [])))[:80]
        if not replace:
            raise SubmissionError(
                f"{existing} already holds {old_sub.get('name')!r} by {who} (sha256 "
                f"{str(old_sub.get('hash'))[:12]}), a different submission from this one "
                f"(sha256 {sub.hash[:12]}, authors {', '.join(sub.manifest['authors'])[:80]}); "
                "choose another name, or pass --replace (replace=True) if you mean to replace "
                "that entry")
        return f"replacing {existing} ({old_sub.get('name')!r} by {who}, sha256 " \
               f"{str(old_sub.get('hash'))[:12]})"
    return None


def _import_policy_modules() -> None:
    """Register the built-in policies (the baselines), as the CLI does."""
    from carp_bench.baselines import load_builtin_policies

    load_builtin_policies()


def _shipped_dirs(name: str) -> list[str]:
    """The folders under ``carp_bench/_baselines/`` a learned baseline loads: its own, the
    PCP's for a residual policy, the DTI encoders' for PeRP."""
    try:
        from carp_bench.baselines import DTI_TRAITS, RESIDUAL_BASE, RESIDUAL_VARIANTS
    except ImportError:  # pragma: no cover - the baselines module is part of the package
        return [name]
    dirs = [name]
    if name in RESIDUAL_VARIANTS:
        dirs.append(RESIDUAL_BASE)
    if name == "perp":
        dirs += [f"dti-{t}" for t in DTI_TRAITS]
    return dirs


def _builtin_hash(files_hash: str, policy: dict) -> str:
    """A builtin's hash: its manifest, and the weights the package ships for it.

    When ``carp_bench/_baselines/<name>/`` exists (a learned baseline), the files of the
    folders it loads (:func:`_shipped_dirs`) are covered too, so retrained weights give a
    new hash, and weights of other baselines do not. Their ``README.md`` files are not:
    they describe the weights (``reproduce table1 --write-readmes`` rewrites them from
    scores) and do not change what the policy does.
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
                h.update(f"{d}:{submission_hash(shipped / d, skip=('README.md',))}".encode())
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
            from carp_bench.extras import install_hint

            raise SubmissionError("ONNX policies need onnxruntime: "
                                  f"{install_hint('leaderboard')}") from err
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
            raise SubmissionError(f"{path.name} takes input of shape {shorten(shape, 60)}; "
                                  f"allowed: (batch, {obs_dim})")
        if inputs[0].type != "tensor(float)":
            raise SubmissionError(f"{path.name} takes input of type {inputs[0].type}; allowed: "
                                  "tensor(float) (float32 observations; export the model in "
                                  "float32, e.g. model.float() before torch.onnx.export)")
        output = self.session.get_outputs()[0]
        if output.type not in ("tensor(float)", "tensor(double)"):
            raise SubmissionError(f"{path.name}'s first output is of type {output.type}; allowed: "
                                  f"tensor(float) or tensor(double) ({OUTPUT_CONTRACT}; an argmax "
                                  "index must be mapped to its speed inside the graph)")
        self.file = path.name
        self.sha256 = hashlib.sha256(path.read_bytes()).hexdigest()

    def advise(self, observations):
        obs = np.asarray(observations, dtype=np.float32)
        return np.asarray(self.session.run(None, {self.input_name: obs})[0], dtype=np.float64)

    def describe(self):
        return {"name": self.name, "file": self.file, "sha256": self.sha256}


class MlpAdvisor(Advisor):
    """The safetensors MLP of :mod:`carp_bench.mlp`, run with numpy."""

    name = "safetensors-mlp"

    def __init__(self, path: Path, obs_dim: int, activation: str | None = None,
                 output: str | None = None) -> None:
        from carp_bench.mlp import ADVICE_OUTPUTS, load_mlp

        try:
            self.mlp = load_mlp(path, activation, output)
        except ValueError as err:
            raise SubmissionError(str(err)) from None
        if self.mlp.output not in ADVICE_OUTPUTS:
            raise SubmissionError(f"{path.name} has output={self.mlp.output!r} (action indices, "
                                  f"e.g. a residual policy or the legacy pi.{{i}} layout); allowed: "
                                  f"{list(ADVICE_OUTPUTS)}, in the layout layers.{{i}}.weight / "
                                  "layers.{i}.bias (see carp_bench/mlp.py)")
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

