"""`ablate table`: the paper's Table I (Longest6) and Table II (Town05 Long) from results.

The LaTeX copies the paper's layout: ``c|ccc|cccccccc`` (Table I, in ``table*``) or ``c|ccc``
(Table II, in ``table``), bold column heads with arrows, ``\\hline`` under the head, the
baselines (the fusions of role "baseline" in ``fusions.registry``, in table order) above a
separating ``\\hline``, the proposed method, its ablations and the controls below it, a
closing ``\\hline``; the best value of each column in ``\\bfseries`` (ties all bold; highest
for DS/RC/IS, lowest for the infractions), compared at the printed precision.

Sources: results directories, summary CSVs, CARLA leaderboard JSON (see ablate.results).

`--robustness`: DS per corruption per method instead (`robustness_table`): the clean column
is each run's own evaluation, every other column the run's `<run>/eval/<settings>/`
evaluations whose settings differ from the run's only by `eval.corrupt` (ablate/corrupt.py,
docs/robustness.md); each cell is the mean over seeds with the seed-aware interval of
`ablate.stats.method_ci` (seeds, routes, repeats) and its difference from the clean column.

`--abilities`: per method, the success rate of the scenario instances of each ability (the
families grouped as in docs/benchmark.md, "Abilities"), pooled over seeds (passed / attempted),
with the same seed-aware interval and the number of attempted instances (`abilities_table`).

`--endings`: per method, the % of its routes (pooled over seeds) by how they end: completed,
deviated, a time-out or Block within `PINNED_M` of a collision (by what the last such one hit),
one elsewhere, an agent error (`ablate.sim.scoring.route_ending`; `endings_table`).

`--ds-loss`: per method, its mean DS and the DS points each factor of the score costs it, the
route held otherwise: each penalised infraction, off-route driving and the unfinished route
(`ablate.sim.scoring.ds_losses`; `ds_loss_table`).
"""

from __future__ import annotations

import io
import math
import sys
from pathlib import Path

import pandas as pd

from ablate import results as R
from ablate import stats as S
from ablate.files import ensure_dir, write_text_atomic
from ablate.summary import (CLEAN, ability_frame, ending_frame, loss_frame, robustness_frame,
                            robustness_results)
from ablate.report import add_source_arguments, default_sources, header_line, parse_labels, run_command, warn
from ablate.sim.scoring import ABILITIES, ABILITY_NAMES, ENDING_NAMES, ENDINGS, LOSS_NAMES, LOSSES, PINNED_M
from fusions.registry import list_fusions

CAPTIONS = {"longest6": "Longest6 Benchmark Results", "town05long": "Town05 Long Benchmark Results"}
TEX_LABELS = {"longest6": "tab:1", "town05long": "tab:2"}
FULL = R.METRICS                      # Table I
SCORES_ONLY = R.SCORES                # Table II
ARROW_TEX = {True: "$\\uparrow$", False: "$\\downarrow$"}
ARROW_MD = {True: "↑", False: "↓"}


def columns_for(suite: str, columns: str = "auto") -> tuple[str, ...]:
    if columns == "full" or (columns == "auto" and suite == "longest6"):
        return FULL
    if columns in ("scores", "auto"):
        return SCORES_ONLY
    raise ValueError(f"unknown column set {columns!r} (known: auto, full, scores)")


def tex_escape(s: str) -> str:
    rep = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
           "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}
    return "".join(rep.get(c, c) for c in str(s))


