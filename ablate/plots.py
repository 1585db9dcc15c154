"""`ablate plot`: infraction breakdowns and score plots from results (matplotlib, Agg).

* ``infractions`` — per-km rate of every infraction category per method (grouped bars,
  error bars = std over seeds); OR sits in its own panel because it is a percentage of the
  driven distance, not an event count.
* ``scores`` — DS, RC and IS per method with 95% bootstrap CIs (over routes and seeds where
  per-route records exist, else over seeds).
* ``weather`` — a method's DS by weather x daylight (mean over the routes of each cell and
  over seeds), annotated.

Every figure is written as PNG and PDF.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ablate import results as R  # noqa: E402
from ablate.report import header_line, parse_labels  # noqa: E402

EVENT_RATES = ("Ped", "Veh", "Stat", "Red", "Dev", "TO", "Block")
NAMES = {"Ped": "Pedestrian\ncollisions", "Veh": "Vehicle\ncollisions", "Stat": "Static\ncollisions",
         "Red": "Red lights", "Dev": "Route\ndeviations", "TO": "Timeouts", "Block": "Blocked",
         "OR": "Off-route"}


def save(fig, out_base, header: str | None = None) -> list[Path]:
    """PNG and PDF of fig; `header` (command and git revision) goes into each file's metadata."""
    out_base = Path(out_base)
    out_base.parent.mkdir(parents=True, exist_ok=True)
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


