"""Analysis of a study's ``results.csv``: the paper's two result tables, a
repeated-measures ANOVA on CF, order effects, and figures.

Pure functions over a tidy table (one row per trial; practice trials left out):

* :func:`condition_table`: per policy x delta, n and mean / std / 95 % t-CI of CF, mu,
  sigma (the paper's "quantitative results" table; :func:`format_condition_table`);
* :func:`questionnaire_table`: Raw TLX, SUS and the likelihood item per policy x delta
  (the paper's "qualitative metrics" table);
* :func:`rm_anova`: ``statsmodels``' ``AnovaRM`` with policy and delta as within-subject
  factors (participants with every cell only);
* :func:`order_effects`: does the position of a trial in the session matter? CF minus
  its participant's and its condition's means, one-way ANOVA over positions and a
  linear trend;
* :func:`plot_trial`, :func:`plot_conditions`, :func:`plot_latents`: figures (matplotlib).

:func:`synthetic_results` makes a study table with planted effects for tests and demos.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["load_results", "condition_table", "format_condition_table", "questionnaire_table",
           "format_questionnaire_table", "rm_anova", "order_effects", "synthetic_results",
           "analyze_study", "plot_trial", "plot_conditions", "plot_latents", "mean_ci"]


def load_results(path, include_practice: bool = False):
    """The study table (a pandas DataFrame) from ``results.csv`` or its folder."""
    import pandas as pd

    path = Path(path)
    csv_path = path / "results.csv" if path.is_dir() else path
    if not csv_path.is_file():
        raise ValueError(f"DIR {str(path)!r} is invalid; allowed: a study folder with "
                         "results.csv (written by `carp-bench study run`), or the CSV itself")
    df = pd.read_csv(csv_path)
    _check_columns(df, csv_path)
    if not include_practice and "practice" in df:
        df = df[~df["practice"].astype(str).str.lower().isin(["true", "1"])]
    return df.reset_index(drop=True)


def _ranges() -> dict[str, tuple[float, float]]:
    """The allowed range of each numeric column of ``results.csv`` that has one (the
    questionnaire items and scores); the other numeric columns are any finite number."""
    from carp_bench.human.questionnaires import ALL_ITEMS, SCORE_RANGES

    return {**{item.key: (item.low, item.high) for item in ALL_ITEMS}, **SCORE_RANGES}


#: The numeric columns of ``results.csv`` without a range of their own.
NUMERIC_COLUMNS = ("hold_steps", "seed", "cf", "mu", "sigma", "advice_mean_abs_change_mps",
                   "advice_jumps", "system_mean_speed_mps", "late_holds")


def _check_columns(df, csv_path) -> None:
    """``ValueError`` naming the column, the row and the value of a cell that is not a
    number, or a questionnaire answer or score outside its range (an empty cell is a
    missing value: the tables leave it out and say so)."""
    import pandas as pd

    ranges = _ranges()
    for column in [c for c in (*NUMERIC_COLUMNS, *ranges) if c in df]:
        raw = df[column]
        values = pd.to_numeric(raw, errors="coerce")
        bad = raw.notna() & (values.isna() | ~np.isfinite(values.astype(float)))
        low, high = ranges.get(column, (-math.inf, math.inf))
        bad |= values.notna() & ((values < low) | (values > high))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            allowed = (f"a number in [{low:g}, {high:g}]" if column in ranges
                       else "a finite number")
            raise ValueError(f"{csv_path}: column {column!r}, line {i + 2} holds "
                             f"{str(raw.iloc[i])!r}; allowed: {allowed}, or an empty cell for "
                             "a missing value")
        df[column] = values


def mean_ci(values, level: float = 0.95) -> dict:
    """Mean, population-free sample std (ddof 1) and the t confidence interval of the mean."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    v = v[~np.isnan(v)]
    n = v.size
    if n == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    mean = float(v.mean())
    std = float(v.std(ddof=1)) if n > 1 else math.nan
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * std / math.sqrt(n)) if n > 1 else math.nan
    return {"n": int(n), "mean": mean, "std": std, "ci_low": mean - half, "ci_high": mean + half}


def _by_condition(df, columns, level, policies=None):
    import pandas as pd

    rows = []
    for (policy, hold), g in df.groupby(["policy", "hold_steps"], sort=False):
        row = {"policy": policy, "hold_steps": int(hold), "n": len(g)}
        for c in columns:
            s = mean_ci(g[c], level)
            row.update({f"{c}_mean": s["mean"], f"{c}_std": s["std"],
                        f"{c}_ci_low": s["ci_low"], f"{c}_ci_high": s["ci_high"]})
        rows.append(row)
    out = pd.DataFrame(rows)
    return out.sort_values(["policy", "hold_steps"], key=_policy_order(df, policies)).reset_index(drop=True)