def _isnan(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def best_rows(frame: pd.DataFrame, metric: str, digits: int) -> set:
    """Methods whose printed mean is the best of the column (all of them on a tie); none when
    fewer than two rows have a value."""
    vals = {m: float(f"{float(v):.{digits}f}") for m, v in frame[metric].items() if not _isnan(float(v))}
    if len(vals) < 2:      # nothing to compare against
        return set()
    best = max(vals.values()) if R.HIGHER_IS_BETTER[metric] else min(vals.values())
    return {m for m, v in vals.items() if v == best}


ONE_SEED_TEX = "$^\\dagger$"
ONE_SEED_MD = "†"
ONE_SEED_NOTE = "one seed: no seed variance"


def one_seed_rows(frame: pd.DataFrame) -> set:
    """Methods whose numbers come from a single known training seed (flagged with a dagger and
    a footnote); rows without a seed (numbers copied from a paper) are not flagged."""
    if "n_seeds" not in frame:
        return set()
    return {m for m, n in frame["n_seeds"].items() if n == 1}


def resolve_stat(frame: pd.DataFrame, stat: str, metrics) -> str:
    if stat != "auto":
        return stat
    n = max((frame[f"{k}_n"].max() for k in metrics), default=1)
    return "std" if n > 1 else "mean"


def _cell(frame, m, k, stat, digits, md: bool) -> str:
    v = frame.at[m, k]
    text = R.fmt(float(v), digits)
    if stat == "std":
        sd = frame.at[m, f"{k}_std"]
        if not _isnan(float(sd)):
            text += f" ± {R.fmt(float(sd), digits)}" if md else f" $\\pm$ {R.fmt(float(sd), digits)}"
    elif stat == "ci":
        lo, hi = frame.at[m, f"{k}_lo"], frame.at[m, f"{k}_hi"]
        if not (_isnan(float(lo)) or _isnan(float(hi))):
            iv = f"[{R.fmt(float(lo), digits)}, {R.fmt(float(hi), digits)}]"
            text += f" {iv}" if md else f" {{\\scriptsize {iv}}}"
    return text


def split_rows(methods, baselines=None) -> tuple[list, list]:
    """(rows above the separating line, rows below): the baselines (default: the fusions of
    role "baseline" in fusions.registry), then the rest, each in the given order."""
    base = set(baselines) if baselines is not None else set(list_fusions("baseline"))

    def above(m):
        return m in base or R.split_evaluation(m)[0] in base
    return [m for m in methods if above(m)], [m for m in methods if not above(m)]


def _tex_caption(suite: str) -> str:
    return CAPTIONS.get(suite, tex_escape(suite) + " Results")


def render_latex(frame: pd.DataFrame, suite: str, *, columns="auto", stat="mean", digits=2, labels=None,
                 caption=None, tex_label=None, baselines=None, header_comment=None) -> str:
    """LaTeX of Table I / II for the rows of ``frame`` (index = method ids, in order)."""
    metrics = columns_for(suite, columns)
    stat = resolve_stat(frame, stat, metrics)
    full = len(metrics) > 3
    env = "table*" if full else "table"
    spec = "c|ccc|" + "c" * (len(metrics) - 3) if full else "c|ccc"
    bold = {k: best_rows(frame, k, digits) for k in metrics}
    head = " & ".join(["\\textbf{Method}"] + [f"\\textbf{{{k} {ARROW_TEX[R.HIGHER_IS_BETTER[k]]}}}"
                                                for k in metrics])
    above, below = split_rows(list(frame.index), baselines)

    flagged = one_seed_rows(frame)

    def row(m):
        cells = [tex_escape(R.method_label(m, labels)) + (ONE_SEED_TEX if m in flagged else "")]
        for k in metrics:
            c = _cell(frame, m, k, stat, digits, md=False)
            cells.append(("\\bfseries " + c) if m in bold[k] else c)
        return " & ".join(cells) + " \\\\"

    lines = []
    if header_comment:
        lines += [f"% {line}" for line in header_comment.splitlines()]
    lines += [f"\\begin{{{env}}}[htbp]",
              f"\\caption{{{caption if caption is not None else _tex_caption(suite)}}}",
              "\\begin{center}",
              f"\\begin{{tabular}}{{{spec}}}",
              head + " \\\\ \\hline"]
    lines += [row(m) for m in above]
    if above and below:
        lines.append("\\hline")
    lines += [row(m) for m in below]
    lines += ["\\hline",
              "\\end{tabular}"]
    if flagged:
        lines.append(f"\\par\\smallskip{{\\footnotesize {ONE_SEED_TEX} {ONE_SEED_NOTE}}}")
    lines += [f"\\label{{{tex_label or TEX_LABELS.get(suite, 'tab:' + suite)}}}",
              "\\end{center}",
              f"\\end{{{env}}}"]
    return "\n".join(lines) + "\n"


def render_markdown(frame: pd.DataFrame, suite: str, *, columns="auto", stat="mean", digits=2, labels=None,
                    caption=None, baselines=None, header_comment=None) -> str:
    """The same table as GitHub Markdown (bold with **; baselines first)."""
    metrics = columns_for(suite, columns)
    stat = resolve_stat(frame, stat, metrics)
    bold = {k: best_rows(frame, k, digits) for k in metrics}
    above, below = split_rows(list(frame.index), baselines)
    lines = []
    if header_comment:
        lines += [f"<!-- {line} -->" for line in header_comment.splitlines()]
    if caption is None:
        caption = CAPTIONS.get(suite, f"{suite} results")
    if caption:
        lines += [f"**{caption}**", ""]
    lines.append("| Method | " + " | ".join(f"{k} {ARROW_MD[R.HIGHER_IS_BETTER[k]]}" for k in metrics) + " |")
    lines.append("|:--|" + "|".join("--:" for _ in metrics) + "|")
    flagged = one_seed_rows(frame)
    for m in above + below:
        cells = [R.method_label(m, labels).replace("|", "\\|") + (ONE_SEED_MD if m in flagged else "")]
        for k in metrics:
            c = _cell(frame, m, k, stat, digits, md=True)
            cells.append(f"**{c}**" if m in bold[k] else c)
        lines.append("| " + " | ".join(cells) + " |")
    if flagged:
        lines += ["", f"{ONE_SEED_MD} {ONE_SEED_NOTE}"]
    return "\n".join(lines) + "\n"


def make_table(sources, suite="longest6", *, fmt="latex", rows=None, labels=None, stat="auto", columns="auto",
               digits=2, caption=None, tex_label=None, baselines=None, confidence=0.95, n_resamples=2000,
               header_comment=None, allow_mixed=False, warnings=None) -> str:
    """Load sources and render the table as a string (the API behind `ablate table`). With
    `allow_mixed`, what was pooled across code or data revisions is appended to `warnings`."""
    res = R.load_sources(sources, suite=suite, allow_mixed=allow_mixed)
    if warnings is not None:
        warnings += res.warnings
    if res.runs.empty or suite not in set(res.runs["suite"]):
        have = ", ".join(res.suites()) if len(res.runs) else "none"
        raise ValueError(f"no results for suite {suite!r} in {', '.join(map(str, sources))} (suites: {have})")
    metrics = columns_for(suite, columns)
    if rows:   # rows may be given by method id or by their printed label
        by_label = {R.method_label(m, labels): m for m in res.methods(suite)}
        rows = [r if r in set(res.methods(suite)) else by_label.get(r, r) for r in rows]
    frame = R.table_frame(res, suite, rows, ci=(stat == "ci"), confidence=confidence,
                          n_resamples=n_resamples, metrics=metrics)
    kw = dict(columns=columns, stat=stat, digits=digits, labels=labels, caption=caption,
              baselines=baselines, header_comment=header_comment)
    if fmt == "markdown":
        return render_markdown(frame, suite, **kw)
    return render_latex(frame, suite, tex_label=tex_label, **kw)


# --------------------------------------------------------------------------- robustness
def _robust_cell(frame, m, col, digits, md: bool) -> str:
    v = frame.at[m, col]
    if _isnan(float(v)):
        return "–" if md else "--"
    text = R.fmt(float(v), digits)
    lo, hi = float(frame.at[m, f"{col}_lo"]), float(frame.at[m, f"{col}_hi"])
    if not (_isnan(lo) or _isnan(hi)):
        iv = f"[{R.fmt(lo, digits)}, {R.fmt(hi, digits)}]"
        text += f" {iv}" if md else f" {{\\scriptsize {iv}}}"
    if col != CLEAN and not _isnan(float(frame.at[m, CLEAN])):
        text += f" ({float(v) - float(frame.at[m, CLEAN]):+.{digits}f})"
    if frame.at[m, f"{col}_n"] == 1:
        text += ONE_SEED_MD if md else ONE_SEED_TEX
    return text


def render_robustness(frame: pd.DataFrame, columns: list, suite: str, *, fmt="markdown", metric="DS",
                      digits=1, labels=None, header_comment=None) -> str:
    """Markdown or LaTeX of the robustness table (cells: mean [interval] (difference from clean))."""
    flagged = any(frame.at[m, f"{c}_n"] == 1 for m in frame.index for c in columns)
    note = f"{metric} on {suite}, mean over seeds [95% seed-aware interval] (difference from clean)"
    md = fmt == "markdown"
    body = [[R.method_label(m, labels) if md else tex_escape(R.method_label(m, labels))]
            + [_robust_cell(frame, m, c, digits, md) for c in columns] for m in frame.index]
    render = _robust_markdown if md else _robust_latex
    return render(columns, body, note, flagged, header_comment)


def _robust_markdown(columns, body, note, flagged, header_comment, title="Robustness") -> str:
    lines = [f"<!-- {line} -->" for line in (header_comment or "").splitlines()]
    lines += [f"**{title}: {note}**", "", "| Method | " + " | ".join(columns) + " |",
              "|:--|" + "|".join("--:" for _ in columns) + "|"]
    lines += ["| " + " | ".join([row[0].replace("|", "\\|")] + row[1:]) + " |" for row in body]
    if flagged:
        lines += ["", f"{ONE_SEED_MD} {ONE_SEED_NOTE}"]
    return "\n".join(lines) + "\n"


def _robust_latex(columns, body, note, flagged, header_comment, title="Robustness",
                  tex_label="tab:robustness") -> str:
    """`body` rows of LaTeX cells (the labels escaped by the caller)."""
    head = " & ".join(["\\textbf{Method}"] + [f"\\textbf{{{tex_escape(c)}}}" for c in columns])
    lines = [f"% {line}" for line in (header_comment or "").splitlines()]
    lines += ["\\begin{table*}[htbp]", f"\\caption{{{title}: {tex_escape(note)}}}", "\\begin{center}",
              f"\\begin{{tabular}}{{c|{'c' * len(columns)}}}", head + " \\\\ \\hline"]
    lines += [" & ".join(row) + " \\\\" for row in body]
    lines += ["\\hline", "\\end{tabular}"]
    if flagged:
        lines.append(f"\\par\\smallskip{{\\footnotesize {ONE_SEED_TEX} {ONE_SEED_NOTE}}}")
    lines += [f"\\label{{{tex_label}}}", "\\end{center}", "\\end{table*}"]
    return "\n".join(lines) + "\n"


def robustness_table(sources, suite="longest6", *, fmt="markdown", rows=None, labels=None, digits=1,
                     confidence=0.95, n_resamples=2000, header_comment=None, allow_mixed=False,
                     warnings=None) -> str:
    """Load the clean and corrupted evaluations of `sources` and render the robustness table."""
    res, columns = robustness_results(sources, allow_mixed)
    if warnings is not None:
        warnings += res.warnings
    if len(columns) == 1:
        raise ValueError(f"no corrupted evaluations in {', '.join(map(str, sources))} (run `ablate evaluate "
                         "--run RUN --corrupt SPEC`, docs/robustness.md)")
    if res.runs.empty or suite not in set(res.runs["suite"]):
        raise ValueError(f"no results for suite {suite!r} in {', '.join(map(str, sources))}")
    frame = robustness_frame(res, columns, suite, rows=rows, confidence=confidence, n_resamples=n_resamples)
    return render_robustness(frame, columns, suite, fmt=fmt, digits=digits, labels=labels,
                             header_comment=header_comment)


# --------------------------------------------------------------------------- abilities
def _load_suite(sources, suite: str, allow_mixed: bool, warnings) -> R.Results:
    """The sources' results of `suite`, their warnings appended to `warnings`; ValueError when
    they hold none (the per-route tables: abilities, endings)."""
    res = R.load_sources(sources, suite=suite, allow_mixed=allow_mixed)
    if warnings is not None:
        warnings += res.warnings
    if res.runs.empty or suite not in set(res.runs["suite"]):
        raise ValueError(f"no results for suite {suite!r} in {', '.join(map(str, sources))}")
    return res


def _ability_cell(frame, m, a, digits, md: bool) -> str:
    n = int(frame.at[m, f"{a}_n"])
    if not n:
        return "–" if md else "--"
    text = R.fmt(float(frame.at[m, a]), digits)
    lo, hi = float(frame.at[m, f"{a}_lo"]), float(frame.at[m, f"{a}_hi"])
    iv = "" if _isnan(lo) or _isnan(hi) else f"[{R.fmt(lo, digits)}, {R.fmt(hi, digits)}]"
    if md:
        return f"{text} {iv} (n={n})".replace("  ", " ")
    return f"{text} {{\\scriptsize {iv} ($n$={n})}}"


def render_abilities(frame: pd.DataFrame, suite: str, *, fmt="markdown", digits=1, labels=None,
                     header_comment=None) -> str:
    """Markdown or LaTeX of the ability table (cells: success % [interval] (instances))."""
    md = fmt == "markdown"
    flagged = {m for m in one_seed_rows(frame) if R.split_evaluation(m)[0] != R.EXPERT}   # trains no seed
    mark = ONE_SEED_MD if md else ONE_SEED_TEX
    body = [[(R.method_label(m, labels) if md else tex_escape(R.method_label(m, labels)))
             + (mark if m in flagged else "")]
            + [_ability_cell(frame, m, a, digits, md) for a in ABILITIES] for m in frame.index]
    names = [ABILITY_NAMES[a] for a in ABILITIES]
    note = (f"scenario success rate (%) per ability on {suite}, pooled over seeds [95% seed-aware interval] "
            "(attempted instances)")
    if md:
        return _robust_markdown(names, body, note, bool(flagged), header_comment, "Abilities")
    return _robust_latex(names, body, note, bool(flagged), header_comment, "Abilities", "tab:abilities")


def abilities_table(sources, suite="longest6", *, fmt="markdown", rows=None, labels=None, digits=1,
                    confidence=0.95, n_resamples=2000, header_comment=None, allow_mixed=False,
                    warnings=None) -> str:
    """Load sources and render the success rate per ability per method (`ablate table --abilities`)."""
    res = _load_suite(sources, suite, allow_mixed, warnings)
    frame = ability_frame(res, suite, rows, confidence, n_resamples)
    return render_abilities(frame, suite, fmt=fmt, digits=digits, labels=labels,
                            header_comment=header_comment)


# --------------------------------------------------------------------------- endings, DS losses
def _render_route_means(frame: pd.DataFrame, columns: list, names: list, note: str, title: str,
                        tex_label: str, fmt: str, digits: int, labels, header_comment) -> str:
    """Markdown or LaTeX of a table of per-route means (`columns` of `frame`) with a last column
    of the routes (seeds) pooled in each row."""
    md = fmt == "markdown"
    body = [[R.method_label(m, labels) if md else tex_escape(R.method_label(m, labels))]
            + [R.fmt(float(frame.at[m, c]), digits) for c in columns]
            + [f"{int(frame.at[m, 'n_routes'])} ({int(frame.at[m, 'n_seeds'])})"] for m in frame.index]
    names = [*names, "routes (seeds)"]
    if md:
        return _robust_markdown(names, body, note, False, header_comment, title)
    return _robust_latex(names, body, note, False, header_comment, title, tex_label)


def render_endings(frame: pd.DataFrame, suite: str, *, fmt="markdown", digits=1, labels=None,
                   header_comment=None) -> str:
    """Markdown or LaTeX of the ending table (cells: % of the routes; the agent-error column
    only when a route has one)."""
    kinds = [e for e in ENDINGS if e != "error" or frame["error"].any()]
    note = (f"how the routes end on {suite}, % of each method's routes pooled over seeds; a time-out "
            f"or Block within {PINNED_M:g} m of a collision ends beside what the ego hit")
    return _render_route_means(frame, kinds, [ENDING_NAMES[e] for e in kinds], note, "Endings",
                               "tab:endings", fmt, digits, labels, header_comment)


def endings_table(sources, suite="longest6", *, fmt="markdown", rows=None, labels=None, digits=1,
                  header_comment=None, allow_mixed=False, warnings=None) -> str:
    """Load sources and render how each method's routes end (`ablate table --endings`)."""
    res = _load_suite(sources, suite, allow_mixed, warnings)
    return render_endings(ending_frame(res, suite, rows), suite, fmt=fmt, digits=digits, labels=labels,
                          header_comment=header_comment)


def render_ds_loss(frame: pd.DataFrame, suite: str, *, fmt="markdown", digits=1, labels=None,
                   header_comment=None) -> str:
    """Markdown or LaTeX of the DS-loss table (cells: mean DS points lost per route)."""
    note = (f"on {suite}, per route, the DS points each factor of the score costs "
            "(its DS with that factor lifted, the rest held, minus its DS), mean over each method's "
            "routes pooled over seeds; the factors multiply, so the losses overlap")
    return _render_route_means(frame, ["DS", *LOSSES], ["DS"] + [LOSS_NAMES[k] for k in LOSSES], note,
                               "Where the DS goes", "tab:ds_loss", fmt, digits, labels, header_comment)


def ds_loss_table(sources, suite="longest6", *, fmt="markdown", rows=None, labels=None, digits=1,
                  header_comment=None, allow_mixed=False, warnings=None) -> str:
    """Load sources and render what each method's DS is lost to (`ablate table --ds-loss`)."""
    res = _load_suite(sources, suite, allow_mixed, warnings)
    return render_ds_loss(loss_frame(res, suite, rows), suite, fmt=fmt, digits=digits, labels=labels,
                          header_comment=header_comment)


def add_arguments(parser) -> None:
    add_source_arguments(parser, "results dirs / run dirs, summary .csv files, CARLA .json files")
    parser.add_argument("--suite", default="longest6", help="suite to tabulate (default: longest6)")
    parser.add_argument("--columns", default="auto", choices=("auto", "full", "scores"),
                        help="full = Table I (DS RC IS + 8 infractions), scores = Table II (DS RC IS); "
                             "auto = full for longest6, scores otherwise")
    parser.add_argument("--stat", default="auto", choices=("auto", "mean", "std", "ci"),
                        help="cell content: mean, mean +- std over seeds, or mean [95%% bootstrap CI]; "
                             "auto = std when any row has several seeds")
    parser.add_argument("--rows", default=None,
                        help="rows in order, method ids or paper labels separated by ';' "
                             "(e.g. 'transfuser;spatial;spatial,sensor_enc=off')")
    parser.add_argument("--label", action="append", default=[], metavar="METHOD=LABEL",
                        help="row label of a method (repeatable)")
    parser.add_argument("--baselines", default=None,
                        help="';'-separated method ids above the separating line "
                             "(default: the registered fusions of role baseline)")
    parser.add_argument("--caption", default=None, help="table caption (default: the paper's)")
    parser.add_argument("--tex-label", default=None, help="\\label of the table (default tab:1 / tab:2)")
    parser.add_argument("--digits", type=int, default=2, help="decimals (default 2, as in the paper)")
    parser.add_argument("--confidence", type=float, default=0.95, help="CI level (default 0.95)")
    parser.add_argument("--n-resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--format", dest="fmt", default="latex", choices=("latex", "markdown"))
    parser.add_argument("--no-header", action="store_true", help="omit the generated-by comment line")
    parser.add_argument("--compare", default=None, metavar="REFERENCE",
                        help="also print seed-aware paired comparisons of every row against REFERENCE "
                             "(needs per-route records) to stderr")
    parser.add_argument("--compare-output", default=None, metavar="FILE",
                        help="write the --compare comparisons here, under a generated-by line, instead of "
                             "to stderr")
    kind = parser.add_mutually_exclusive_group()
    kind.add_argument("--robustness", action="store_true",
                      help="DS per corruption per method: each run's clean evaluation and its corrupted "
                           "evaluations in <run>/eval/ (docs/robustness.md)")
    kind.add_argument("--abilities", action="store_true",
                      help="success rate per ability (scenario families) per method, with seed-aware "
                           "intervals and the number of instances (docs/benchmark.md, Abilities)")
    kind.add_argument("--endings", action="store_true",
                      help="%% of each method's routes by how they end: completed, deviated, a time-out or "
                           "Block beside what the ego hit last, or elsewhere (needs per-route records)")
    kind.add_argument("--ds-loss", action="store_true",
                      help="per method, the DS points each penalised infraction, off-route driving and "
                           "the unfinished route cost (needs per-route records)")
    parser.add_argument("-o", "--output", default=None, help="write here instead of stdout")


def _methods(text: str | None) -> list[str] | None:
    """';'-separated method ids or paper labels -> method ids (None when not given)."""
    if not text:
        return None
    return [R.canonical_method(x.strip()) for x in text.split(";") if x.strip()]


def _share_digits(digits: int) -> int:
    """Decimals of a % cell: 1 unless --digits was set away from the score tables' 2."""
    return 1 if digits == 2 else digits


def _table_text(args, sources, warnings) -> str:
    header = None if args.no_header else header_line(args._argv)
    if getattr(args, "abilities", False):
        return abilities_table(sources, args.suite, fmt=args.fmt, rows=_methods(args.rows),
                               labels=parse_labels(args.label), digits=_share_digits(args.digits),
                               confidence=args.confidence, n_resamples=args.n_resamples,
                               header_comment=header, allow_mixed=args.allow_mixed, warnings=warnings)
    for flag, route_table in (("endings", endings_table), ("ds_loss", ds_loss_table)):
        if getattr(args, flag, False):
            return route_table(sources, args.suite, fmt=args.fmt, rows=_methods(args.rows),
                               labels=parse_labels(args.label), digits=_share_digits(args.digits),
                               header_comment=header, allow_mixed=args.allow_mixed, warnings=warnings)
    if getattr(args, "robustness", False):
        return robustness_table(sources, args.suite, fmt=args.fmt, rows=_methods(args.rows),
                                labels=parse_labels(args.label), digits=args.digits,
                                confidence=args.confidence, n_resamples=args.n_resamples,
                                header_comment=header, allow_mixed=args.allow_mixed, warnings=warnings)
    return make_table(sources, args.suite, fmt=args.fmt, rows=_methods(args.rows),
                      labels=parse_labels(args.label), stat=args.stat, columns=args.columns,
                      digits=args.digits, caption=args.caption, tex_label=args.tex_label,
                      baselines=_methods(args.baselines), confidence=args.confidence,
                      n_resamples=args.n_resamples, header_comment=header, allow_mixed=args.allow_mixed,
                      warnings=warnings)


def _table(args) -> int:
    if args.compare_output and not args.compare:
        raise ValueError("--compare-output needs --compare REFERENCE")
    sources, warnings = default_sources(args.sources, "table"), []
    text = _table_text(args, sources, warnings)
    warn("table", warnings)
    if args.output:
        write_text_atomic(ensure_dir(Path(args.output).parent) / Path(args.output).name, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    if args.compare:
        out = io.StringIO() if args.compare_output else sys.stderr
        print_comparisons(sources, args.suite, R.canonical_method(args.compare), _methods(args.rows),
                          columns_for(args.suite, args.columns), file=out, allow_mixed=args.allow_mixed)
        if args.compare_output:
            path, text = Path(args.compare_output), f"# {header_line(args._argv)}\n{out.getvalue()}"
            write_text_atomic(ensure_dir(path.parent) / path.name, text)
            print(f"wrote {args.compare_output}", file=sys.stderr)
    return 0


def main(args) -> int:
    return run_command("table", lambda: _table(args))


def _comparisons(res, suite, method, reference, metrics) -> tuple[dict, str]:
    """{metric: paired_compare result} of one method against the reference, up to the first metric
    that cannot be compared, and the test's note (or the error that stopped it)."""
    out, note = {}, ""
    for k in metrics:
        try:
            out[k] = R.paired_compare(res.routes, suite, method, reference, k)
        except ValueError as e:
            return out, f"{k} n/a ({e})"
        note = out[k].get("message") or ""
    return out, note


def print_comparisons(sources, suite, reference, rows=None, metrics=R.SCORES, file=None,
                      allow_mixed=False) -> None:
    """Each row against the reference, metric by metric: the seed-aware t-test's p and its Holm
    adjustment over the rows compared (one family per metric)."""
    file = file or sys.stderr
    res = R.load_sources(sources, suite=suite, allow_mixed=allow_mixed)
    methods = [m for m in (rows or res.methods(suite)) if m != reference]
    found = {m: _comparisons(res, suite, m, reference, metrics) for m in methods}
    holm = {k: dict(zip(methods, S.holm([found[m][0][k]["p_value"] if k in found[m][0] else math.nan
                                         for m in methods]))) for k in metrics}
    complete = sum(len(found[m][0]) == len(metrics) for m in methods)
    family = (f"the {len(methods)} rows compared" if complete == len(methods) else
              f"the rows compared on each metric ({complete} of {len(methods)} on every one)")
    print(f"seed-aware paired bootstrap vs {R.method_label(reference)} on {suite} (diff [95% CI over seeds, "
          f"routes and repeats], p of the seed-aware t-test, holm = p adjusted over {family}; "
          "docs/statistics.md):", file=file)
    for m in methods:
        done, note = found[m]
        parts = [f"{k} {c['diff']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}] p={c['p_value']:.3f} "
                 f"holm={holm[k][m]:.3f}" for k, c in done.items()]
        if len(done) < len(metrics):
            parts.append(note)                                        # the error that stopped it
        elif note:
            parts[-1] += f"  ({note})"
        print(f"  {R.method_label(m)}: " + "; ".join(parts), file=file)
