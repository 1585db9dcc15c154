"""`ablate plot`: infraction breakdowns and score plots from results (matplotlib, Agg).

* ``infractions`` — per-km rate of every infraction category per method (grouped bars,
  error bars = std over seeds; a method of one seed has none, and says so); OR sits in its own
  panel because it is a percentage of the driven distance, not an event count.
* ``scores`` — DS, RC and IS per method with 95% bootstrap CIs (over routes and seeds where
  per-route records exist, else over seeds; over routes only for one seed).
* ``weather`` — a method's DS by weather x daylight (mean over the routes of each cell and
  over seeds), annotated with the routes per cell; the title says when a cell is a single
  route (or one map), where weather cannot be told apart from the route.
* ``robustness`` — DS per corruption (clean first) per method, error bars = the seed-aware
  95% interval (ablate.stats.method_ci); read from each run's clean evaluation and its
  corrupted evaluations in ``<run>/eval/`` (``ablate table --robustness``, docs/robustness.md).

* ``abilities`` — the ability profile: one panel per ability (scenario families grouped as in
  docs/benchmark.md), the success rate of each method side by side, error bars = the seed-aware
  95% interval (``ablate table --abilities``); expert evaluations among the sources (the
  sensor-limited ones included) are drawn as hatched reference bars after the methods.

* ``learning`` — one figure per method: training and validation loss per epoch of each run
  (seeds overlaid, from its curves.csv), the epoch evaluation drives (best.pt) marked; drawn
  for the run directories read (a CSV source has no curves).
Every figure is written as PNG and PDF, by default next to the results read (see `out_dir`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ablate import results as R
from ablate.files import ensure_dir
from ablate.report import add_source_arguments, default_sources, header_line
from ablate.report import parse_labels, run_command, warn

EVENT_RATES = ("Ped", "Veh", "Stat", "Red", "Dev", "TO", "Block")
NAMES = {"Ped": "Pedestrian\ncollisions", "Veh": "Vehicle\ncollisions", "Stat": "Static\ncollisions",
         "Red": "Red lights", "Dev": "Route\ndeviations", "TO": "Timeouts", "Block": "Blocked",
         "OR": "Off-route"}


def save(fig, out_base, header: str | None = None) -> list[Path]:
    """PNG and PDF of fig; `header` (command and git revision) goes into each file's metadata."""
    out_base = Path(out_base)
    ensure_dir(out_base.parent)
    paths = []
    for ext in (".png", ".pdf"):
        p = out_base.with_suffix(ext)
        if ext == ".png":
            meta = {"Description": header} if header else None
        else:                                 # no creation date: reruns give identical files
            meta = {"CreationDate": None, "Subject": header}
        fig.savefig(p, dpi=150, bbox_inches="tight", metadata=meta)
        paths.append(p)
    plt.close(fig)
    return paths


def _colors(n):
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


#: The expert references: white bars told apart by their hatch, so no method's colour is theirs.
REFERENCE_HATCHES = ("//", "xx", "..", "\\\\", "++", "oo")


def _row_colors(rows) -> list:
    """tab10 for the methods in order, white for the expert references (told apart by
    `_row_hatches`)."""
    methods = [m for m in rows if not _is_reference(m)]
    cmap = plt.get_cmap("tab10")
    return ["white" if _is_reference(m) else cmap(methods.index(m) % 10) for m in rows]


def _row_hatches(rows) -> list:
    """A hatch of REFERENCE_HATCHES for each expert reference among `rows`, None for a method."""
    refs = [m for m in dict.fromkeys(rows) if _is_reference(m)]
    return [REFERENCE_HATCHES[refs.index(m) % len(REFERENCE_HATCHES)] if m in refs else None for m in rows]


def _hatch(bars, hatches) -> None:
    """Hatch (and outline) the bars whose hatch is set."""
    for b, h in zip(bars, hatches, strict=True):
        if h:
            b.set_hatch(h)
            b.set_edgecolor("black")


def _stats(res: R.Results, suite, methods, metrics):
    summ = R.summarize(res.runs, suite, metrics)
    mean = {m: {} for m in methods}
    std = {m: {} for m in methods}
    for _, row in summ.iterrows():
        if row["method"] in mean:
            mean[row["method"]][row["metric"]] = row["mean"]
            std[row["method"]][row["metric"]] = row["std"]       # NaN (one seed): no error bar
    return mean, std


