"""Driver Trait Inference (DTI): dataset, LSTM VAE, latent classifier (SPEC section 6).

Dataset: simulated episodes of the ego driven by the simulated driver under the base PCP's
advice, equal numbers of episodes per value of the trait the model is for (the other
trait fixed, see :class:`~carp_bench.training.configs.DTIConfig`). Each hold boundary of
each episode gives one sequence: the window of the last ``T`` hold-boundary features of
:class:`~carp_bench.baselines.HoldHistory` (PC state plus the previous advice), exactly
what PeRP's observer feeds the encoder at run time.

Model: an LSTM VAE. Encoder: 1-layer LSTM (hidden 32) over the standardised window, its
last hidden state mapped to the latent mean and log-variance (latent 2). Decoder: the
sampled latent repeated ``T`` times into a 1-layer LSTM (hidden 32) and a linear map back
to the features. Loss ``beta_recon * MSE + beta_kl * KL``. PeRP uses the latent mean.

The latent is unsupervised; how much it says about the trait is measured by simple
classifiers of the true trait from the 2-D latent on held-out episodes (nearest centroid
and multinomial logistic regression, both in numpy).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from carp_bench.baselines import (
    HoldHistory, LSTMEncoder, PCPAdvisor, load_residual_base, load_safetensors,
    save_safetensors, weights_scenario,
)
from carp_bench.behaviour.driver import OFFSETS_MPS, REACTION_TIMES_S, DriverTraits
from carp_bench.development import development_seeds
from carp_bench.scenarios import get_scenario
from carp_bench.training.configs import DTIConfig, config_to_json

__all__ = ["trait_values", "generate_dataset", "train_dti", "check_enough_data", "NotEnoughData",
           "nearest_centroid_accuracy",
           "logistic_regression_accuracy", "plot_latents", "FIXED_OTHER_TRAIT"]

#: The fixed value of the other trait in each model's dataset.
FIXED_OTHER_TRAIT = {"reaction": {"offset_mps": 0.0}, "offset": {"reaction_time_s": 4.0}}


def trait_values(trait: str) -> tuple[float, ...]:
    if trait == "reaction":
        return REACTION_TIMES_S
    if trait == "offset":
        return OFFSETS_MPS
    raise ValueError(f"trait={trait!r} is invalid; allowed: ['reaction', 'offset']")


def _traits(trait: str, value: float) -> DriverTraits:
    key = "reaction_time_s" if trait == "reaction" else "offset_mps"
    return DriverTraits(**{key: value, **FIXED_OTHER_TRAIT[trait]})


class _RecordingAdvisor:
    """The base PCP's advice plus each episode's constant residual [m/s] (clipped to
    ``[0, A_max]``), recording each hold's window of hold-boundary features (what PeRP's
    observer feeds the encoder at run time) as the runner calls it."""

    def __init__(self, base: PCPAdvisor, window: int, scenario,
                 residuals_mps: np.ndarray) -> None:
        self.base, self.window, self.scenario = base, window, scenario
        self.residuals_mps = np.asarray(residuals_mps, dtype=float)
        self.windows: list[np.ndarray] = []

    def reset(self, num_envs: int) -> None:
        self.history = HoldHistory(num_envs, self.window, self.scenario)

    def advise(self, obs: np.ndarray) -> np.ndarray:
        self.windows.append(self.history.push(obs).astype(np.float32))
        advice = np.clip(self.base.advise(obs) + self.residuals_mps, 0.0,
                         self.scenario.max_advice_mps)
        self.history.record(advice)
        return advice


def generate_dataset(cfg: DTIConfig, base: PCPAdvisor | None = None,
                     batch_size: int = 140) -> dict[str, np.ndarray]:
    """``{"windows" (N, T, 4), "labels" (N,), "episodes" (N,)}`` under the PCP's advice
    plus a per-episode residual (``cfg.advice_residual_mps``), simulated by
    :func:`carp_bench.runner.run_episodes` in batches of ``batch_size``. The episodes are
    the development protocol's stream ``"dti"`` of ``cfg.scenario``, run ``cfg.seed``
    (:func:`~carp_bench.development.development_seeds`), never a board's."""
    from carp_bench.runner import EpisodeSpec, run_episodes

    scenario = get_scenario(cfg.scenario)
    if base is None:
        base = PCPAdvisor(load_residual_base(cfg.hold_steps, weights_scenario(cfg.scenario),
                                             cfg.base_path), scenario)
    values = trait_values(cfg.trait)
    labels = np.repeat(np.asarray(values), cfg.episodes_per_value)
    seeds = development_seeds(scenario, len(labels), "dti", run=cfg.seed)
    spread = int(round(cfg.advice_residual_mps))
    residuals = np.random.default_rng([cfg.seed, 17]).integers(-spread, spread + 1, len(labels))
    windows, ys, eps = [], [], []
    for start in range(0, len(labels), batch_size):
        idx = np.arange(start, min(start + batch_size, len(labels)))
        recorder = _RecordingAdvisor(base, cfg.window, scenario, residuals[idx])
        records = run_episodes(recorder, scenario, cfg.hold_steps,
                               [EpisodeSpec(int(i), int(seeds[i]), _traits(cfg.trait, labels[i]))
                                for i in idx])
        failed = [r for r in records if r["status"] != "ok"]
        if failed:
            raise RuntimeError(f"DTI data: episode {failed[0]['episode']} failed: "
                               f"{failed[0]['reason']}")
        windows += recorder.windows
        ys += [labels[idx]] * len(recorder.windows)
        eps += [idx] * len(recorder.windows)
    return {"windows": np.concatenate(windows), "labels": np.concatenate(ys).astype(np.float32),
            "episodes": np.concatenate(eps).astype(np.int64)}


