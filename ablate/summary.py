"""The per-method numbers behind the robustness, ability and ending tables and plots (`ablate
table --robustness / --abilities / --endings`, `ablate plot --kind robustness / abilities /
endings`): which evaluations are corrupted versions of which run, and the cells of each frame."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ablate import results as R
from ablate.sim.scoring import ABILITIES, ENDINGS, LOSSES

# --------------------------------------------------------------------------- robustness
CLEAN = "clean"
CORRUPT_KEYS = ("eval.corrupt", "corrupt")


def evaluation_corruption(metrics: dict):
    """The `eval.corrupt` value an evaluation's metrics.json records (its `evaluation` /
    `eval_key` description or the per-suite `evaluations` entries), else None."""
    found = None
    entries = [metrics.get(k) for k in ("evaluation", "eval_key")]
    entries += list((metrics.get("evaluations") or {}).values())
    for entry in entries:
        if isinstance(entry, dict):
            found = next((entry[k] for k in CORRUPT_KEYS if k in entry), found)
    return found


def corruption_name(specs) -> str:
    """The column of a list of specs: their canonical spellings joined by ' + '."""
    from ablate.corrupt import parse_specs
    return " + ".join(c.spec for c in parse_specs(specs))


def _corrupted_evaluations(runs: list, named: list) -> tuple[dict, list]:
    """({evaluation dir: column} of the corrupted evaluations of `runs` and those `named`,
    warnings for those that differ from their run in more than the corruption)."""
    evals = list(named) + [q.parent for d in runs for q in sorted((d / R.EVAL_DIR).glob("*/metrics.json"))]
    out, warnings = {}, []
    for d in dict((e.resolve(), e) for e in evals).values():
        run = R.read_run_dir(d)
        specs = evaluation_corruption(run.metrics)
        if not specs:
            continue
        if run.evaluation != f"corrupt={specs}":        # the label lists every differing setting
            warnings.append(f"{d} is left out: it differs from its run in more than its corruption "
                            f"({run.evaluation})")
            continue
        out[d] = corruption_name(specs)
    return out, warnings


def robustness_results(sources, allow_mixed: bool = False) -> tuple[R.Results, list]:
    """The clean and corrupted evaluations of the runs in `sources` (run directories or roots
    holding them; a named `<run>/eval/<key>` is read too), as Results whose corrupted method
    ids are `<method> [<corruption>]`, and the columns in order (clean first)."""
    dirs = R.find_run_dirs(sources)
    runs = [d for d in dirs if not R.is_evaluation_dir(d)]
    column_of, warnings = _corrupted_evaluations(runs, [d for d in dirs if R.is_evaluation_dir(d)])
    res = R.load_runs(runs + list(column_of), allow_mixed=allow_mixed)
    res.warnings += warnings
    by_source = {str(d): c for d, c in column_of.items()}
    rename = {}
    for mid, src in zip(res.runs["method"], res.runs["source"], strict=True):
        base = R.split_evaluation(mid)[0]
        rename[mid] = f"{base} [{by_source[src]}]" if src in by_source else mid
    for frame in (res.runs, res.routes):
        if len(frame):
            frame["method"] = frame["method"].map(rename)
    columns = [CLEAN] + sorted(set(column_of.values()), key=list(column_of.values()).index)
    return res, columns


def _cell_value(res: R.Results, suite: str, mid: str, metric: str, confidence: float,
                n_resamples: int) -> dict:
    """{"mean", "lo", "hi", "n_seeds"}: mean over seeds, seed-aware interval (route records) or
    a t-interval over seeds (none)."""
    from ablate import stats as ST
    g = res.runs[(res.runs["suite"] == suite) & (res.runs["method"] == mid)]
    if g.empty:
        return {"mean": np.nan, "lo": np.nan, "hi": np.nan, "n_seeds": 0}
    mean = float(pd.to_numeric(g[metric]).mean())
    if mid in R.methods_with_routes(res, suite):
        _, lo, hi = ST.method_ci(res.routes, suite, mid, metric, confidence=confidence,
                                 n_resamples=n_resamples)
    else:
        lo, hi = ST.seed_interval(g[metric], confidence)
    return {"mean": mean, "lo": lo, "hi": hi, "n_seeds": int(g["seed"].nunique())}


def robustness_frame(res: R.Results, columns: list, suite: str, metric: str = "DS", rows=None,
                     confidence=0.95, n_resamples=2000) -> pd.DataFrame:
    """Rows = methods (their clean ids, in table order), columns = `<column>` mean,
    `<column>_lo`, `<column>_hi`, `<column>_n` (seeds) per corruption column (clean first)."""
    bases = list(rows) if rows else [m for m in res.methods(suite) if not R.split_evaluation(m)[1]]
    out = []
    for base in bases:
        row = {"method": base}
        for col in columns:
            mid = base if col == CLEAN else f"{base} [{col}]"
            v = _cell_value(res, suite, mid, metric, confidence, n_resamples)
            row.update({col: v["mean"], f"{col}_lo": v["lo"], f"{col}_hi": v["hi"], f"{col}_n": v["n_seeds"]})
        out.append(row)
    return pd.DataFrame(out).set_index("method")


# --------------------------------------------------------------------------- abilities
def ability_value(res: R.Results, suite: str, mid: str, ability: str, confidence=0.95,
                  n_resamples=2000) -> dict:
    """{"mean", "lo", "hi", "n", "n_seeds"}: % of the attempted instances of `ability` passed,
    pooled over seeds, with the seed-aware interval of `ablate.stats.method_ci` (seeds, routes,
    repeats); NaN without an attempted instance (or without recorded scenario outcomes)."""
    from ablate import stats as ST
    r = res.routes
    g = r[(r["suite"] == suite) & (r["method"] == mid)] if len(r) else r
    n_col = f"n_{ability}"
    n = float(pd.to_numeric(g[n_col]).sum()) if len(g) and n_col in g else 0.0
    out = {"mean": np.nan, "lo": np.nan, "hi": np.nan, "n": int(n), "n_seeds": int(g["seed"].nunique())}
    if n > 0:
        mean, lo, hi = ST.method_ci(r, suite, mid, ST.ABILITY + ability, confidence=confidence,
                                    n_resamples=n_resamples)
        out.update(mean=mean, lo=lo, hi=hi)
    return out


def has_abilities(res: R.Results, suite: str, mid: str) -> bool:
    """Whether a method's route records on the suite carry scenario outcomes."""
    r = res.routes
    g = r[(r["suite"] == suite) & (r["method"] == mid)] if len(r) else r
    return bool(len(g)) and bool(g[[f"n_{a}" for a in ABILITIES]].notna().any().any())