def _policy_order(df, policies=None):
    """Policies in the design's order (``policies``), else alphabetically."""
    names = list(policies or []) + sorted(set(df["policy"]) - set(policies or []))
    order = {p: i for i, p in enumerate(names)}

    def key(col):
        return col.map(order) if col.name == "policy" else col

    return key


def condition_table(df, level: float = 0.95, policies=None):
    """Per policy x delta: n, and mean / std / CI of CF, mu and sigma; rows in the order of
    ``policies`` (the design's), else alphabetical."""
    return _by_condition(df, ["cf", "mu", "sigma"], level, policies)


def questionnaire_table(df, level: float = 0.95, policies=None):
    """Per policy x delta: Raw TLX (0-20), SUS (0-100) and likelihood (1-5)."""
    return _by_condition(df, ["tlx_raw", "sus", "likelihood"], level, policies)


def design_policies(study_dir) -> list[str] | None:
    """The policies in the design's order, from a participant's ``plan.json``."""
    plans = sorted(Path(study_dir).glob("participants/*/plan.json"))
    if not plans:
        return None
    return list(json.loads(plans[0].read_text())["design"]["policies"])


def _format(table, columns, labels) -> str:
    holds = sorted(table["hold_steps"].unique())
    head = "| policy | " + " | ".join(f"{lab} (δ = {h})" for h in holds for lab in labels) + " |"
    sep = "|---|" + "---|" * (len(holds) * len(labels))
    lines = [head, sep]
    for policy in dict.fromkeys(table["policy"]):
        cells = []
        for h in holds:
            r = table[(table["policy"] == policy) & (table["hold_steps"] == h)]
            for c in columns:
                if r.empty:
                    cells.append("-")
                    continue
                r0 = r.iloc[0]
                if math.isnan(r0[c + "_mean"]):
                    cells.append("-")
                elif math.isnan(r0[c + "_std"]):  # one value: no spread, no interval
                    cells.append(f"{r0[c + '_mean']:.2f} (one value)")
                else:
                    cells.append(f"{r0[c + '_mean']:.2f} ± {r0[c + '_std']:.2f} "
                                 f"[{r0[c + '_ci_low']:.2f}, {r0[c + '_ci_high']:.2f}]")
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_condition_table(table) -> str:
    """The paper's quantitative table: rows policies, per delta CF, mu, sigma as
    ``mean ± std [95 % CI]``."""
    return _format(table, ["cf", "mu", "sigma"], ["CF", "μ [m/s]", "σ [m/s]"])


def format_questionnaire_table(table) -> str:
    """The paper's qualitative table: per delta Raw TLX, SUS (and likelihood)."""
    return _format(table, ["tlx_raw", "sus", "likelihood"], ["Raw TLX", "SUS", "likely"])


def _complete_cases(df, dv, within):
    """Only participants with every cell of ``within`` (and the names of those dropped)."""
    d = df.dropna(subset=[dv])
    cells = d.drop_duplicates(list(within)).shape[0]
    per = d.drop_duplicates(["participant", *within]).groupby("participant").size()
    keep = per[per == cells].index
    return d[d["participant"].isin(keep)], sorted(set(df["participant"]) - set(keep))


def rm_anova(df, dv: str = "cf", within=("policy", "hold_steps")):
    """Repeated-measures ANOVA (statsmodels AnovaRM) of ``dv``; a DataFrame with F,
    degrees of freedom and p per effect. Factors with one level are left out;
    participants missing a cell are dropped (``.attrs["dropped"]``)."""
    from statsmodels.stats.anova import AnovaRM

    d = df.copy()
    within = [w for w in within if d[w].nunique() > 1]
    if not within:
        raise ValueError("no within factor has two or more levels; allowed: a study with "
                         "two or more policies or hold lengths")
    for w in within:
        d[w] = d[w].astype(str)
    d, dropped = _complete_cases(d, dv, within)
    if d["participant"].nunique() < 2:
        raise ValueError(f"rm-ANOVA needs two or more participants with every condition; "
                         f"have {d['participant'].nunique()}")
    res = AnovaRM(d, depvar=dv, subject="participant", within=within,
                  aggregate_func="mean").fit()
    table = res.anova_table.rename(columns={"F Value": "F", "Num DF": "df_num",
                                            "Den DF": "df_den", "Pr > F": "p"})
    table.attrs["dropped"] = dropped
    table.attrs["participants"] = int(d["participant"].nunique())
    return table