def _split(episodes: np.ndarray, test_fraction: float, seed: int) -> np.ndarray:
    """Boolean test mask: a seeded ``test_fraction`` of episodes, stratification left to
    the equal counts per trait value."""
    ids = np.unique(episodes)
    rng = np.random.default_rng([seed, 11])
    test_ids = rng.choice(ids, size=max(1, int(round(test_fraction * len(ids)))), replace=False)
    return np.isin(episodes, test_ids)


class NotEnoughData(ValueError):
    """The DTI dataset is too small for a held-out accuracy to mean anything."""


def check_enough_data(cfg: DTIConfig) -> None:
    """Refuse, before any simulation, a dataset too small to train and test on:
    ``NotEnoughData`` (a ``ValueError``) naming ``episodes_per_value`` or ``test_fraction``
    and what is allowed. Every trait value needs at least one training episode and the
    held-out share at least one episode."""
    n_values = len(trait_values(cfg.trait))
    per_value = cfg.episodes_per_value
    if isinstance(per_value, bool) or not isinstance(per_value, int) or per_value < 2:
        raise NotEnoughData(
            f"episodes_per_value={per_value!r} is too little data for "
            f"dti-{cfg.trait}: each of "
            f"its {n_values} trait values needs episodes to train on and to hold out; allowed: "
            "an int >= 2 (the default is 40)")
    if not 0.0 < cfg.test_fraction < 1.0:
        raise NotEnoughData(f"test_fraction={cfg.test_fraction!r} is invalid; allowed: a share "
                            "of the episodes in (0, 1)")


def _check_split(cfg: DTIConfig, data: dict, test: np.ndarray) -> None:
    """``NotEnoughData`` when the seeded split left a trait value without a training
    episode (its held-out windows could only be misclassified)."""
    labels = data["labels"]
    missing = sorted(set(labels[test].tolist()) - set(labels[~test].tolist()))
    if missing:
        raise NotEnoughData(
            f"episodes_per_value={cfg.episodes_per_value} is too little "
            f"data for dti-{cfg.trait}: the held-out {cfg.test_fraction:.0%} of the episodes took every "
            f"episode of trait value(s) {missing}, so nothing could learn them; allowed: more "
            "episodes per value (--episodes-per-value; the default is 40)")