ONE_SEED_MARK = "†"


def seeds_per_method(res: R.Results, suite: str, methods, metrics) -> dict:
    """The number of values (seeds) each method's numbers pool on the suite."""
    summ = R.summarize(res.runs, suite, metrics)
    return {m: int(summ[summ["method"] == m]["n"].max() or 0) for m in methods}


def one_seed_methods(res: R.Results, suite: str, methods, metrics) -> set:
    return {m for m, n in seeds_per_method(res, suite, methods, metrics).items() if n <= 1}


def spread_note(methods, single: set, spread: str, single_text: str) -> str:
    """What the error bars show: `spread` over seeds; for methods of one seed `single_text`
    (all of them) or a mark on their labels (some of them)."""
    if methods and set(methods) <= single:
        return f"one seed: {single_text}"
    if single:
        return f"{spread}; {ONE_SEED_MARK} one seed: {single_text}"
    return spread


def _label(m, labels, single: set, methods) -> str:
    mark = ONE_SEED_MARK if m in single and not set(methods) <= single else ""
    return R.method_label(m, labels) + mark


def _bar_axis(ax, x, names, ylabel) -> None:
    ax.set_xticks(x, names, fontsize=9)
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def plot_infractions(res: R.Results, suite: str, out_base, methods=None, labels=None,
                     header=None) -> list[Path]:
    """Grouped bars: infractions per km per category per method, std over seeds."""
    methods = list(methods or res.methods(suite))
    mean, std = _stats(res, suite, methods, R.RATES)
    single = one_seed_methods(res, suite, methods, R.RATES)
    colors, hatches = _row_colors(methods), _row_hatches(methods)
    fig, (ax, ax_or) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [7, 1.4]})
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(EVENT_RATES))
    for i, m in enumerate(methods):
        off = (i - (len(methods) - 1) / 2) * width
        err = None if m in single else [std[m].get(k, np.nan) for k in EVENT_RATES]
        bars = ax.bar(x + off, [mean[m].get(k, np.nan) for k in EVENT_RATES], width, yerr=err, capsize=2,
                      color=colors[i], label=_label(m, labels, single, methods), error_kw={"elinewidth": 0.8})
        err_or = None if m in single else std[m].get("OR", np.nan)
        bars_or = ax_or.bar(off, mean[m].get("OR", np.nan), width, yerr=err_or, capsize=2, color=colors[i],
                            error_kw={"elinewidth": 0.8})
        _hatch([*bars, *bars_or], [hatches[i]] * (len(bars) + len(bars_or)))
    _bar_axis(ax, x, [NAMES[k] for k in EVENT_RATES], "infractions per km driven")
    _bar_axis(ax_or, [0], [NAMES["OR"]], "% of km driven off-route")
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, fontsize=9, ncol=min(len(methods), 5), loc="lower center",
               bbox_to_anchor=(0.5, -0.01), frameon=False)
    fig.suptitle(infractions_title(suite, methods, single), fontsize=11)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(methods) - 1) // 5), 1, 1))
    return save(fig, out_base, header)


def infractions_title(suite: str, methods, single: set) -> str:
    spread = spread_note(methods, single, "mean ± std over seeds", "no error bars")
    return f"{suite}: infractions per km ({spread})"


def scores_title(suite: str, methods, single: set, confidence: float) -> str:
    over = spread_note(methods, single, "over routes and seeds", "CIs over routes only")
    return f"{suite}: scores with {int(confidence * 100)}% bootstrap CIs ({over})"


def _intervals(res: R.Results, suite, m, k, confidence, n_resamples):
    if m in R.methods_with_routes(res, suite):
        _, lo, hi = R.bootstrap_ci(res.routes, suite, m, k, confidence=confidence, n_resamples=n_resamples)
        return lo, hi
    g = res.runs[(res.runs["suite"] == suite) & (res.runs["method"] == m)]
    return R.seed_ci(g[k], confidence=confidence, n_resamples=n_resamples)