def order_effects(df, dv: str = "cf") -> dict:
    """Whether a trial's position in the session affects ``dv``: the residual of ``dv``
    after removing each participant's and each condition's mean, tested with a one-way
    ANOVA over positions (F, p) and a linear trend over positions (slope, p)."""
    from scipy import stats

    d = df[df["position"] > 0].dropna(subset=[dv]).copy()
    d["cond"] = d["policy"].astype(str) + "/" + d["hold_steps"].astype(str)
    grand = d[dv].mean()
    resid = (d[dv] - d.groupby("participant")[dv].transform("mean")
             - d.groupby("cond")[dv].transform("mean") + grand)
    groups = [resid[d["position"] == p].to_numpy() for p in sorted(d["position"].unique())]
    if len(groups) < 2 or min(len(g) for g in groups) < 2:
        raise ValueError("order effects need two or more trial positions with two or more "
                         "trials each (two or more participants)")
    within = sum(float(((g - g.mean()) ** 2).sum()) for g in groups)
    if within <= 1e-12 * max(1.0, float((resid ** 2).sum())):
        # (two participants in a balanced design: the residuals of one position mirror
        # each other, so there is no variance within positions and F is infinite)
        raise ValueError("order effects cannot be tested: the residuals do not vary within "
                         "a position (too few participants for this design)")
    f, p = stats.f_oneway(*groups)
    lin = stats.linregress(d["position"].to_numpy(float), resid.to_numpy())
    return {"F": float(f), "p": float(p), "positions": len(groups),
            "slope_per_position": float(lin.slope), "slope_p": float(lin.pvalue)}


def synthetic_results(participants: int = 16, policies=("pcp", "rp", "perp"),
                      hold_steps=(50, 70, 100), policy_effect: dict | None = None,
                      hold_effect: dict | None = None, order_effect: float = 0.0,
                      noise_sd: float = 0.6, subject_sd: float = 0.5, base_cf: float = 6.0,
                      seed: int = 0):
    """A results table of a counterbalanced study with planted effects on CF (added to
    ``base_cf``: ``policy_effect[p]``, ``hold_effect[h]``, ``order_effect`` per position),
    a random intercept per participant and noise; mu, sigma, TLX and SUS are filled in
    consistently (sigma from CF and mu)."""
    import pandas as pd

    from carp_bench.human.study import balanced_latin_square

    rng = np.random.default_rng(seed)
    policy_effect = policy_effect or {}
    hold_effect = hold_effect or {}
    conditions = [(p, h) for p in policies for h in hold_steps]
    orders = balanced_latin_square(len(conditions))
    rows = []
    for k in range(1, participants + 1):
        intercept = rng.normal(0, subject_sd)
        for pos, c in enumerate(orders[(k - 1) % len(orders)], start=1):
            p, h = conditions[c]
            cf = (base_cf + policy_effect.get(p, 0.0) + hold_effect.get(h, 0.0)
                  + order_effect * pos + intercept + rng.normal(0, noise_sd))
            sigma = float(np.exp(rng.normal(0.6, 0.3)))
            mu = cf + math.log10(sigma)
            tlx = float(np.clip(rng.normal(9 - 0.02 * (h - 50), 3), 0, 20))
            sus = float(np.clip(rng.normal(55 + 0.2 * (h - 50), 18), 0, 100))
            rows.append({"study": "synthetic", "participant": f"P{k:02d}", "trial": pos,
                         "position": pos, "practice": False, "policy": p, "hold_steps": h,
                         "cf": cf, "mu": mu, "sigma": sigma, "tlx_raw": tlx, "sus": sus,
                         "likelihood": int(np.clip(round(rng.normal(3, 1)), 1, 5))})
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------------ figures
def _trial_arrays(npz_path):
    from carp_bench.human.trial import TrialLog

    return TrialLog.load(npz_path)