def _model(cfg: DTIConfig):
    import torch
    from torch import nn

    class Encoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(HoldHistory.FEATURES, cfg.hidden, batch_first=True)
            self.mu = nn.Linear(cfg.hidden, cfg.latent)
            self.logvar = nn.Linear(cfg.hidden, cfg.latent)

        def forward(self, x):
            h = self.lstm(x)[1][0][-1]
            return self.mu(h), self.logvar(h)

    class VAE(nn.Module):
        def __init__(self):
            super().__init__()
            self.enc = Encoder()
            self.dec = nn.LSTM(cfg.latent, cfg.hidden, batch_first=True)
            self.out = nn.Linear(cfg.hidden, HoldHistory.FEATURES)

        def forward(self, x, trait=None):
            mu, logvar = self.enc(x)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
            y = self.out(self.dec(z[:, None, :].expand(-1, x.shape[1], -1))[0])
            recon = ((y - x) ** 2).mean()
            kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(dim=1)).mean()
            loss = cfg.beta_recon * recon + cfg.beta_kl * kl
            if trait is not None and cfg.beta_trait:
                loss = loss + cfg.beta_trait * ((mu[:, 0] - trait) ** 2).mean()
            return loss, recon, kl

    return VAE()


def nearest_centroid_accuracy(z_train, y_train, z_test, y_test) -> float:
    """Held-out accuracy of the nearest class centroid (standardised latent)."""
    mean, std = z_train.mean(0), z_train.std(0) + 1e-9
    a, b = (z_train - mean) / std, (z_test - mean) / std
    classes = np.unique(y_train)
    centroids = np.stack([a[y_train == c].mean(0) for c in classes])
    pred = classes[np.argmin(((b[:, None, :] - centroids[None]) ** 2).sum(-1), axis=1)]
    return float((pred == y_test).mean())


def logistic_regression_accuracy(z_train, y_train, z_test, y_test, steps: int = 2000,
                                 lr: float = 0.5) -> float:
    """Held-out accuracy of multinomial logistic regression on the standardised latent
    and its squares (full-batch gradient descent, numpy)."""
    mean, std = z_train.mean(0), z_train.std(0) + 1e-9

    def feats(z):
        s = (z - mean) / std
        return np.concatenate([s, s ** 2, np.ones((len(s), 1))], axis=1)

    X, Xt = feats(z_train), feats(z_test)
    classes = np.unique(y_train)
    Y = (y_train[:, None] == classes[None]).astype(float)
    W = np.zeros((X.shape[1], len(classes)))
    for _ in range(steps):
        logits = X @ W
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(1, keepdims=True)
        W -= lr * X.T @ (p - Y) / len(X)
    pred = classes[np.argmax(Xt @ W, axis=1)]
    return float((pred == y_test).mean())