def plot_scores(res: R.Results, suite: str, out_base, methods=None, labels=None, confidence=0.95,
                n_resamples=1000, header=None) -> list[Path]:
    """DS, RC, IS per method (horizontal bars) with bootstrap confidence intervals."""
    methods = list(methods or res.methods(suite))
    mean, _ = _stats(res, suite, methods, R.SCORES)
    single = one_seed_methods(res, suite, methods, R.SCORES)
    colors, hatches = _row_colors(methods), _row_hatches(methods)
    fig, axes = plt.subplots(1, 3, figsize=(11, 0.45 * len(methods) + 1.6), sharey=True)
    y = np.arange(len(methods))[::-1]
    for ax, k in zip(axes, R.SCORES, strict=True):
        vals = np.array([mean[m].get(k, np.nan) for m in methods], float)
        err = np.zeros((2, len(methods)))
        for i, m in enumerate(methods):
            lo, hi = _intervals(res, suite, m, k, confidence, n_resamples)
            if not (np.isnan(lo) or np.isnan(hi)):
                err[:, i] = [max(vals[i] - lo, 0), max(hi - vals[i], 0)]
        _hatch(ax.barh(y, vals, xerr=err, color=colors, capsize=3, error_kw={"elinewidth": 0.9}), hatches)
        xmax = 1.0 if k == "IS" else 100.0
        for yi, v, c in zip(y, vals, colors, strict=True):
            if not np.isnan(v):
                on_hatch = {"bbox": {"fc": "white", "ec": "none", "pad": 1.0}} if c == "white" else {}
                ax.text(0.015 * xmax, yi, f"{v:.2f}" if k == "IS" else f"{v:.1f}", fontsize=8, va="center",
                        ha="left", color="black" if c == "white" else "white", fontweight="bold", **on_hatch)
        ax.set_title({"DS": "Driving score ↑", "RC": "Route completion (%) ↑", "IS": "Infraction score ↑"}[k],
                     fontsize=10)
        ax.set_xlim(0, 1.0 if k == "IS" else 100.0)
        ax.grid(axis="x", alpha=0.3)
        ax.set_axisbelow(True)
    axes[0].set_yticks(y, [_label(m, labels, single, methods) for m in methods], fontsize=9)
    fig.suptitle(scores_title(suite, methods, single, confidence), fontsize=11)
    fig.tight_layout()
    return save(fig, out_base, header)


def weather_routes(res: R.Results, suite: str, method: str):
    """The per-route records of one method on a suite (ValueError when there are none)."""
    r = res.routes
    g = r[(r["suite"] == suite) & (r["method"] == method)] if len(r) else None
    if g is None or g.empty:
        raise ValueError(f"no per-route records for {method!r} on {suite!r}; "
                         "the weather plot needs run directories")
    return g


def _weather_grid(g):
    """(mean DS, distinct routes) frames weather x daylight, rows and columns in suite order."""
    rows, cols = list(dict.fromkeys(g["weather"])), list(dict.fromkeys(g["daylight"]))
    table = g.pivot_table(index="weather", columns="daylight", values="DS", aggfunc="mean").reindex(
        index=rows, columns=cols)
    counts = g.pivot_table(index="weather", columns="daylight", values="route_id", aggfunc="nunique").reindex(
        index=rows, columns=cols).fillna(0)
    return table, counts


def weather_note(g) -> str:
    """What a cell of the heatmap is. Every longest6 route has its own weather x daylight pair
    (ablate/sim/suites.py), as has every town05long route up to 36 routes: a cell is then a
    single route, and its weather cannot be told apart from the route. With more routes a
    longest6 cell holds routes of one map only."""
    cells = g.groupby(["weather", "daylight"]).agg(routes=("route_id", "nunique"),
                                                   maps=("map_name", "nunique"))
    most = int(cells["routes"].max())
    if most == 1:
        return "each cell is a single route: weather is confounded with the route"
    if int(cells["maps"].max()) == 1 and g["map_name"].nunique() > 1:
        return f"each cell holds up to {most} routes of one map: weather is confounded with the map"
    return f"each cell holds up to {most} routes"


