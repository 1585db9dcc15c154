"""Run directories -> pandas frames, and the statistics the tables and plots report.

Two frames, used by `ablate.tables` and `ablate.plots`:

* **runs frame** — one row per (run, suite): ``run, method, fusion, pos_enc, sensor_enc, seed,
  suite, source, DS, RC, IS, Ped, Veh, Stat, Red, OR, Dev, TO, Block, km_driven, n_routes``.
* **routes frame** — one row per (run, suite, route): ``run, method, seed, suite, route_id,
  map_name, weather, daylight, length_m, completion, status, duration_s, DS, RC, IS``, the
  eight infraction *counts* (``OR`` = number of off-route episodes), ``off_route_m``,
  ``km_driven``.

``method`` identifies a configuration independent of its seed: the fusion name, plus
``,pos_enc=...`` / ``,sensor_enc=...`` when an encoding differs from the fusion's default, plus
``,key=value`` for every other config field that varies between the loaded runs (e.g. a
``--grid train.lr=...`` axis). ``method_label`` turns it into a readable row label and
``default_order`` sorts the rows, from the labels, roles and table order the fusions declare
(``fusions.registry``).

Sources: run directories (``results/<run>/{config.json, metrics.json, routes/<suite>.jsonl}``),
a summary CSV (``method,suite,seed,DS,RC,IS,Ped,Veh,Stat,Red,OR,Dev,TO,Block``) and CARLA
leaderboard 1.0 result JSON files. See ``docs/results.md``.

Statistics (percentile intervals with scipy.stats.bootstrap; docs/statistics.md):

* ``summarize`` — mean and sample std (ddof=1) over seeds of each suite-level metric.
* ``bootstrap_ci`` — a crossed ("two-way") bootstrap over routes *and* seeds: each resample
  draws seeds with replacement and, independently, routes with replacement, and recomputes
  the suite statistic (mean over the drawn seed x route cells for DS/RC/IS; total events /
  total km for the per-km rates). With one seed it is a bootstrap over routes.
* ``paired_compare`` — a method against a reference on the same routes, seed-aware
  (``ablate.stats.paired_test``): each method's training seeds are resampled independently
  and the routes jointly (paired), evaluation repeats inside; the p-value is a t-test on the
  variance components with Satterthwaite degrees of freedom.
* ``route_bootstrap_compare`` — the route-only paired bootstrap (each side averaged over its
  seeds first), which leaves training-seed variance out; kept as the baseline the seed-aware
  test is checked against.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ablate import config as C
from ablate.sim.scoring import KINDS, MIN_KM, RouteRecord, aggregate, off_route_m, score_route
from fusions import registry

SCORES = ("DS", "RC", "IS")
RATES = KINDS                       # Ped Veh Stat Red OR Dev TO Block
METRICS = SCORES + RATES
CSV_COLUMNS = ("method", "suite", "seed") + METRICS
HIGHER_IS_BETTER = {m: m in SCORES for m in METRICS}

#: Config fields that never make two runs different methods: those that change no result, and
#: the named ones a method id spells itself (fusion, encodings) or pools over (seed). Runs of
#: different presets stay different methods.
_IGNORED_FIELDS = frozenset(C.keys_where(lambda m: C.never_changes_results(m) or m["named"])) - {"preset"}


def fusion_defaults(fusion: str) -> tuple[str, bool]:
    """(pos_enc, sensor_enc) defaults of a registered fusion; ("none", False) for a fusion not
    registered here (a run of an uninstalled plugin), so its id names every encoding that is on."""
    if fusion not in registry.list_fusions():
        return "none", False
    d = registry.fusion_defaults(fusion)
    return d["pos_enc"], d["sensor_enc"]


def method_id(fusion: str, pos_enc=None, sensor_enc=None, extra: dict | None = None) -> str:
    """``fusion[,pos_enc=X][,sensor_enc=on|off][,key=value...]`` (non-default parts only)."""
    d_pe, d_se = fusion_defaults(fusion)
    parts = [fusion]
    if pos_enc not in (None, "", "default") and str(pos_enc) != d_pe:
        parts.append(f"pos_enc={pos_enc}")
    se = C.parse_on_off("sensor_enc", sensor_enc)
    if se is not None and se != d_se:
        parts.append(f"sensor_enc={'on' if se else 'off'}")
    for k, v in sorted((extra or {}).items()):
        parts.append(f"{k}={v}")
    return ",".join(parts)


def canonical_method(name: str) -> str:
    """Map a paper label ("TransFuser", "Ours") to its method id; other names unchanged."""
    return registry.fusion_by_label(name) or str(name).strip()


def _paper_label(fusion: str) -> str | None:
    return registry.fusion_label(fusion) if fusion in registry.list_fusions() else None


def method_label(mid: str, labels: dict | None = None) -> str:
    """Readable row label: user labels first, then the fusions' paper labels, e.g.
    ``spatial,sensor_enc=off`` -> "Ours w/o sensor enc."."""
    labels = labels or {}
    if mid in labels:
        return labels[mid]
    base, *parts = mid.split(",")
    paper = _paper_label(base)
    if paper is None and not parts:
        return mid
    text = labels.get(base, paper or base)
    extras = []
    for p in parts:
        k, _, v = p.partition("=")
        if k == "pos_enc":
            text += " w/o pos. enc." if v == "none" else f" w/ {v} pos. enc."
        elif k == "sensor_enc":
            text += " w/o sensor enc." if v == "off" else " w/ sensor enc."
        else:
            extras.append(p)
    if extras:
        text += " (" + ", ".join(extras) + ")"
    return text


def _row_key(mid: str, rows: list[str]) -> tuple:
    base, *parts = mid.split(",")
    role = registry.fusion_role(base) if base in rows else None
    if role == "baseline" and not parts:                  # above the line, in table order
        return (0, rows.index(base), 0, mid)
    group = {"ours": 0, "baseline": 1, "control": 2}.get(role, 3)
    pos = rows.index(base) if role in ("ours", "control") else 0
    return (1, group, pos, len(parts), mid)


def default_order(methods) -> list[str]:
    """The baselines in table order, then each "ours" fusion with its ablations, the baselines'
    ablations, the controls and anything unregistered (roles and order from fusions.registry)."""
    rows = registry.list_fusions(table=True)
    return sorted(dict.fromkeys(methods), key=lambda m: _row_key(m, rows))


# --------------------------------------------------------------------------- run directories
def find_run_dirs(paths) -> list[Path]:
    """Run directories (those holding metrics.json) at or one level below each path."""
    out = []
    for p in map(Path, [paths] if isinstance(paths, (str, Path)) else paths):
        if (p / "metrics.json").is_file():
            out.append(p)
        elif p.is_dir():
            out += sorted(q.parent for q in p.glob("*/metrics.json"))
    return list(dict.fromkeys(out))


def _flatten(d: dict, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = json.dumps(v) if isinstance(v, list) else v
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}


def read_routes(run_dir: Path, suite: str) -> list[RouteRecord]:
    f = Path(run_dir) / "routes" / f"{suite}.jsonl"
    if not f.is_file():
        return []
    return [RouteRecord.from_dict(json.loads(line)) for line in f.read_text().splitlines() if line.strip()]


def route_row(rec: RouteRecord) -> dict:
    s = score_route(rec)
    row = {"suite": rec.suite, "route_id": rec.route_id, "map_name": rec.map_name,
           "weather": rec.weather, "daylight": rec.daylight, "length_m": rec.length_m,
           "completion": rec.completion, "status": rec.status, "duration_s": rec.duration_s, **s}
    row.update({k: rec.count(k) for k in KINDS})
    row["off_route_m"] = off_route_m(rec)
    row["km_driven"] = rec.km_driven
    return row


@dataclass
class Results:
    """The two frames of a set of sources."""

    runs: pd.DataFrame
    routes: pd.DataFrame

    def suites(self) -> list[str]:
        return list(dict.fromkeys(self.runs["suite"]))

    def methods(self, suite: str | None = None) -> list[str]:
        r = self.runs if suite is None else self.runs[self.runs["suite"] == suite]
        return default_order(r["method"])


RUN_COLUMNS = ["run", "method", "fusion", "pos_enc", "sensor_enc", "seed", "suite", "source",
               *METRICS, "km_driven", "n_routes"]
ROUTE_COLUMNS = ["run", "method", "seed", "suite", "route_id", "map_name", "weather", "daylight",
                 "length_m", "completion", "status", "duration_s", *SCORES, *KINDS, "off_route_m",
                 "km_driven"]


def _frame(rows, columns) -> pd.DataFrame:
    df = pd.DataFrame(rows)
    for c in columns:
        if c not in df:
            df[c] = np.nan
    return df[columns + [c for c in df.columns if c not in columns]]


def _varying_fields(flats) -> list[str]:
    """Config fields that vary between the loaded runs: they become part of the method id."""
    keys = set().union(*map(set, flats)) if flats else set()
    return sorted(k for k in keys - _IGNORED_FIELDS
                  if len({json.dumps(f.get(k), sort_keys=True) for f in flats}) > 1)


def _run_rows(d: Path, metrics: dict, config: dict, flat: dict, varying) -> tuple[list, list]:
    """(runs rows, routes rows) of one run directory: one runs row per suite it has results for."""
    fusion = metrics.get("fusion") or config.get("fusion", "unknown")
    pe = metrics.get("pos_enc", flat.get("model.pos_enc"))
    se = metrics.get("sensor_enc", flat.get("model.sensor_enc"))
    seed = metrics.get("seed", config.get("seed"))
    mid = method_id(fusion, pe, se, {k: flat.get(k) for k in varying})
    name = metrics.get("run", d.name)
    suites = metrics.get("suites", {})
    finished = [p.stem for p in sorted((d / "routes").glob("*.jsonl")) if not p.name.startswith(".")]
    runs, routes = [], []
    for suite in dict.fromkeys(list(suites) + finished):      # .<suite>.partial.jsonl: mid-evaluation
        recs = read_routes(d, suite)
        m = dict(suites.get(suite) or {})
        if not m and recs:
            m = aggregate(recs)
        runs.append({"run": name, "method": mid, "fusion": fusion, "pos_enc": pe, "sensor_enc": se,
                     "seed": seed, "suite": suite, "source": str(d),
                     **{k: m.get(k, np.nan) for k in (*METRICS, "km_driven", "n_routes")}})
        routes += [{"run": name, "method": mid, "seed": seed, **route_row(r)} for r in recs]
    return runs, routes


def load_runs(paths) -> Results:
    """Read run directories (or roots holding them) into the runs and routes frames."""
    metas = []
    for d in find_run_dirs(paths):
        config = _read_json(d / "config.json")
        metas.append((d, _read_json(d / "metrics.json"), config, _flatten(config)))
    varying = _varying_fields([m[3] for m in metas])
    runs, routes = [], []
    for meta in metas:
        r, rr = _run_rows(*meta, varying)
        runs += r
        routes += rr
    return Results(_frame(runs, RUN_COLUMNS), _frame(routes, ROUTE_COLUMNS))


# --------------------------------------------------------------------------- importers
def load_csv(path) -> Results:
    """A summary CSV with the columns ``method,suite,seed,DS,RC,IS,Ped,...,Block``.

    ``seed`` may be empty (one row per method and suite, e.g. numbers from a paper); extra
    columns are kept. Methods named like the paper's rows ("TransFuser", "Ours") map to their
    method ids so the default labels and the baseline/ours split apply."""
    df = pd.read_csv(path, dtype={"method": str, "suite": str})
    missing = [c for c in CSV_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing CSV column(s) {', '.join(missing)} "
                         f"(expected {','.join(CSV_COLUMNS)})")
    df["method"] = df["method"].map(canonical_method)
    df["seed"] = pd.to_numeric(df["seed"], errors="coerce")
    for m in METRICS:
        df[m] = pd.to_numeric(df[m], errors="coerce")
    df["run"] = [f"{m}@{'' if pd.isna(s) else int(s)}" for m, s in zip(df["method"], df["seed"])]
    df["fusion"] = df["method"].str.split(",").str[0]
    df["source"] = str(path)
    return Results(_frame(df.to_dict("records"), RUN_COLUMNS), _frame([], ROUTE_COLUMNS))


CARLA_KEYS = {
    "collisions_pedestrian": "Ped", "collisions_vehicle": "Veh", "collisions_layout": "Stat",
    "red_light": "Red", "outside_route_lanes": "OR", "route_dev": "Dev", "route_timeout": "TO",
    "vehicle_blocked": "Block",
}
_FLOAT = re.compile(r"\d+\.\d+|\d+")


def _carla_off_route_m(messages) -> float:
    """Metres off-route from "...outside its route lanes for about 12.3 meters (..%...)"."""
    total = 0.0
    for msg in messages or []:
        if isinstance(msg, dict):  # some forks store dicts
            total += float(msg.get("distance", msg.get("meters", 0.0)))
            continue
        m = _FLOAT.search(str(msg))
        if m:
            total += float(m.group(0))
    return total


def _carla_route(r: dict, i: int) -> dict:
    """One leaderboard record -> the route columns (see load_carla_json)."""
    sc, meta, inf = r.get("scores", {}), r.get("meta", {}), r.get("infractions", {})
    rc = float(sc.get("score_route", 0.0))
    length = float(meta.get("route_length", 0.0))
    row = {"route_id": r.get("route_id", i), "map_name": meta.get("town", ""),
           "weather": meta.get("weather", ""), "daylight": meta.get("daylight", ""),
           "length_m": length, "completion": rc / 100.0, "status": r.get("status", ""),
           "duration_s": float(meta.get("duration_game", 0.0) or 0.0),
           "DS": float(sc.get("score_composed", 0.0)), "RC": rc, "IS": float(sc.get("score_penalty", 0.0))}
    for ck, k in CARLA_KEYS.items():
        row[k] = len(inf.get(ck, []) or [])
    row["off_route_m"] = _carla_off_route_m(inf.get("outside_route_lanes"))
    row["km_driven"] = max(0.0, min(rc, 100.0)) / 100.0 * length / 1000.0
    return row


def load_carla_json(path, method: str | None = None, suite: str = "longest6", seed=None) -> Results:
    """One CARLA leaderboard 1.0 result file (``_checkpoint.records``) as one run.

    Per route: RC = ``score_route``, IS = ``score_penalty``, DS = ``score_composed`` (as the
    leaderboard scored them, stop-sign penalties included); infraction counts are the lengths
    of the ``infractions`` lists; km driven = score_route/100 x ``meta.route_length``; the
    off-route metres are parsed from the ``outside_route_lanes`` message. Suite per-km rates
    are then total / total km driven (TransFuser's corrected parser), not the leaderboard's
    own ``global_record`` (which sums per-route rates)."""
    path = Path(path)
    data = json.loads(path.read_text())
    records = (data.get("_checkpoint") or {}).get("records")
    if records is None:
        raise ValueError(f"{path}: not a CARLA leaderboard result file (no _checkpoint.records)")
    method = canonical_method(method or path.stem)
    run = f"{method}@{path.stem}" if seed is None else f"{method}@{seed}"
    ids = {"run": run, "method": method, "seed": seed, "suite": suite}
    rows = [{**ids, **_carla_route(r, i)} for i, r in enumerate(records)]
    routes = _frame(rows, ROUTE_COLUMNS)
    agg = summarize_routes(routes)
    agg.update({"run": run, "method": method, "fusion": method.split(",")[0], "seed": seed,
                "suite": suite, "source": str(path)})
    return Results(_frame([agg], RUN_COLUMNS), routes)


def summarize_routes(routes: pd.DataFrame) -> dict:
    """Suite metrics of a set of route rows: DS/RC/IS means, per-km rates (OR as % of km)."""
    km = float(routes["km_driven"].sum())
    denom = max(km, MIN_KM)
    out = {k: float(routes[k].mean()) for k in SCORES}
    for k in RATES:
        out[k] = (100.0 * routes["off_route_m"].sum() / 1000.0 / denom) if k == "OR" \
            else float(routes[k].sum()) / denom
    out["km_driven"] = km
    out["n_routes"] = len(routes)
    return out


def load_sources(sources, suite: str | None = None) -> Results:
    """Any mix of run directories / results roots, ``*.csv`` summaries and CARLA ``*.json``.

    A CARLA file may be given as ``METHOD=path.json`` or ``METHOD=path.json@SUITE``; several
    files of one method are its seeds, numbered in order."""
    runs, routes = [], []
    dirs = []
    carla_seen: dict = {}
    for src in sources:
        src = str(src)
        method = None
        if "=" in src and not Path(src).exists():
            method, src = src.split("=", 1)
        csuite = suite or "longest6"
        if "@" in src and not Path(src).exists():
            src, csuite = src.rsplit("@", 1)
        p = Path(src)
        if p.suffix.lower() == ".csv":
            res = load_csv(p)
        elif p.suffix.lower() == ".json" and p.name != "metrics.json":
            m = canonical_method(method or p.stem)
            seed = carla_seen.get((m, csuite), -1) + 1
            carla_seen[(m, csuite)] = seed
            res = load_carla_json(p, method=m, suite=csuite, seed=seed)
        else:
            dirs.append(p if p.name != "metrics.json" else p.parent)
            continue
        runs.append(res.runs)
        routes.append(res.routes)
    if dirs:
        res = load_runs(dirs)
        runs.append(res.runs)
        routes.append(res.routes)
    if not runs:
        return Results(_frame([], RUN_COLUMNS), _frame([], ROUTE_COLUMNS))
    runs_df = pd.concat([r for r in runs if len(r)] or runs[:1], ignore_index=True)
    routes_df = pd.concat([r for r in routes if len(r)] or routes[:1], ignore_index=True)
    return Results(runs_df, routes_df)


# --------------------------------------------------------------------------- statistics
def summarize(runs: pd.DataFrame, suite: str | None = None, metrics=METRICS) -> pd.DataFrame:
    """Mean, sample std (ddof=1; NaN for one seed) and seed count per (suite, method, metric).

    Long format: columns ``suite, method, metric, mean, std, n``."""
    df = runs if suite is None else runs[runs["suite"] == suite]
    rows = []
    for (s, m), g in df.groupby(["suite", "method"], sort=False):
        for k in metrics:
            v = pd.to_numeric(g[k], errors="coerce").dropna().to_numpy(float)
            rows.append({"suite": s, "method": m, "metric": k,
                         "mean": float(v.mean()) if len(v) else np.nan,
                         "std": float(v.std(ddof=1)) if len(v) > 1 else np.nan, "n": len(v)})
    return pd.DataFrame(rows, columns=["suite", "method", "metric", "mean", "std", "n"])


def _cells(routes: pd.DataFrame, suite: str, method: str, metric: str):
    """(numerator, denominator) matrices seeds x routes; denominator None for score means.

    Routes not evaluated by every seed are dropped."""
    g = routes[(routes["suite"] == suite) & (routes["method"] == method)].copy()
    if g.empty:
        raise ValueError(f"no per-route records for method {method!r} on suite {suite!r}")
    g["_seed"] = g["seed"].astype(str)
    g["_route"] = g["route_id"].astype(str)
    if metric in SCORES:
        num_col, den_col, scale = metric, None, 1.0
    elif metric == "OR":
        num_col, den_col, scale = "off_route_m", "km_driven", 0.1     # 100 x m / 1000
    else:
        num_col, den_col, scale = metric, "km_driven", 1.0
    num = g.pivot_table(index="_seed", columns="_route", values=num_col, aggfunc="mean")
    num = num.dropna(axis=1)
    N = num.to_numpy(float) * scale
    D = None
    if den_col:
        D = g.pivot_table(index="_seed", columns="_route", values=den_col, aggfunc="mean")[num.columns]
        D = D.to_numpy(float)
    return N, D, list(num.columns)


def _stat_from_cells(N, D):
    """A vectorised statistic of index samples over the cell matrices."""

    def stat(*idx, axis=-1):
        if len(idx) == 1:
            r = np.asarray(idx[0])
            n = N[:, r]                      # (S, ..., R)
            n = np.moveaxis(n, 0, -2)        # (..., S, R)
            if D is None:
                return n.mean(axis=(-1, -2))
            d = np.moveaxis(D[:, r], 0, -2)
            return n.sum(axis=(-1, -2)) / np.maximum(d.sum(axis=(-1, -2)), MIN_KM)
        r, s = np.asarray(idx[0]), np.asarray(idx[1])
        n = N[s[..., :, None], r[..., None, :]]     # (..., S, R)
        if D is None:
            return n.mean(axis=(-1, -2))
        d = D[s[..., :, None], r[..., None, :]]
        return n.sum(axis=(-1, -2)) / np.maximum(d.sum(axis=(-1, -2)), MIN_KM)

    return stat


def point_estimate(N, D) -> float:
    return float(N.mean()) if D is None else float(N.sum() / max(D.sum(), MIN_KM))


def bootstrap_ci(routes: pd.DataFrame, suite: str, method: str, metric: str, *, confidence=0.95,
                 n_resamples=2000, seed=0, over=("routes", "seeds")) -> tuple[float, float, float]:
    """(estimate, low, high): percentile bootstrap CI of a suite metric of one method, over
    routes and seeds (crossed resampling; see the module docstring). ``over=("routes",)``
    keeps the seeds fixed."""
    N, D, _ = _cells(routes, suite, method, metric)
    est = point_estimate(N, D)
    n_seeds, n_routes = N.shape
    use_seeds = "seeds" in over and n_seeds > 1
    if n_routes < 2:
        if not use_seeds:
            return est, np.nan, np.nan
        N, D = N.T, None if D is None else D.T     # one route: resample seeds only
        n_seeds, n_routes, use_seeds = 1, N.shape[1], False
    samples = [np.arange(n_routes)] + ([np.arange(n_seeds)] if use_seeds else [])
    res = stats.bootstrap(tuple(samples), _stat_from_cells(N, D), n_resamples=n_resamples,
                          vectorized=True, paired=False, confidence_level=confidence,
                          method="percentile", rng=np.random.default_rng(seed))
    return est, float(res.confidence_interval.low), float(res.confidence_interval.high)


def seed_ci(values, *, confidence=0.95, n_resamples=2000, seed=0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean over seeds (for sources without per-route data)."""
    v = np.asarray(pd.to_numeric(pd.Series(values), errors="coerce").dropna(), float)
    if len(v) < 2:
        return np.nan, np.nan
    res = stats.bootstrap((v,), np.mean, n_resamples=n_resamples, confidence_level=confidence,
                          method="percentile", rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _route_sums(routes, suite, method, metric):
    """Per route, averaged over the method's seeds: (numerator, denominator or None) Series."""
    N, D, cols = _cells(routes, suite, method, metric)
    num = pd.Series(N.mean(axis=0), index=cols)
    den = None if D is None else pd.Series(D.mean(axis=0), index=cols)
    return num, den


def paired_compare(routes: pd.DataFrame, suite: str, method: str, reference: str, metric: str = "DS", *,
                   confidence=0.95, n_resamples=4000, seed=0) -> dict:
    """The seed-aware paired test of ``metric(method) - metric(reference)`` (ablate.stats,
    docs/statistics.md): training seeds, routes and evaluation repeats all enter its variance.
    Returns the keys of `route_bootstrap_compare` plus the seed and repeat counts and a
    ``message`` when a side has one seed (its seed variance is not estimated)."""
    from ablate import stats as ST
    return ST.paired_test(routes, suite, method, reference, metric, confidence=confidence,
                          n_resamples=n_resamples, seed=seed).as_dict()


def route_bootstrap_compare(routes: pd.DataFrame, suite: str, method: str, reference: str, metric: str = "DS",
                            *, confidence=0.95, n_resamples=4000, seed=0) -> dict:
    """Paired bootstrap over routes only of ``metric(method) - metric(reference)``, each side
    averaged over its seeds first. It leaves out training-seed variance, so it overstates
    significance when seeds differ (tests/test_stats.py shows it); kept as the reference the
    seed-aware test is checked against.

    Returns ``{"metric", "method", "reference", "estimate", "reference_value", "diff",
    "ci_low", "ci_high", "p_value", "n_routes"}``."""
    na, da = _route_sums(routes, suite, method, metric)
    nb, db = _route_sums(routes, suite, reference, metric)
    common = na.index.intersection(nb.index)
    if len(common) < 2:
        raise ValueError(f"paired comparison needs >= 2 common routes, got {len(common)}")
    a, b = na[common].to_numpy(float), nb[common].to_numpy(float)
    if da is None:
        data = (a - b,)

        def stat(d, axis=-1):
            return d.mean(axis=axis)
        va, vb = a.mean(), b.mean()
    else:
        ka, kb = da[common].to_numpy(float), db[common].to_numpy(float)
        data = (a, ka, b, kb)

        def stat(x, kx, y, ky, axis=-1):
            return x.sum(axis=axis) / np.maximum(kx.sum(axis=axis), MIN_KM) - \
                y.sum(axis=axis) / np.maximum(ky.sum(axis=axis), MIN_KM)
        va, vb = a.sum() / max(ka.sum(), MIN_KM), b.sum() / max(kb.sum(), MIN_KM)
    diff = float(va - vb)
    res = stats.bootstrap(data, stat, n_resamples=n_resamples, vectorized=True, paired=True,
                          confidence_level=confidence, method="percentile",
                          rng=np.random.default_rng(seed))
    dist = np.asarray(res.bootstrap_distribution)
    extreme = np.sum(np.abs(dist - diff) >= abs(diff) - 1e-12 * max(1.0, abs(diff)))
    p = float((1 + extreme) / (len(dist) + 1)) if diff != 0 else 1.0
    return {"metric": metric, "method": method, "reference": reference, "estimate": float(va),
            "reference_value": float(vb), "diff": diff, "ci_low": float(res.confidence_interval.low),
            "ci_high": float(res.confidence_interval.high), "p_value": min(1.0, p),
            "n_routes": int(len(common))}


def table_frame(results: Results, suite: str, methods=None, *, ci: bool = False, confidence=0.95,
                n_resamples=2000, metrics=METRICS) -> pd.DataFrame:
    """Per method (rows, in order) and metric: ``<metric>``, ``<metric>_std``, ``<metric>_n``
    and, with ``ci``, ``<metric>_lo`` / ``<metric>_hi`` (route x seed bootstrap where route
    records exist, else a bootstrap over seeds)."""
    summ = summarize(results.runs, suite, metrics)
    methods = list(methods) if methods else results.methods(suite)
    have_routes = methods_with_routes(results, suite)
    rows = []
    for m in methods:
        s = summ[summ["method"] == m].set_index("metric")
        if s.empty:
            raise ValueError(f"no results for method {m!r} on suite {suite!r} "
                             f"(available: {', '.join(results.methods(suite)) or 'none'})")
        row = {"method": m}
        for k in metrics:
            row[k], row[f"{k}_std"], row[f"{k}_n"] = s.at[k, "mean"], s.at[k, "std"], s.at[k, "n"]
            if ci:
                if m in have_routes:
                    _, lo, hi = bootstrap_ci(results.routes, suite, m, k, confidence=confidence,
                                             n_resamples=n_resamples)
                else:
                    g = results.runs[(results.runs["suite"] == suite) & (results.runs["method"] == m)]
                    lo, hi = seed_ci(g[k], confidence=confidence, n_resamples=n_resamples)
                row[f"{k}_lo"], row[f"{k}_hi"] = lo, hi
        rows.append(row)
    return pd.DataFrame(rows).set_index("method")


def methods_with_routes(results: Results, suite: str) -> set:
    """Methods all of whose runs on ``suite`` have per-route records (so route-level CIs
    describe the same data as the means); the others get a bootstrap over seeds."""
    if not len(results.routes):
        return set()
    r = results.routes[results.routes["suite"] == suite]
    with_routes = set(zip(r["method"], r["run"]))
    runs = results.runs[results.runs["suite"] == suite]
    out = set()
    for m, g in runs.groupby("method"):
        if all((m, run) in with_routes for run in g["run"]):
            out.add(m)
    return out


def fmt(x, digits=2) -> str:
    return "--" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"
