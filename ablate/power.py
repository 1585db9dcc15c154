"""`ablate power [SOURCES...] [--suite S] [--delta D] [--routes N,...] [--json]`: what a sweep resolves.

From existing runs (``ablate.results.load_sources``): the variance components of a metric per
method and per paired difference against the reference, the smallest paired difference the
seed-aware test (``ablate.stats.paired_test``) detects at the requested power with the present
seeds x routes x repeats (and, per comparison, at the reference study's seeds), a grid of
detectable differences for other designs (``--routes``: also for suites of other sizes, drawn like
the suite's own routes), and the fewest seeds per repeat count that reach ``--delta``. The model
is in ``docs/statistics.md``.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from ablate import stats as S

GRID_SEEDS = (2, 3, 5, 8, 10, 12, 20, 25)
STUDY_SEEDS = 12    # the reference study's (ablate.sweep.REFERENCE_SEEDS): each comparison is projected to it


def add_arguments(parser) -> None:
    parser.add_argument("sources", nargs="*", default=["results"],
                        help="results dirs / run dirs / CARLA .json files (need per-route records); "
                             "default: results")
    parser.add_argument("--suite", action="append", default=None,
                        help="suite (repeatable; default: every suite in the sources)")
    parser.add_argument("--metric", default="DS", help="metric (default DS)")
    parser.add_argument("--reference", default="spatial", help="reference method (default spatial)")
    parser.add_argument("--delta", type=float, default=None, help="target paired difference")
    parser.add_argument("--alpha", type=float, default=0.05, help="two-sided level (default 0.05)")
    parser.add_argument("--power", type=float, default=0.8, help="power (default 0.8)")
    parser.add_argument("--repeats", default="1,2,4,8", help="repeat counts to consider (default 1,2,4,8)")
    parser.add_argument("--routes", default="",
                        help="route counts to project the grid and --delta to, besides the suite's own, "
                             "e.g. 54,72: a suite of that many routes like these")
    parser.add_argument("--max-seeds", type=int, default=max(GRID_SEEDS),
                        help=f"most seeds --delta considers (default {max(GRID_SEEDS)})")
    parser.add_argument("--repeat-share", type=float, default=0.0,
                        help="without repeat data: share of the residual taken as evaluation noise "
                             "(default 0: repeats assumed not to help)")
    parser.add_argument("--seeds", default="independent", choices=("independent", "label", "auto"),
                        help="seed model of the test: independent (default), label = seed s of both methods "
                             "paired (same evaluation traffic), auto = label when the labels match")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--allow-mixed", action="store_true",
                        help="pool the seeds of a method even when their runs were made from different code "
                             "or data (listed as a warning); refused by default")


def _finite(x):
    return None if x is None or not math.isfinite(x) else float(x)


def method_rows(routes, suite, metric) -> list[dict]:
    rows = []
    for m in sorted(routes.loc[routes["suite"] == suite, "method"].unique()):
        c = S.method_components(routes, suite, m, metric)
        rows.append({"method": m, "seeds": c.n_seeds, "repeats": c.n_repeats,
                     **{f"{k}_sd": _finite(math.sqrt(getattr(c, f"{k}_var")))
                        for k in ("route", "seed", "resid", "repeat")}})
    return rows


def pair_rows(routes, suite, metric, reference, design_of, alpha, power, seeds) -> tuple[list[dict], list]:
    """One row per method against the reference, and the components of those estimated."""
    rows, comps = [], []
    for m in sorted(routes.loc[routes["suite"] == suite, "method"].unique()):
        if m == reference:
            continue
        a, b = S.paired_cells(routes, suite, m, reference, metric)
        mode = seeds if S.seeds_pairable(a, b) else "independent"     # one-seed rows cannot pair
        comp = S.pair_components(routes, suite, m, reference, metric, mode)
        row = {"method": m, "seeds": a.shape[0], "routes": a.shape[1], "pairing": "label" if comp.paired
               else "independent", **{f"{k}_sd": _finite(math.sqrt(getattr(comp, f"{k}_var")))
                                      for k in ("interaction", "seed", "resid", "repeat")}}
        row["pair_resid_sd"] = _finite(math.sqrt(comp.pair_resid_var))
        if S.estimated(comp) and min(a.shape[0], b.shape[0]) > 1:
            comps.append(comp)
            present = design_of(a, b)
            row["detectable"] = S.detectable_difference(comp, present, alpha, power)
            row["detectable_at_study_seeds"] = None if present.n_seeds >= STUDY_SEEDS else \
                S.detectable_difference(comp, S.Design(STUDY_SEEDS, present.n_routes, present.n_repeats),
                                        alpha, power)
        else:
            row["detectable"] = row["detectable_at_study_seeds"] = None
            row["note"] = S.ONE_SEED
        rows.append(row)
    return rows, comps


def suite_report(routes, suite, args) -> dict:
    if suite not in set(routes["suite"]):
        raise ValueError(f"no per-route records for suite {suite!r} "
                         f"(available: {', '.join(sorted(set(routes['suite']))) or 'none'})")
    if not ((routes["suite"] == suite) & (routes["method"] == args.reference)).any():
        raise ValueError(f"reference {args.reference!r} has no per-route records on {suite!r}")
    repeats = _counts(args.repeats, "--repeats")
    more_routes = _counts(args.routes, "--routes", least=2)        # a design needs 2 routes

    def design_of(a, b):
        return S.Design(min(a.shape[0], b.shape[0]), a.shape[1], min(a.shape[2], b.shape[2]))

    pairs, comps = pair_rows(routes, suite, args.metric, args.reference, design_of, args.alpha, args.power,
                             args.seeds)
    ref = S.cells(routes, suite, args.reference, args.metric)
    out = {"suite": suite, "metric": args.metric, "reference": args.reference, "seeds": args.seeds,
           "alpha": args.alpha,
           "power": args.power, "methods": method_rows(routes, suite, args.metric), "pairs": pairs}
    if not comps:
        out["note"] = "no comparison with >= 2 seeds on both sides: power not estimated"
        return out
    measured = S.pooled(comps)
    pool = S.with_repeat_share(measured, args.repeat_share)
    present = S.Design(ref.shape[0], ref.shape[1], ref.shape[2])
    out["pooled"] = {k: _finite(math.sqrt(getattr(measured, f"{k}_var")))
                     for k in ("interaction", "seed", "resid", "repeat")}
    out["pooled"].update(comparisons=len(comps), repeat_share=None if out["pooled"]["repeat"] is not None
                         else args.repeat_share)
    out["present"] = {"seeds": present.n_seeds, "routes": present.n_routes, "repeats": present.n_repeats,
                      "detectable": S.detectable_difference(pool, present, args.alpha, args.power),
                      "detectable_known_variance": S.detectable_difference(pool, present, args.alpha,
                                                                           args.power, "normal")}
    route_counts = list(dict.fromkeys([present.n_routes, *more_routes]))
    designs = [S.Design(s, r, k) for r in route_counts for s in GRID_SEEDS for k in repeats]
    out["grid"] = [{"routes": d.n_routes, "seeds": d.n_seeds, "repeats": d.n_repeats,
                    "detectable": S.detectable_difference(pool, d, args.alpha, args.power)} for d in designs]
    if args.delta is not None:
        seeds = range(2, args.max_seeds + 1)
        reach = [S.designs_reaching(args.delta, pool, r, seeds, repeats, args.alpha, args.power)
                 for r in route_counts]
        out["delta"] = args.delta
        out["reaching"] = [{"routes": d.n_routes, "seeds": d.n_seeds, "repeats": d.n_repeats, "detectable": v}
                           for found in reach for d, v in found]
        out["not_reaching_routes"] = [r for r, found in zip(route_counts, reach) if not found]
    return out


def _counts(text: str, flag: str, least: int = 1) -> list[int]:
    """'1,2,4' -> [1, 2, 4]; a count below `least` or not an integer is an error naming the flag."""
    try:
        counts = [int(k) for k in str(text).split(",") if k.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated integers, got {text!r}") from None
    if any(c < least for c in counts):
        raise ValueError(f"{flag} takes counts >= {least}, got {text!r}")
    return counts


def _sd(x) -> str:
    return "    --" if x is None else f"{x:6.1f}"


def print_report(r: dict, file=None) -> None:
    file = file or sys.stdout
    p = lambda *a: print(*a, file=file)  # noqa: E731 - a local shorthand
    p(f"{r['suite']}: {r['metric']}, paired against {r['reference']}, two-sided alpha {r['alpha']}, "
      f"power {r['power']:.0%}")
    p("  components per method (sd)          seeds repeats  route   seed  resid repeat")
    for m in r["methods"]:
        p(f"  {m['method']:<34} {m['seeds']:>5} {m['repeats']:>7} {_sd(m['route_sd'])} {_sd(m['seed_sd'])} "
          f"{_sd(m['resid_sd'])} {_sd(m['repeat_sd'])}")
    p(f"  paired differences vs {r['reference']} (sd)     pairing inter.   seed  resid detectable "
      f"at {STUDY_SEEDS} seeds")
    for m in r["pairs"]:
        at_study = m["detectable_at_study_seeds"]
        at_study = f"{'--':>12}" if at_study is None else f"{at_study:12.1f}"
        det = f"  ({m['note']})" if m["detectable"] is None else f"{m['detectable']:10.1f} {at_study}"
        p(f"  {m['method']:<34} {m['pairing']:>11} {_sd(m['interaction_sd'])} {_sd(m['seed_sd'])} "
          f"{_sd(m['resid_sd'])}{det}")
    if "pooled" not in r:
        p(f"  {r['note']}")
        return
    q, pr = r["pooled"], r["present"]
    rep = _sd(q["repeat"]).strip() if q["repeat_share"] is None else \
        f"not measured ({q['repeat_share']:.0%} of the residual assumed)"
    p(f"  pooled over {q['comparisons']} comparisons (sd): interaction {_sd(q['interaction']).strip()}, "
      f"seed {_sd(q['seed']).strip()}, residual {_sd(q['resid']).strip()}, evaluation repeat {rep}")
    p(f"  detectable difference with {pr['seeds']} seeds x {pr['routes']} routes x {pr['repeats']} "
      f"repeat(s): {pr['detectable']:.1f} (t-test; {pr['detectable_known_variance']:.1f} if the variance "
      "were known)")
    repeats = sorted({g["repeats"] for g in r["grid"]})
    route_counts = list(dict.fromkeys(g["routes"] for g in r["grid"]))
    for n in route_counts:
        where = "" if route_counts == [pr["routes"]] else f", {n} routes"
        p(f"  detectable difference by seeds (rows) x repeats (columns){where}: "
          + " ".join(f"{k:>6}" for k in repeats))
        for s in GRID_SEEDS:
            vals = {g["repeats"]: g["detectable"] for g in r["grid"] if g["seeds"] == s and g["routes"] == n}
            p(f"  {s:>58} " + " ".join(f"{vals[k]:6.1f}" for k in repeats))
    if "delta" in r:
        reach = ", ".join(f"{d['seeds']} seeds x {d['routes']} routes x {d['repeats']} repeat(s) "
                          f"({d['detectable']:.1f})" for d in r["reaching"])
        missed = ", ".join(str(n) for n in r["not_reaching_routes"])
        missed = missed and f"not with {missed} routes within the seeds considered"
        reach = "; ".join(x for x in (reach, missed) if x)
        p(f"  reaching {r['delta']:g}: {reach}")


def main(args) -> int:
    from ablate.report import warn
    from ablate.results import load_sources

    try:
        res = load_sources(args.sources, allow_mixed=args.allow_mixed)
        warn("power", res.warnings)
        routes = res.routes
        if routes.empty:
            raise ValueError(f"no runs with per-route records in {', '.join(map(str, args.sources))}")
        suites = args.suite or list(dict.fromkeys(routes["suite"]))
        reports = [suite_report(routes, s, args) for s in suites]
    except (ValueError, FileNotFoundError) as e:
        print(f"ablate power: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(reports if len(reports) > 1 else reports[0], indent=1, default=_json_default))
        return 0
    for r in reports:
        print_report(r)
    return 0


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