def plot_weather(res: R.Results, suite: str, method: str, out_base, labels=None, header=None) -> list[Path]:
    """Heatmap of a method's DS by weather (rows) x daylight (columns)."""
    g = weather_routes(res, suite, method)
    table, counts = _weather_grid(g)
    seeds = int(g["seed"].nunique())
    fig, ax = plt.subplots(figsize=(max(1.3 * table.shape[1] + 2.5, 5.5), 0.7 * table.shape[0] + 1.5))
    im = ax.imshow(table.to_numpy(float), cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for i in range(table.shape[0]):
        for j in range(table.shape[1]):
            v = table.iat[i, j]
            if not np.isnan(v):
                n = int(counts.iat[i, j])
                ax.text(j, i, f"{v:.0f}\n({n} route{'s' if n > 1 else ''})", ha="center", va="center",
                        fontsize=8, color="white" if v < 60 else "black")
    ax.set_xticks(range(table.shape[1]), table.columns, fontsize=9)
    ax.set_yticks(range(table.shape[0]), table.index, fontsize=9)
    ax.set_xlabel("daylight")
    ax.set_ylabel("weather")
    fig.colorbar(im, ax=ax, label="driving score")
    ax.set_title(f"{R.method_label(method, labels)} on {suite}: DS by weather x daylight, mean over "
                 f"{'one seed' if seeds <= 1 else f'{seeds} seeds'}\n({weather_note(g)})", fontsize=10)
    fig.tight_layout()
    return save(fig, out_base, header)


def plot_robustness(sources, suite: str, out_base, methods=None, labels=None, n_resamples=1000,
                    header=None, allow_mixed=False) -> list[Path]:
    """Grouped bars: DS per corruption column per method, seed-aware 95% intervals."""
    from ablate import summary as S
    res, columns = S.robustness_results(sources, allow_mixed)
    if len(columns) == 1:
        raise ValueError(f"no corrupted evaluations in {', '.join(map(str, sources))}")
    frame = S.robustness_frame(res, columns, suite, rows=methods, n_resamples=n_resamples)
    fig, ax = plt.subplots(figsize=(1.6 * len(columns) + 3, 4.2))
    width = 0.8 / max(len(frame.index), 1)
    x = np.arange(len(columns))
    hatches = _row_hatches(frame.index)
    for i, (m, color) in enumerate(zip(frame.index, _row_colors(frame.index), strict=True)):
        vals = np.array([frame.at[m, c] for c in columns], float)
        lo = np.array([frame.at[m, f"{c}_lo"] for c in columns], float)
        hi = np.array([frame.at[m, f"{c}_hi"] for c in columns], float)
        err = np.nan_to_num(np.stack([vals - lo, hi - vals]).clip(min=0))
        bars = ax.bar(x + (i - (len(frame.index) - 1) / 2) * width, vals, width, yerr=err, capsize=2,
                      color=color, label=R.method_label(m, labels), error_kw={"elinewidth": 0.8})
        _hatch(bars, [hatches[i]] * len(bars))
    _bar_axis(ax, x, [c.replace(":", "\n", 1).replace(" + ", "\n+ ") for c in columns], "driving score")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=min(len(frame.index), 4))
    ax.set_title(f"{suite}: DS under sensor corruption, mean over seeds with seed-aware 95% intervals",
                 fontsize=10)
    fig.tight_layout()
    return save(fig, out_base, header)


def _is_reference(mid: str) -> bool:
    """An expert evaluation (full or sensor-limited): a reference row, not a method."""
    return R.split_evaluation(mid)[0] == R.EXPERT