def ability_frame(res: R.Results, suite: str, rows=None, confidence=0.95, n_resamples=2000) -> pd.DataFrame:
    """Rows = methods whose records carry scenario outcomes (table order), columns per ability
    `<a>` (success %), `<a>_lo`, `<a>_hi`, `<a>_n` (attempted instances) and `n_seeds`."""
    methods = [m for m in (rows or res.methods(suite)) if has_abilities(res, suite, m)]
    if not methods:
        raise ValueError(f"no route records with scenario outcomes on {suite!r} (records written before "
                         "they were recorded have none: evaluate again)")
    out = []
    for m in methods:
        row = {"method": m}
        for a in ABILITIES:
            v = ability_value(res, suite, m, a, confidence, n_resamples)
            row.update({a: v["mean"], f"{a}_lo": v["lo"], f"{a}_hi": v["hi"], f"{a}_n": v["n"]})
            row["n_seeds"] = v["n_seeds"]
        out.append(row)
    return pd.DataFrame(out).set_index("method")


# --------------------------------------------------------------------------- endings, DS losses
def _route_means(res: R.Results, suite: str, rows, needed: str, what: str, means) -> pd.DataFrame:
    """Rows = methods with route records on `suite` that have `needed` (table order), columns =
    `means(routes of the method)` (pooled over seeds and repeats), `n_routes` and `n_seeds`."""
    r = res.routes
    g = r[(r["suite"] == suite) & r[needed].notna()] if len(r) else r
    methods = [m for m in (rows or res.methods(suite)) if (g["method"] == m).any()]
    if not methods:
        raise ValueError(f"no route records on {suite!r} to tell {what}")
    out = []
    for m in methods:
        mine = g[g["method"] == m]
        out.append({"method": m, **means(mine), "n_routes": len(mine),
                    "n_seeds": int(mine["seed"].nunique())})
    return pd.DataFrame(out).set_index("method")


def ending_frame(res: R.Results, suite: str, rows=None) -> pd.DataFrame:
    """Per method, the % of its routes per ending of `ENDINGS` (`_route_means`)."""
    def shares(mine):
        share = mine["ending"].value_counts(normalize=True) * 100.0
        return {e: float(share.get(e, 0.0)) for e in ENDINGS}
    return _route_means(res, suite, rows, "ending", "how the routes end", shares)


def loss_frame(res: R.Results, suite: str, rows=None) -> pd.DataFrame:
    """Per method, its mean `DS` and, per loss of `LOSSES`, the mean DS points it costs a route
    (`ablate.sim.scoring.ds_losses`; `_route_means`)."""
    def losses(mine):
        return {"DS": float(mine["DS"].mean()), **{k: float(mine[f"lost_{k}"].mean()) for k in LOSSES}}
    return _route_means(res, suite, rows, "lost_unfinished", "where the DS goes", losses)