def _stats(res: R.Results, suite, methods, metrics):
    summ = R.summarize(res.runs, suite, metrics)
    mean = {m: {} for m in methods}
    std = {m: {} for m in methods}
    for _, row in summ.iterrows():
        if row["method"] in mean:
            mean[row["method"]][row["metric"]] = row["mean"]
            std[row["method"]][row["metric"]] = row["std"]       # NaN (one seed): no error bar
    return mean, std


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
    colors = _colors(len(methods))
    fig, (ax, ax_or) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [7, 1.4]})
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(EVENT_RATES))
    for i, m in enumerate(methods):
        off = (i - (len(methods) - 1) / 2) * width
        ax.bar(x + off, [mean[m].get(k, np.nan) for k in EVENT_RATES], width,
               yerr=[std[m].get(k, np.nan) for k in EVENT_RATES], capsize=2, color=colors[i],
               label=R.method_label(m, labels), error_kw={"elinewidth": 0.8})
        ax_or.bar(off, mean[m].get("OR", np.nan), width, yerr=std[m].get("OR", np.nan), capsize=2,
                  color=colors[i], error_kw={"elinewidth": 0.8})
    _bar_axis(ax, x, [NAMES[k] for k in EVENT_RATES], "infractions per km driven")
    _bar_axis(ax_or, [0], [NAMES["OR"]], "% of km driven off-route")
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, fontsize=9, ncol=min(len(methods), 5), loc="lower center",
               bbox_to_anchor=(0.5, -0.01), frameon=False)
    n = int(res.runs[res.runs["suite"] == suite].groupby("method").size().max() or 1)
    fig.suptitle(f"{suite}: infractions per km (mean ± std over {'seeds' if n > 1 else 'one seed'})",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.06 + 0.04 * ((len(methods) - 1) // 5), 1, 1))
    return save(fig, out_base, header)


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
    colors = _colors(len(methods))
    fig, axes = plt.subplots(1, 3, figsize=(11, 0.45 * len(methods) + 1.6), sharey=True)
    y = np.arange(len(methods))[::-1]
    for ax, k in zip(axes, R.SCORES):
        vals = np.array([mean[m].get(k, np.nan) for m in methods], float)
        err = np.zeros((2, len(methods)))
        for i, m in enumerate(methods):
            lo, hi = _intervals(res, suite, m, k, confidence, n_resamples)
            if not (np.isnan(lo) or np.isnan(hi)):
                err[:, i] = [max(vals[i] - lo, 0), max(hi - vals[i], 0)]
        ax.barh(y, vals, xerr=err, color=colors, capsize=3, error_kw={"elinewidth": 0.9})
        xmax = 1.0 if k == "IS" else 100.0
        for yi, v in zip(y, vals):
            if not np.isnan(v):
                ax.text(0.015 * xmax, yi, f"{v:.2f}" if k == "IS" else f"{v:.1f}", fontsize=8, va="center",
                        ha="left", color="white", fontweight="bold")
        ax.set_title({"DS": "Driving score ↑", "RC": "Route completion (%) ↑", "IS": "Infraction score ↑"}[k],
                     fontsize=10)
        ax.set_xlim(0, 1.0 if k == "IS" else 100.0)
        ax.grid(axis="x", alpha=0.3)
        ax.set_axisbelow(True)
    axes[0].set_yticks(y, [R.method_label(m, labels) for m in methods], fontsize=9)
    fig.suptitle(f"{suite}: scores with {int(confidence * 100)}% bootstrap CIs", fontsize=11)
    fig.tight_layout()
    return save(fig, out_base, header)


def _weather_grid(res: R.Results, suite: str, method: str):
    """(mean DS, route count) frames weather x daylight, rows and columns in suite order."""
    r = res.routes
    g = r[(r["suite"] == suite) & (r["method"] == method)] if len(r) else None
    if g is None or g.empty:
        raise ValueError(f"no per-route records for {method!r} on {suite!r}; "
                         "the weather plot needs run directories")
    rows, cols = list(dict.fromkeys(g["weather"])), list(dict.fromkeys(g["daylight"]))
    table = g.pivot_table(index="weather", columns="daylight", values="DS", aggfunc="mean").reindex(
        index=rows, columns=cols)
    counts = g.pivot_table(index="weather", columns="daylight", values="DS", aggfunc="count").reindex(
        index=rows, columns=cols).fillna(0)
    return table, counts


def plot_weather(res: R.Results, suite: str, method: str, out_base, labels=None, header=None) -> list[Path]:
    """Heatmap of a method's DS by weather (rows) x daylight (columns)."""
    table, counts = _weather_grid(res, suite, method)
    fig, ax = plt.subplots(figsize=(max(1.3 * table.shape[1] + 2.5, 5.5), 0.7 * table.shape[0] + 1.5))
    im = ax.imshow(table.to_numpy(float), cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for i in range(table.shape[0]):
        for j in range(table.shape[1]):
            v = table.iat[i, j]
            if not np.isnan(v):
                ax.text(j, i, f"{v:.0f}\n(n={int(counts.iat[i, j])})", ha="center", va="center", fontsize=8,
                        color="white" if v < 60 else "black")
    ax.set_xticks(range(table.shape[1]), table.columns, fontsize=9)
    ax.set_yticks(range(table.shape[0]), table.index, fontsize=9)
    ax.set_xlabel("daylight")
    ax.set_ylabel("weather")
    fig.colorbar(im, ax=ax, label="driving score")
    ax.set_title(f"{R.method_label(method, labels)} on {suite}: DS by weather x daylight", fontsize=10)
    fig.tight_layout()
    return save(fig, out_base, header)


def add_arguments(parser) -> None:
    parser.add_argument("sources", nargs="*", default=["results"],
                        help="results dirs / run dirs, summary .csv, CARLA .json (default: results)")
    parser.add_argument("--kind", default="all", choices=("all", "infractions", "scores", "weather"))
    parser.add_argument("--suite", default="longest6")
    parser.add_argument("--method", default="spatial", help="method of the weather plot (default: spatial)")
    parser.add_argument("--rows", default=None, help="';'-separated methods in order (default: all)")
    parser.add_argument("--label", action="append", default=[], metavar="METHOD=LABEL")
    parser.add_argument("--out-dir", default="paper_tables", help="output directory (default: paper_tables)")
    parser.add_argument("--n-resamples", type=int, default=1000)


def _plots(res, args, labels, header) -> list[Path]:
    """The figures --kind asks for; with --kind all a missing weather plot is skipped with a note."""
    methods = [R.canonical_method(x.strip()) for x in args.rows.split(";")] if args.rows else None
    out, suite, written = Path(args.out_dir), args.suite, []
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
    return written


def main(args) -> int:
    try:
        res = R.load_sources(args.sources, suite=args.suite)
        if res.runs.empty or args.suite not in set(res.runs["suite"]):
            raise ValueError(f"no results for suite {args.suite!r} in {', '.join(args.sources)}")
        written = _plots(res, args, parse_labels(args.label), header_line(args._argv))
    except ValueError as e:
        print(f"ablate plot: error: {e}", file=sys.stderr)
        return 2
    for p in written:
        print(p)
    return 0