def plot_abilities(res: R.Results, suite: str, out_base, methods=None, labels=None, n_resamples=1000,
                   header=None) -> list[Path]:
    """One panel per ability: success rate (%) per method, seed-aware 95% intervals, n below."""
    from ablate import summary as S
    from ablate.sim.scoring import ABILITIES, ABILITY_NAMES
    frame = S.ability_frame(res, suite, methods, n_resamples=n_resamples)
    rows = list(frame.index)
    colors, hatches = _row_colors(rows), _row_hatches(rows)
    fig, axes = plt.subplots(1, len(ABILITIES), figsize=(2.1 * len(ABILITIES) + 1, 3.6), sharey=True)
    x = np.arange(len(rows))
    for ax, a in zip(axes, ABILITIES, strict=True):
        vals = frame[a].to_numpy(float)
        err = np.nan_to_num(np.stack([vals - frame[f"{a}_lo"].to_numpy(float),
                                      frame[f"{a}_hi"].to_numpy(float) - vals]).clip(min=0))
        bars = ax.bar(x, np.nan_to_num(vals), 0.8, yerr=err, capsize=2, color=colors,
                      error_kw={"elinewidth": 0.8})
        _hatch(bars, hatches)
        for b, n in zip(bars, frame[f"{a}_n"], strict=True):
            ax.text(b.get_x() + b.get_width() / 2, 1.5, f"n={int(n)}" if n else "–", ha="center", fontsize=6,
                    rotation=90, va="bottom")
        ax.set_title(ABILITY_NAMES[a], fontsize=9)
        ax.set_xticks([])
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
    axes[0].set_ylabel("scenario success rate (%)")
    handles = [plt.Rectangle((0, 0), 1, 1, fc=c, hatch=h, ec="black" if h else c)
               for c, h in zip(colors, hatches, strict=True)]
    fig.legend(handles, [R.method_label(m, labels) for m in rows], fontsize=8, ncol=min(len(rows), 5),
               loc="lower center", bbox_to_anchor=(0.5, -0.02), frameon=False)
    fig.suptitle(f"{suite}: ability profile, success rate pooled over seeds with seed-aware 95% intervals "
                 "(hatched: expert references)", fontsize=10)
    fig.tight_layout(rect=(0, 0.08 + 0.05 * ((len(rows) - 1) // 5), 1, 1))
    return save(fig, out_base, header)


#: One colour per route ending (ablate.sim.scoring.ENDINGS): completed green, a deviation amber,
#: the contacts in reds, standing elsewhere grey.
ENDING_COLORS = {"completed": "#4daf4a", "deviated": "#ff9f1c", "at_static": "#8c1c13",
                 "at_vehicle": "#d7301f", "at_pedestrian": "#fc8d59", "no_contact": "#bdbdbd",
                 "error": "black"}


def plot_endings(res: R.Results, suite: str, out_base, methods=None, labels=None, header=None) -> list[Path]:
    """One stacked bar per method: the % of its routes by how they end (`ablate table --endings`)."""
    from ablate import summary as S
    from ablate.sim.scoring import ENDING_NAMES, ENDINGS, PINNED_M
    frame = S.ending_frame(res, suite, methods)
    rows = list(frame.index)[::-1]                      # the first method on top
    fig, ax = plt.subplots(figsize=(9, 0.38 * len(rows) + 1.6))
    left = np.zeros(len(rows))
    for e in ENDINGS:
        share = frame.loc[rows, e].to_numpy(float)
        if share.any():
            ax.barh(np.arange(len(rows)), share, left=left, color=ENDING_COLORS[e], label=ENDING_NAMES[e])
            left += share
    ax.set_yticks(np.arange(len(rows)), [R.method_label(m, labels) for m in rows], fontsize=9)
    ax.set_xlim(0, 100)
    ax.set_xlabel("% of routes (pooled over seeds)")
    ax.legend(fontsize=8, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.suptitle(f"{suite}: how the routes end (a time-out or Block within {PINNED_M:g} m of a collision "
                 "ends beside what the ego hit)", fontsize=10, y=0.995)
    fig.tight_layout()
    return save(fig, out_base, header)


def learning_runs(res: R.Results) -> dict:
    """method -> [(seed, run directory)] of the runs read that have a curves.csv."""
    out: dict = {}
    rows = res.runs.drop_duplicates("run") if not res.runs.empty else res.runs
    for _, r in rows.iterrows():
        d = Path(str(r.get("source", "")))
        if (d / "curves.csv").is_file():
            out.setdefault(r["method"], []).append((r["seed"], d))
    return out


def read_curves(run_dir: Path):
    """(epochs, train losses, val losses (NaN where none), the kept epoch or None) of a run."""
    import csv
    import json
    with open(Path(run_dir) / "curves.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    num = lambda v: float(v) if v not in ("", None) else np.nan      # noqa: E731
    epochs = np.array([int(r["epoch"]) for r in rows])
    kept = None
    for name, key in (("best.json", "epoch"), ("checkpoint.json", "best_epoch")):
        p = Path(run_dir) / name
        if kept is None and p.is_file():
            kept = json.loads(p.read_text()).get(key)
    return (epochs, np.array([num(r["train_loss"]) for r in rows]),
            np.array([num(r["val_loss"]) for r in rows]), kept)


def plot_learning(runs: list, out_base, title: str, header=None) -> list[Path]:
    """Training (dashed) and validation (solid) L1 per epoch of each (seed, run dir), one colour
    per seed; the kept epoch is a ring on the validation curve."""
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for i, ((seed, d), c) in enumerate(zip(sorted(runs, key=lambda x: str(x[0])), _colors(len(runs)))):
        ep, tr, va, kept = read_curves(d)
        ax.plot(ep, tr, "--", color=c, label=f"seed {seed} train")
        if np.isfinite(va).any():
            ax.plot(ep, va, "-o", color=c, ms=3, label=f"seed {seed} val")
        if kept in set(ep.tolist()):
            k = int(np.flatnonzero(ep == kept)[0])
            y = va[k] if np.isfinite(va[k]) else tr[k]
            ax.plot([kept], [y], "o", mfc="none", mec="k", ms=10, label=None if i else "kept epoch")
    ax.set_xlabel("epoch")
    ax.set_ylabel("L1 waypoint loss (eq. 2)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save(fig, out_base, header)


DATASIZE_FIELD = "world.train_routes"


def datasize_groups(methods) -> dict:
    """{method id without its world.train_routes part: [(routes, method id), ...] by size}: the
    methods that differ only in the number of training routes, at two sizes or more."""
    groups: dict = {}
    for m in methods:
        parts = m.split(",")
        size = [p for p in parts if p.startswith(DATASIZE_FIELD + "=")]
        if size:
            base = ",".join(p for p in parts if p not in size)
            groups.setdefault(base, []).append((int(float(size[0].partition("=")[2])), m))
    return {b: sorted(v) for b, v in groups.items() if len(v) >= 2}


def plot_datasize(res: R.Results, suite: str, out_base, methods=None, labels=None, confidence=0.95,
                  n_resamples=1000, header=None) -> list[Path]:
    """The learning curve over data: closed-loop DS against the training routes, one line per
    method, each seed's DS a dot, the seed-aware bootstrap interval a bar."""
    groups = datasize_groups(methods or res.methods(suite))
    if not groups:
        raise ValueError(f"no methods that differ only in {DATASIZE_FIELD}: the data-size curve needs "
                         f"runs trained with --set {DATASIZE_FIELD}=N at two sizes or more")
    runs = res.runs[res.runs["suite"] == suite]
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for (base, points), c in zip(groups.items(), _colors(len(groups)), strict=True):
        sizes = np.array([n for n, _ in points], float)
        seeds = [runs[runs["method"] == m]["DS"].to_numpy(float) for _, m in points]
        cis = np.array([_intervals(res, suite, m, "DS", confidence, n_resamples) for _, m in points], float)
        means = np.array([s.mean() for s in seeds])
        ax.errorbar(sizes, means, yerr=[np.maximum(means - cis[:, 0], 0), np.maximum(cis[:, 1] - means, 0)],
                    color=c, marker="o", capsize=3, label=R.method_label(base, labels))
        for n, s in zip(sizes, seeds, strict=True):
            ax.plot(np.full(len(s), n), s, ".", color=c, alpha=0.5)
    ticks = sorted({n for pts in groups.values() for n, _ in pts})
    ax.set_xscale("log", base=2)
    ax.set_xticks(ticks, [str(n) for n in ticks])
    ax.set_xlabel("training routes")
    ax.set_ylabel("driving score")
    ax.set_title(f"{suite}: DS against training data (bars: {confidence:.0%} seed-aware CI; dots: seeds)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, out_base, header)


def _learning(res, out, labels, header) -> list[Path]:
    written = []
    for method, runs in learning_runs(res).items():
        safe = str(method).replace(",", "_").replace("=", "-")
        title = f"learning curves: {labels.get(method, method)}"
        written += plot_learning(runs, out / f"learning_{safe}", title, header)
    return written


def add_arguments(parser) -> None:
    add_source_arguments(parser, "results dirs / run dirs, summary .csv, CARLA .json")
    parser.add_argument("--kind", default="all",
                        choices=("all", "infractions", "scores", "weather", "robustness", "abilities",
                                 "endings", "learning", "datasize"),
                        help="robustness: DS per corruption from the runs' corrupted evaluations; "
                             "abilities: success rate per ability from the scenario outcomes of the route "
                             "records (with all: each drawn when there are any); endings: how the routes "
                             "end, from the route records; datasize: DS against "
                             "world.train_routes, for methods run at two sizes or more")
    parser.add_argument("--suite", default="longest6")
    parser.add_argument("--method", default="spatial", help="method of the weather plot (default: spatial)")
    parser.add_argument("--rows", default=None, help="';'-separated methods in order (default: all)")
    parser.add_argument("--label", action="append", default=[], metavar="METHOD=LABEL")
    parser.add_argument("--out-dir", default=None,
                        help="output directory (default: SOURCE/plots for one results directory, the "
                             "directory of a single file source, else the current directory)")
    parser.add_argument("--n-resamples", type=int, default=1000)


def _plots(res, args, labels, header) -> list[Path]:
    """The figures --kind asks for; with --kind all a missing weather plot is skipped with a note."""
    methods = [R.canonical_method(x.strip()) for x in args.rows.split(";")] if args.rows else None
    out, suite, written = out_dir(args.sources, args.out_dir), args.suite, []
    if args.kind in ("all", "infractions"):
        written += plot_infractions(res, suite, out / f"infractions_{suite}", methods, labels, header=header)
    if args.kind in ("all", "scores"):
        written += plot_scores(res, suite, out / f"scores_{suite}", methods, labels,
                               n_resamples=args.n_resamples, header=header)
    if args.kind in ("all", "weather"):
        m = R.canonical_method(args.method)
        safe = m.replace(",", "_").replace("=", "-")
        try:
            written += plot_weather(res, suite, m, out / f"weather_{suite}_{safe}", labels, header=header)
        except ValueError as e:
            if args.kind == "weather":
                raise
            print(f"ablate plot: skipping the weather plot: {e}", file=sys.stderr)
    if args.kind in ("all", "robustness"):
        written += _robustness(args, methods, labels, header, out)
    if args.kind in ("all", "abilities"):
        try:
            written += plot_abilities(res, suite, out / f"abilities_{suite}", methods, labels,
                                      args.n_resamples, header)
        except ValueError as e:
            if args.kind == "abilities":
                raise
            print(f"ablate plot: skipping the abilities plot: {e}", file=sys.stderr)
    if args.kind in ("all", "endings"):
        try:
            written += plot_endings(res, suite, out / f"endings_{suite}", methods, labels, header)
        except ValueError as e:
            if args.kind == "endings":
                raise
            print(f"ablate plot: skipping the endings plot: {e}", file=sys.stderr)
    if args.kind in ("all", "learning"):
        written += _learning(res, out, labels or {}, header)
    # with all, drawn only where runs differ in size: most sources have one size
    if args.kind == "datasize" or (args.kind == "all" and datasize_groups(methods or res.methods(suite))):
        written += plot_datasize(res, suite, out / f"datasize_{suite}", methods, labels,
                                 n_resamples=args.n_resamples, header=header)
    return written


def _robustness(args, methods, labels, header, out) -> list[Path]:
    """The robustness figure; with --kind all, skipped with a note when nothing is corrupted."""
    try:
        return plot_robustness(args.sources, args.suite, out / f"robustness_{args.suite}", methods, labels,
                               args.n_resamples, header, args.allow_mixed)
    except ValueError as e:
        if args.kind == "robustness":
            raise
        print(f"ablate plot: skipping the robustness plot: {e}", file=sys.stderr)
        return []


def out_dir(sources, given=None) -> Path:
    """--out-dir, else next to the results read: `<source>/plots` for one results or run
    directory, `<its directory>/plots` for one CSV or CARLA file, the current directory for
    several sources. Never paper_tables/ unless asked for."""
    if given:
        return Path(given)
    if len(sources) != 1:
        return Path(".")
    p = R.parse_source(sources[0])[1]
    return (p if p.is_dir() else p.parent) / "plots"


def _plot(args) -> int:
    args.sources = default_sources(args.sources, "plot")
    res = R.load_sources(args.sources, suite=args.suite, allow_mixed=args.allow_mixed)
    if res.runs.empty or args.suite not in set(res.runs["suite"]):
        raise ValueError(f"no results for suite {args.suite!r} in {', '.join(map(str, args.sources))}")
    warn("plot", res.warnings)
    for p in _plots(res, args, parse_labels(args.label), header_line(args._argv)):
        print(p)
    return 0


def main(args) -> int:
    return run_command("plot", lambda: _plot(args))
