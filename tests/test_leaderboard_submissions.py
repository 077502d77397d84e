"""Submissions as a new user makes them: every kind, every refusal, every policy failure."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from carp_bench.leaderboard.scorer import score
from carp_bench.leaderboard.submission import (PICKLE_MESSAGE, SubmissionError, load_submission,
                                               write_manifest)
from test_leaderboard_support import (entry_point_submission, first_observation, manifest_fields,
                                      safetensors_submission, tiny_protocol,
                                      tiny_scenario)


@pytest.fixture(scope="module")
def protocol():
    return tiny_protocol(episodes=6, batch_size=3)


def _statuses(result):
    return [r["status"] for r in result["episodes"]]


# ---------------------------------------------------------------------- safe formats
def test_safetensors_mlp_scores(tmp_path, protocol):
    result = score(safetensors_submission(tmp_path / "sub"), protocol, executor="serial")
    assert result["complete"] and _statuses(result) == ["ok"] * 6
    assert result["results"]["50"]["policy"]["name"] == "safetensors-mlp"
    # The CF aggregates, recomputed by hand from the episode records: the IQM drops the
    # floor(n/4) lowest and highest values. The protocol's six episodes are six distinct
    # (reaction, offset) strata, so a bootstrap that resamples within strata has nothing to
    # resample: its CI must collapse onto the IQM (a pooled bootstrap would not).
    cf = np.sort([r["cf"] for r in result["episodes"]])
    strata = {(r["traits"]["reaction_time_s"], r["traits"]["offset_mps"])
              for r in result["episodes"]}
    assert len(strata) == len(cf) == 6
    agg = result["results"]["50"]["aggregates"]["cf"]
    hand_iqm = float(np.mean(cf[1:-1]))
    assert agg["iqm"] == pytest.approx(hand_iqm, abs=1e-12)
    assert agg["mean"] == pytest.approx(cf.mean(), abs=1e-12)
    assert agg["iqm_ci"] == pytest.approx([hand_iqm, hand_iqm], abs=1e-12)


def test_stratified_ci_by_hand():
    """The CI of the board's aggregates against a hand-written stratified percentile
    bootstrap (SPEC section 8: PCG64(seed), strata in sorted label order, resampled with
    replacement within each, the IQM of each resample, 2.5 / 97.5 % percentiles), on records
    with two episodes per stratum, where the interval is not degenerate."""
    from carp_bench.scoring.stats import aggregate

    rng = np.random.default_rng(3)
    traits = [(2.0, -7.5), (2.0, 7.5), (4.0, 0.0), (6.0, -2.5), (6.0, 5.0)]
    records = [{"status": "ok", "traits": {"reaction_time_s": r, "offset_mps": o},
                "cf": float(rng.normal(5, 1)), "mu": float(rng.normal(7, 1)),
                "sigma": float(rng.uniform(0.1, 2)), "system_mean_speed_mps": 6.0,
                "system_speed_spread_mps": 1.0, "advice_mean_abs_change_mps": 0.0,
                "advice_jumps": 0, "collided": False, "sigma_floored": False}
               for (r, o) in traits for _ in range(2)]
    reps, seed = 500, 7
    out = aggregate(records, reps=reps, seed=seed)
    labels = [f"{r['traits']['reaction_time_s']:g}/{r['traits']['offset_mps']:g}" for r in records]
    for i, key in enumerate(("cf", "mu", "sigma")):
        x = np.array([r[key] for r in records])
        gen = np.random.Generator(np.random.PCG64(seed + i))
        columns = []
        for label in sorted(set(labels)):
            members = x[np.array(labels) == label]
            columns.append(members[gen.integers(0, len(members), size=(reps, len(members)))])
        resampled = np.sort(np.concatenate(columns, axis=1), axis=1)
        cut = resampled.shape[1] // 4
        iqms = resampled[:, cut:resampled.shape[1] - cut].mean(axis=1)
        lo, hi = np.quantile(iqms, [0.025, 0.975])
        xs = np.sort(x)
        assert out[key]["iqm"] == pytest.approx(xs[2:-2].mean(), abs=1e-12), key
        assert out[key]["iqm_ci"] == pytest.approx([lo, hi], abs=1e-12), key
        assert lo < out[key]["iqm"] < hi, key


@pytest.mark.needs("train", "leaderboard")
def test_onnx_from_trained_sb3_model_matches_sb3_and_scores(tmp_path, protocol):
    """Train a tiny PPO, save it, export it (as a user would), check and score it."""
    from stable_baselines3 import PPO

    from carp_bench.envs.gym_env import RingAdvisorEnv
    from carp_bench.leaderboard.export import export_sb3

    env = RingAdvisorEnv(scenario=tiny_scenario(), hold_steps=50)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16, 16]})
    model.learn(32)
    model.save(tmp_path / "ppo.zip")
    out = export_sb3(tmp_path / "ppo.zip", tmp_path / "sub", name="ppo-tiny", authors=["T"],
                     contact="t@example.org", scenario=tiny_scenario().id, hold_steps=[50])
    sub = load_submission(out)
    assert sub.kind == "onnx"
    policy = sub.make_policy(tiny_scenario(), 50)
    obs = np.random.default_rng(1).random((64, 3)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(policy.advise(obs), np.linspace(0, 35, 36)[actions])
    result = score(sub, protocol, executor="serial")
    assert result["complete"]
    # The same model exported as safetensors on the command line advises the same speeds.
    from carp_bench.cli import main

    st = tmp_path / "sub-st"
    assert main(["export-sb3", str(tmp_path / "ppo.zip"), str(st), "--format", "safetensors",
                 "--name", "ppo-st", "--authors", "T", "--contact", "t@example.org",
                 "--scenario", tiny_scenario().id, "--hold-steps", "50"]) == 0
    np.testing.assert_array_equal(
        load_submission(st).make_policy(tiny_scenario(), 50).advise(obs), policy.advise(obs))


@pytest.mark.needs("leaderboard")
def test_onnx_and_safetensors_of_one_mlp_score_the_same(tmp_path, protocol):
    from carp_bench.mlp import mlp_to_onnx, save_mlp
    from test_leaderboard_support import random_mlp

    mlp = random_mlp(3, output="argmax")
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    save_mlp(mlp, a / "p.safetensors")
    mlp_to_onnx(mlp, b / "p.onnx")
    write_manifest(a, **manifest_fields("a", "safetensors", {"file": "p.safetensors"}))
    write_manifest(b, **manifest_fields("b", "onnx", {"file": "p.onnx"}))
    ra, rb = (score(x, protocol, executor="serial") for x in (a, b))
    assert [r["cf"] for r in ra["episodes"]] == [r["cf"] for r in rb["episodes"]]


# ---------------------------------------------------------------------- entry points
def test_entry_point_needs_trust_code(tmp_path, protocol):
    root = entry_point_submission(tmp_path / "ep", "ep", "ep_const_a",
                                  "return np.full(len(obs), 8.0)")
    with pytest.raises(SubmissionError, match="--trust-code"):
        score(root, protocol, executor="serial")
    result = score(root, protocol, executor="serial", trust_code=True)
    assert result["complete"]


def test_entry_point_without_trust_code_via_cli(tmp_path, capsys):
    from carp_bench.cli import main

    root = entry_point_submission(tmp_path / "ep", "ep", "ep_const_cli",
                                  "return np.full(len(obs), 8.0)")
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["scenario"] = "carp/Ring-v0"
    (root / "manifest.json").write_text(json.dumps(manifest))
    assert main(["submit", str(root), "--episodes", "1", "--out", str(tmp_path / "r.json")]) == 2
    assert "--trust-code" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


# ---------------------------------------------------------------------- refusals
def test_pickle_is_refused_with_why_and_what_instead(tmp_path):
    root = tmp_path / "pkl"
    root.mkdir()
    (root / "policy.pkl").write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    write_manifest(root, **manifest_fields("pkl", "onnx", {"file": "policy.pkl"}))
    with pytest.raises(SubmissionError) as err:
        load_submission(root)
    assert "runs whatever code" in str(err.value) and "export-sb3" in str(err.value)
    # A pickle without a telling suffix is recognised by its bytes; kind "pickle" too.
    (root / "policy.pkl").rename(root / "policy.onnx")
    write_manifest(root, **manifest_fields("pkl", "onnx", {"file": "policy.onnx"}))
    with pytest.raises(SubmissionError, match="pickle"):
        load_submission(root)
    write_manifest(root, **manifest_fields("pkl", "pickle", {"file": "policy.onnx"}))
    with pytest.raises(SubmissionError, match="pickle"):
        load_submission(root)
    assert "ONNX" in PICKLE_MESSAGE and "safetensors" in PICKLE_MESSAGE


def test_sb3_zip_is_refused(tmp_path):
    import zipfile

    root = tmp_path / "zip"
    root.mkdir()
    with zipfile.ZipFile(root / "model.zip", "w") as z:  # the layout of an SB3 save
        z.writestr("data", "{}")
        z.writestr("policy.pth", b"\x80\x02")
    write_manifest(root, **manifest_fields("zip", "onnx", {"file": "model.zip"}))
    with pytest.raises(SubmissionError, match="pickle"):
        load_submission(root)


@pytest.mark.parametrize("kind,file", [
    pytest.param("onnx", "policy.onnx", marks=pytest.mark.needs("leaderboard")),
    ("safetensors", "p.safetensors")])
def test_corrupt_file_is_refused(tmp_path, kind, file):
    root = tmp_path / "bad"
    root.mkdir()
    (root / file).write_bytes(b"this is not a model \x00\x01\x02" * 10)
    write_manifest(root, **manifest_fields("bad", kind, {"file": file}))
    with pytest.raises(SubmissionError, match="not a (valid ONNX|readable safetensors)"):
        load_submission(root)


def test_truncated_safetensors_is_refused(tmp_path):
    root = safetensors_submission(tmp_path / "t")
    data = (root / "policy.safetensors").read_bytes()
    (root / "policy.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(SubmissionError, match="safetensors"):
        load_submission(root)


def test_wrong_mlp_shape_is_refused(tmp_path):
    from carp_bench.mlp import mlp_from_layers, save_mlp

    root = tmp_path / "shape"
    root.mkdir()
    save_mlp(mlp_from_layers([(np.ones((1, 7)), np.zeros(1))]), root / "p.safetensors")
    write_manifest(root, **manifest_fields("shape", "safetensors", {"file": "p.safetensors"}))
    with pytest.raises(SubmissionError, match="takes 7 inputs; allowed: 3"):
        load_submission(root)


@pytest.mark.parametrize("missing", ["name", "authors", "contact", "scenario", "hold_steps",
                                     "kind", "policy"])
def test_manifest_missing_a_field_is_refused(tmp_path, missing):
    root = safetensors_submission(tmp_path / "m")
    manifest = json.loads((root / "manifest.json").read_text())
    del manifest[missing]
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SubmissionError, match=f"lacks the field\\(s\\) \\['{missing}'\\]"):
        load_submission(root)


def test_bad_manifest_values_are_refused(tmp_path):
    root = safetensors_submission(tmp_path / "m")
    good = json.loads((root / "manifest.json").read_text())
    for change, match in (({"name": "../evil"}, "name="), ({"hold_steps": [50.5]}, "hold_steps="),
                          ({"hold_steps": [50, 60]}, r"hold_steps=\[50, 60\] is invalid: \[60\] is "
                                                     r"not a hold length of .*allowed: a list of"),
                          ({"kind": "exe"}, "kind="), ({"authors": []}, "authors")):
        manifest = {**good, **change}
        (root / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(SubmissionError, match=match):
            load_submission(root)
    (root / "manifest.json").write_text("{not json")
    with pytest.raises(SubmissionError, match="not valid JSON"):
        load_submission(root)


# ---------------------------------------------------------------------- policy failures
def test_policy_raising_on_episode_3_fails_the_episodes_of_that_call(tmp_path, protocol):
    poison = first_observation(protocol, 3)
    root = entry_point_submission(tmp_path / "r", "raiser", "ep_raiser", """
        if self.poisoned(obs).any():
            raise RuntimeError("boom on this episode")
        return np.full(len(obs), 8.0)
        """, options={"poison": poison})
    clean = entry_point_submission(tmp_path / "c", "clean", "ep_clean",
                                   "return np.full(len(obs), 8.0)")
    result = score(root, protocol, executor="serial", trust_code=True)
    # the call that raised advised the whole batch (episodes 3-5): all three are failed
    assert _statuses(result) == ["ok", "ok", "ok", "failed", "failed", "failed"]
    for failed in result["episodes"][3:]:
        assert failed["reason"] == "advise() raised RuntimeError: boom on this episode"
        assert failed["failed_at_hold"] == 0
    assert not result["complete"] and result["failed_episodes"] == 3
    agg = result["results"]["50"]["aggregates"]
    assert (agg["episodes"], agg["episodes_ok"], agg["complete"]) == (6, 3, False)
    # The episodes of the clean batch score as in a clean run.
    reference = score(clean, protocol, executor="serial", trust_code=True)
    for i in (0, 1, 2):
        assert result["episodes"][i]["cf"] == reference["episodes"][i]["cf"]


def test_policy_returning_nan_fails_that_episode(tmp_path, protocol):
    poison = first_observation(protocol, 1)
    root = entry_point_submission(tmp_path / "n", "nan", "ep_nan", """
        out = np.full(len(obs), 8.0)
        out[self.poisoned(obs)] = np.nan
        return out
        """, options={"poison": poison})
    result = score(root, protocol, executor="serial", trust_code=True)
    assert _statuses(result) == ["ok", "failed", "ok", "ok", "ok", "ok"]
    assert "returned nan" in result["episodes"][1]["reason"]


def test_policy_sleeping_past_the_budget_fails(tmp_path):
    protocol = tiny_protocol(episodes=2, batch_size=2, budget_s=0.1)
    root = entry_point_submission(tmp_path / "s", "sleeper", "ep_sleeper", """
        time.sleep(5.0)
        return np.full(len(obs), 8.0)
        """)
    import time

    start = time.perf_counter()
    result = score(root, protocol, executor="serial", trust_code=True)
    assert time.perf_counter() - start < 4.0  # cut off at the budget, not slept out
    assert _statuses(result) == ["failed", "failed"]
    assert result["episodes"][0]["reason"] == "advise() exceeded the time budget of 0.1 s per call"


def test_a_call_that_swallows_the_first_alarm_is_cut_off_by_the_next(tmp_path):
    """The first alarm's exception can be lost (raised in a garbage-collection callback,
    Python prints it as ignored; a bare ``except:`` in the policy): the call went on to
    its end, 5 s here; the alarm repeats, so the next one cuts it off."""
    protocol = tiny_protocol(episodes=2, batch_size=2, budget_s=0.1)
    root = entry_point_submission(tmp_path / "s", "swallower", "ep_swallower", """
        try:
            time.sleep(5.0)
        except BaseException:  # the first alarm, lost
            pass
        time.sleep(5.0)
        return np.full(len(obs), 8.0)
        """)
    import signal
    import time

    handler = signal.getsignal(signal.SIGALRM)
    start = time.perf_counter()
    result = score(root, protocol, executor="serial", trust_code=True)
    assert time.perf_counter() - start < 4.0  # cut off by the second alarm, not slept out
    assert _statuses(result) == ["failed", "failed"]
    assert result["episodes"][0]["reason"] == "advise() exceeded the time budget of 0.1 s per call"
    # disarmed after the call, its handler put back: no later alarm
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is handler


@pytest.mark.slow  # worker processes (whole suite, CI)
def test_policy_sleeping_past_the_budget_in_worker_processes(tmp_path):
    protocol = tiny_protocol(episodes=2, batch_size=1, budget_s=0.1)
    root = entry_point_submission(tmp_path / "s", "sleeper2", "ep_sleeper2", """
        time.sleep(5.0)
        return np.full(len(obs), 8.0)
        """)
    result = score(root, protocol, executor="local", workers=2, trust_code=True)
    assert _statuses(result) == ["failed", "failed"]


def test_policy_returning_wrong_shape_fails(tmp_path, protocol):
    root = entry_point_submission(tmp_path / "w", "shape", "ep_shape",
                                  "return np.full((len(obs), 2), 8.0)")
    result = score(root, tiny_protocol(episodes=2, batch_size=2), executor="serial",
                   trust_code=True)
    assert _statuses(result) == ["failed", "failed"]
    assert "returned shape (2, 2)" in result["episodes"][0]["reason"] or \
        "returned shape (1, 2)" in result["episodes"][0]["reason"]


@pytest.mark.needs("train")
@pytest.mark.parametrize("algo,levels", [("DQN", 36), ("A2C", 36), ("PPO", None)])
def test_exported_mlp_advises_what_the_sb3_model_would(algo, levels):
    import stable_baselines3 as sb3

    from carp_bench.envs.gym_env import RingAdvisorEnv
    from carp_bench.leaderboard.export import sb3_policy_to_mlp

    env = RingAdvisorEnv(scenario=tiny_scenario(), hold_steps=50, advice_levels=levels)
    model = getattr(sb3, algo)("MlpPolicy", env, seed=0, device="cpu")
    mlp = sb3_policy_to_mlp(model, env.scenario.max_advice_mps)
    obs = np.random.default_rng(2).random((64, 3)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    expected = np.linspace(0, 35, 36)[actions] if levels else actions[:, 0]
    # SB3 clips Box actions to the space; the harness clips advice to [0, A_max] likewise.
    np.testing.assert_allclose(np.clip(mlp(obs), 0, 35), expected, atol=1e-6)


def test_policy_returning_garbage_fails(tmp_path):
    root = entry_point_submission(tmp_path / "g", "garbage", "ep_garbage", "return 'fast'")
    result = score(root, tiny_protocol(episodes=1, batch_size=1), executor="serial",
                   trust_code=True)
    assert "not numbers" in result["episodes"][0]["reason"]


def test_safetensors_whose_header_looks_like_a_pickle_is_accepted(tmp_path):
    """A safetensors header of 640 bytes starts with b"\\x80\\x02", like a pickle."""
    from carp_bench.leaderboard.submission import _is_pickle

    path = tmp_path / "p.safetensors"
    path.write_bytes((640).to_bytes(8, "little") + b"{}")
    assert path.read_bytes()[:2] == b"\x80\x02" and not _is_pickle(path)
    assert _is_pickle(path.rename(tmp_path / "p.bin"))


def test_policy_per_hold_length(tmp_path):
    from carp_bench.mlp import save_mlp
    from test_leaderboard_support import random_mlp

    root = tmp_path / "per-hold"
    root.mkdir()
    save_mlp(random_mlp(1), root / "d50.safetensors")
    fields = manifest_fields("per-hold", "safetensors", {"50": {"file": "d50.safetensors"}})
    write_manifest(root, **fields)
    assert load_submission(root).policy_spec(50) == {"file": "d50.safetensors"}
    write_manifest(root, **{**fields, "hold_steps": [50, 70]})
    with pytest.raises(SubmissionError, match=r"missing \[70\]"):
        load_submission(root)


def test_a_builtins_hash_covers_its_shipped_weights_but_not_their_readmes(tmp_path, monkeypatch):
    """A learned built-in's hash covers the files of the folders it loads (retrained
    weights give a new hash) but not their README.md, which describes them."""
    import shutil

    import carp_bench.leaderboard.submission as sub

    shipped = tmp_path / "carp_bench" / "_baselines"
    real = sub.Path(sub.__file__).resolve().parents[1] / "_baselines"
    for name in ("rp", "pcp-osl"):
        shutil.copytree(real / name, shipped / name)
    fake_module = tmp_path / "carp_bench" / "leaderboard" / "submission.py"
    fake_module.parent.mkdir(parents=True)
    fake_module.write_text("")
    monkeypatch.setattr(sub, "__file__", str(fake_module))
    before = sub._builtin_hash("files", {"name": "rp"})
    assert before != "files"
    (shipped / "rp" / "README.md").write_text("rewritten scores")
    (shipped / "pcp-osl" / "README.md").write_text("rewritten scores")
    assert sub._builtin_hash("files", {"name": "rp"}) == before
    weights = shipped / "pcp-osl" / "d50" / "policy.safetensors"  # the residual's base
    weights.write_bytes(weights.read_bytes() + b" ")
    assert sub._builtin_hash("files", {"name": "rp"}) != before


@pytest.mark.parametrize("target", ["outside", "inside"])
def test_a_symbolic_link_in_a_submission_is_refused(tmp_path, target):
    """A link could bring files from outside into the submission and its hash (a link to
    ``/etc/passwd`` was taken); even one to a file inside is refused: plain files only."""
    root = safetensors_submission(tmp_path / "s")
    outside = tmp_path / "secret.txt"
    outside.write_text("not the submitter's")
    (root / "notes.txt").symlink_to(outside if target == "outside" else root / "manifest.json")
    with pytest.raises(SubmissionError, match=r"notes.txt in .* is a symbolic link; allowed: "
                                              r"plain files and folders only"):
        load_submission(root)
    (root / "notes.txt").unlink()
    assert load_submission(root).name  # the same folder without the link loads