def train_dti(cfg: DTIConfig, out: Path, progress: bool = True,
              base: PCPAdvisor | None = None) -> dict:
    """Generate the dataset, train the VAE, write ``policy.safetensors`` (encoder and
    decoder weights, feature statistics), ``latents.safetensors`` (held-out latents and
    labels, for the plot) and ``config.json`` (with the classifier accuracies) to ``out``.

    Raises :class:`NotEnoughData` (a ``ValueError``) instead of reporting a meaningless
    accuracy when the dataset is too small (:func:`check_enough_data`): before simulating
    for ``episodes_per_value < 2``, after the split when a trait value has no training
    episode."""
    import torch
    from tqdm.auto import tqdm

    from carp_bench.training.rl import deterministic_torch, training_platform

    check_enough_data(cfg)
    deterministic_torch()
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    data = generate_dataset(cfg, base)
    t_data = time.time() - t0
    test = _split(data["episodes"], cfg.test_fraction, cfg.seed)
    _check_split(cfg, data, test)
    x = data["windows"]
    mean = x[~test].reshape(-1, x.shape[-1]).mean(0)
    std = x[~test].reshape(-1, x.shape[-1]).std(0) + 1e-6
    xs = torch.tensor((x - mean) / std, dtype=torch.float32)
    values = np.asarray(trait_values(cfg.trait))
    trait = torch.tensor((data["labels"] - values.mean()) / values.std(), dtype=torch.float32)
    model = _model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    train_idx = np.flatnonzero(~test)
    rng = np.random.default_rng([cfg.seed, 13])
    history = []
    bar = tqdm(range(cfg.epochs), desc=f"dti-{cfg.trait} δ={cfg.hold_steps}", disable=not progress)
    for epoch in bar:
        order = rng.permutation(train_idx)
        total, n = 0.0, 0
        for s in range(0, len(order), cfg.batch_size):
            rows = order[s:s + cfg.batch_size]
            loss, recon, _ = model(xs[rows], trait[rows])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(recon.detach()) * len(rows)
            n += len(rows)
        with torch.no_grad():
            test_loss = float(model(xs[test])[1])
        history.append({"epoch": epoch + 1, "train_recon": total / n, "test_recon": test_loss})
        bar.set_postfix(train=f"{total / n:.4f}", test=f"{test_loss:.4f}")
    seconds = time.time() - t0
    tensors = {k: v.detach().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    tensors["feature_mean"] = mean.astype(np.float32)
    tensors["feature_std"] = std.astype(np.float32)
    out.mkdir(parents=True, exist_ok=True)
    save_safetensors(out / "policy.safetensors", tensors, {"format": "carp-bench dti-vae"})
    encoder = LSTMEncoder(tensors)
    z = encoder.encode(x)
    y = data["labels"]
    acc = {
        "nearest_centroid": nearest_centroid_accuracy(z[~test], y[~test], z[test], y[test]),
        "logistic_regression": logistic_regression_accuracy(z[~test], y[~test], z[test], y[test]),
        "chance": 1.0 / len(trait_values(cfg.trait)),
        "test_windows": int(test.sum()), "train_windows": int((~test).sum()),
        "test_episodes": int(len(np.unique(data["episodes"][test]))),
    }
    save_safetensors(out / "latents.safetensors",
                     {"latent": z[test].astype(np.float32), "label": y[test],
                      "episode": data["episodes"][test]})
    config = json.loads(config_to_json(cfg))
    config.update(kind="dti", accuracy=acc, history=history, train_seconds=round(seconds, 1),
                  dataset_seconds=round(t_data, 1), platform=training_platform(),
                  base_path=None, trained_base_path=cfg.base_path)
    (out / "config.json").write_text(json.dumps(config, indent=1))
    return config


def _latents_model(folder, trait: str, hold_steps: int) -> tuple[dict, dict]:
    """``(latents, accuracy)`` of the DTI model in ``folder``, checked to be the ``trait``
    model of ``hold_steps`` as its ``config.json`` records (a swapped or another hold
    length's folder would draw a figure titled wrong); ``ValueError`` naming the folder."""
    folder = Path(folder)
    try:
        config = json.loads((folder / "config.json").read_text())
        accuracy = config["accuracy"]
        data, _ = load_safetensors(folder / "latents.safetensors")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{str(folder)!r} is not a trained DTI model folder ({type(err).__name__}: "
                         f"{str(err)[:120]}); allowed: a folder of config.json (with its "
                         "accuracy) and latents.safetensors, as carp-bench train dti writes"
                         ) from None
    recorded = (config.get("trait"), config.get("hold_steps"))
    if recorded != (trait, hold_steps):
        raise ValueError(f"{str(folder)!r} holds the DTI model of trait={recorded[0]!r} at "
                         f"δ = {recorded[1]!r}; allowed: the {trait!r} model at δ = "
                         f"{hold_steps} (the reaction folder first, then the offset one, of "
                         "the hold length drawn)")
    return data, accuracy


def plot_latents(folders, hold_steps: int, out: str | Path) -> Path:
    """Scatter the held-out latents of the two DTI models (reaction time, offset) coloured
    by the true trait, with their classification accuracy; ``folders`` are the two model
    folders (each with ``latents.safetensors`` and ``config.json``)."""
    from carp_bench.plots import _pyplot, save_figure

    models = [_latents_model(folder, trait, hold_steps)
              for trait, folder in zip(("reaction", "offset"), folders)]
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, trait, (data, acc) in zip(axes, ("reaction", "offset"), models):
        z, y = data["latent"], data["label"]
        values = sorted(set(y.tolist()))
        cmap = plt.get_cmap("viridis", len(values))
        for i, v in enumerate(values):
            m = y == v
            ax.scatter(z[m, 0], z[m, 1], s=4, alpha=0.5, color=cmap(i),
                       label=f"{v:g} {'s' if trait == 'reaction' else 'm/s'}")
        ax.set_title(f"DTI latent, {'reaction time' if trait == 'reaction' else 'offset'}, "
                     f"δ={hold_steps}\nheld-out accuracy: centroid "
                     f"{acc['nearest_centroid']:.2f}, logistic {acc['logistic_regression']:.2f}"
                     f" (chance {acc['chance']:.2f})", fontsize=9)
        ax.set_xlabel("z1")
        ax.set_ylabel("z2")
        ax.legend(markerscale=3, fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, out, dpi=120)