def plot_trial(log, out_path, title: str = "") -> Path:
    """Speed-time (all vehicles grey, the participant red) and position-time (colour: speed)
    of one trial, each with the advice above as bars; the warm-up's end dashed."""
    from carp_bench.plots import _pyplot, save_figure

    plt = _pyplot()

    meta = log.meta
    done = log.steps_done
    dt = float(meta["step_s"])
    ego = int(meta["ego_index"])
    W = int(meta["warmup_steps"])
    t = np.arange(done + 1) * dt
    v = log.speeds_mps[: done + 1]
    x = np.unwrap(log.positions_m[: done + 1].astype(float) * 2 * np.pi / meta["ring_length_m"],
                  axis=0) * meta["ring_length_m"] / (2 * np.pi)
    fig, axes = plt.subplots(4, 1, figsize=(9, 7.5), sharex=True,
                             gridspec_kw={"height_ratios": [1, 3, 1, 3]})
    for ax_adv, ax, kind in ((axes[0], axes[1], "speed"), (axes[2], axes[3], "position")):
        ax_adv.step(t[:-1], log.advice_mps[:done], where="post", color="tab:blue")
        ax_adv.set_ylabel("advice\n[m/s]")
        ax_adv.axvline(W * dt, color="gold", ls="--")
        if kind == "speed":
            ax.plot(t, np.delete(v, ego, axis=1), color="0.6", lw=0.4)
            ax.plot(t, v[:, ego], color="tab:red", lw=1.5, label="participant")
            ax.set_ylabel("speed [m/s]")
            ax.legend(loc="upper right")
        else:
            stride = max(1, done // 600)
            tt = np.repeat(t[::stride, None], x.shape[1], axis=1)
            sc = ax.scatter(tt.ravel(), x[::stride].ravel(), c=v[::stride].ravel(), s=0.3,
                            cmap="viridis", vmin=0, vmax=max(12, float(v.max())))
            ax.plot(t, x[:, ego], color="black", lw=1.5)
            ax.set_ylabel("position [m]")
            fig.colorbar(sc, ax=list(axes), label="speed [m/s]", pad=0.01, fraction=0.03)
        ax.axvline(W * dt, color="gold", ls="--")
    axes[-1].set_xlabel("time [s] (dashed: the advice starts)")
    fig.suptitle(title or f"{meta.get('participant', '')} {meta['config']['policy']} "
                 f"δ = {meta['hold_steps']}")
    return save_figure(fig, out_path, dpi=70)


def plot_conditions(table, out_path, column: str = "cf", label: str = "CF") -> Path:
    """Mean and 95 % CI of ``column`` per policy (groups) and delta (bars)."""
    from carp_bench.plots import _pyplot, save_figure

    plt = _pyplot()

    policies = list(dict.fromkeys(table["policy"]))
    holds = sorted(table["hold_steps"].unique())
    width = 0.8 / len(holds)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for j, h in enumerate(holds):
        r = [table[(table["policy"] == p) & (table["hold_steps"] == h)] for p in policies]
        means = [float(x[f"{column}_mean"].iloc[0]) if len(x) else np.nan for x in r]
        lo = [means[i] - float(x[f"{column}_ci_low"].iloc[0]) if len(x) else 0 for i, x in enumerate(r)]
        hi = [float(x[f"{column}_ci_high"].iloc[0]) - means[i] if len(x) else 0 for i, x in enumerate(r)]
        ax.bar(np.arange(len(policies)) + j * width, means, width, yerr=[lo, hi], capsize=3,
               label=f"δ = {h}")
    ax.set_xticks(np.arange(len(policies)) + width * (len(holds) - 1) / 2, policies)
    ax.set_ylabel(f"{label} (mean, 95 % CI)")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=80)


def plot_latents(logs: dict, out_path) -> Path:
    """PeRP's inferred DTI latents per hold, one line per participant's trial."""
    from carp_bench.plots import _pyplot, save_figure

    plt = _pyplot()

    names = None
    fig, axes = plt.subplots(1, 4, figsize=(12, 3), sharex=True)
    for label, log in logs.items():
        lat = log.latents
        if lat.size == 0:
            continue
        names = log.meta.get("latent_names")
        hold_t = np.arange(len(lat)) * log.meta["hold_steps"] * log.meta["step_s"]
        for i, ax in enumerate(axes[: lat.shape[1]]):
            ax.plot(hold_t, lat[:, i], marker=".", label=label)
    for i, ax in enumerate(axes):
        ax.set_title(names[i] if names and i < len(names) else f"z{i}")
        ax.set_xlabel("time [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0, 0.8, 1))
    fig.legend(handles, labels, loc="center right", fontsize=7)
    return save_figure(fig, out_path, dpi=80)


def analyze_study(study_dir, out_dir=None, alpha: float = 0.05, figures: bool = True) -> dict:
    """Tables, ANOVA and figures of a study folder; writes ``analysis.md`` (and the figures)
    under ``out_dir`` (default: ``<study_dir>/analysis``); returns the report."""
    study_dir = Path(study_dir)
    df = load_results(study_dir)
    if df.empty:
        raise ValueError(f"DIR {str(study_dir)!r} has no finished experimental trials yet")
    out_dir = Path(out_dir) if out_dir else (study_dir if study_dir.is_dir() else study_dir.parent) / "analysis"
    out_dir.mkdir(parents=True, exist_ok=True)
    policies = design_policies(study_dir) if study_dir.is_dir() else None
    cond = condition_table(df, policies=policies)
    quest = questionnaire_table(df, policies=policies) if df["tlx_raw"].notna().any() else None
    report = {"participants": int(df["participant"].nunique()), "trials": len(df),
              "alpha": alpha, "conditions": cond.to_dict("records")}
    lines = [f"# {df['study'].iloc[0] if 'study' in df else 'study'}: "
             f"{report['participants']} participants, {len(df)} trials", "",
             "## CF, μ, σ per policy and hold length (mean ± std [95 % CI])", "",
             format_condition_table(cond), ""]
    no_cf = df[df["cf"].isna()]
    if len(no_cf):
        report["trials_without_cf"] = [f"{r.participant} {r.trial}" for r in no_cf.itertuples()]
        lines += [f"{len(no_cf)} trial(s) have no CF and are left out of the CF statistics: "
                  + ", ".join(report["trials_without_cf"]), ""]
    if quest is not None:
        report["questionnaires"] = quest.to_dict("records")
        lines += ["## Raw TLX (0-20, lower is better), SUS (0-100), likelihood (1-5)", "",
                  format_questionnaire_table(quest), ""]
    try:
        anova = rm_anova(df)
        report["anova"] = {idx: {k: float(v) for k, v in row.items()} for idx, row in anova.iterrows()}
        report["anova_participants"] = anova.attrs["participants"]
        report["anova_dropped"] = anova.attrs["dropped"]
        lines += ["## Repeated-measures ANOVA on CF (within: policy, δ)", "",
                  "| effect | F | df | p | significant at α = %.2f |" % alpha, "|---|---|---|---|---|"]
        for idx, row in anova.iterrows():
            lines.append(f"| {idx} | {row['F']:.2f} | {row['df_num']:.0f}, {row['df_den']:.0f} "
                         f"| {row['p']:.3g} | {'yes' if row['p'] < alpha else 'no'} |")
        lines.append("")
        if anova.attrs["dropped"]:
            lines += [f"Left out of the ANOVA (a condition without a CF): "
                      f"{', '.join(map(str, anova.attrs['dropped']))}.", ""]
    except ValueError as err:
        report["anova_error"] = str(err)
        lines += [f"rm-ANOVA not run: {err}", ""]
    try:
        order = order_effects(df)
        report["order"] = order
        lines += ["## Order effects on CF", "",
                  f"one-way ANOVA of CF residuals over {order['positions']} positions: "
                  f"F = {order['F']:.2f}, p = {order['p']:.3g}; linear trend "
                  f"{order['slope_per_position']:+.3f} per position, p = {order['slope_p']:.3g}", ""]
    except ValueError as err:
        report["order_error"] = str(err)
        lines += [f"Order effects not tested: {err}", ""]
    if figures:
        figs = [plot_conditions(cond, out_dir / "cf_by_condition.png")]
        latents = {}
        for npz in sorted(study_dir.glob("participants/*/trial_*.npz")):
            if ".aborted-" in npz.name:
                continue
            try:
                log = _trial_arrays(npz)
            except ValueError as err:  # a damaged log costs its figure, not the analysis
                report.setdefault("figures_not_drawn", []).append(str(err))
                lines += [f"Figure not drawn: {err}", ""]
                continue
            figs.append(plot_trial(log, out_dir / "trials" / f"{npz.parent.name}_{npz.stem}.png"))
            if log.latents.size and not np.isnan(log.latents).all():
                latents[f"{npz.parent.name} {npz.stem} δ={log.meta['hold_steps']}"] = log
        if latents:
            figs.append(plot_latents(latents, out_dir / "dti_latents.png"))
        report["figures"] = [str(f) for f in figs]
    (out_dir / "analysis.md").write_text("\n".join(lines))
    (out_dir / "analysis.json").write_text(json.dumps(report, indent=1, default=str))
    report["markdown"] = "\n".join(lines)
    return report
