"""Seed-aware statistics on a tidy per-route frame (no I/O); the scheme is in ``docs/statistics.md``.

Input: a routes frame as ``ablate.results.load_sources(...).routes`` returns it, one row per
(method, seed, suite, route_id[, repeat]) with the metric columns (``DS``, ``RC``, ``IS``, the
infraction counts, ``off_route_m``, ``km_driven``). ``repeat`` is optional: several evaluations
of one checkpoint on one route.

Model of one evaluation of method m, training seed s, route r, repeat k::

    y = mu_m + route_r + inter_mr + seed_ms + resid_msr + eval_msrk

The route effect is shared by all methods and cancels in a paired difference; the method x
route interaction, the training seed, the seed x route residual and the evaluation noise do not.

* ``paired_test`` — method minus reference: hierarchical bootstrap CI (seeds of each method
  independently, routes jointly, repeats within cells) and a two-sided t-test whose variance is
  the method-of-moments estimate of every term above (Satterthwaite degrees of freedom).
* ``method_components`` / ``pair_components`` — the variance components (ANOVA mean squares).
* ``detectable_difference`` / ``power_at`` / ``designs_reaching`` — power of the paired test for a
  design of seeds x routes x repeats.
* ``method_ci`` / ``seed_interval`` — one method's interval (seeds, routes, repeats) and a
  t-interval over seed-level values; metric ``ability:<name>`` is the success rate (%) of the
  scenario instances of an ability, a ratio of sums like the per-km rates (passed / attempted).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import pandas as pd
from scipy import optimize, stats

from ablate.sim.scoring import MIN_KM

SCORE_METRICS = ("DS", "RC", "IS")
ONE_SEED = "seed variance not estimated"
ABILITY = "ability:"          # metric "ability:<name>": % of attempted scenario instances passed


# --------------------------------------------------------------------------- cell arrays
@dataclass(frozen=True)
class Cells:
    """One method's evaluations as seeds x routes x repeats arrays.

    ``num`` holds the metric (scores) or the per-km numerator; ``den`` the km driven for rates
    (suite value = sum num / sum den, as ``ablate.sim.scoring.aggregate``) or None for scores."""

    num: np.ndarray
    den: np.ndarray | None
    seeds: tuple
    route_ids: tuple
    counts: bool = False      # den counts instances: a resample without any has no value (NaN)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.num.shape

    def value(self) -> float:
        if self.den is None:
            return float(self.num.mean())
        return float(self.num.sum() / max(self.den.sum(), MIN_KM))

    def linear(self) -> np.ndarray:
        """Values whose mean varies like the suite statistic: the metric itself for scores,
        the delta-method linearisation (num - rate x den) / mean den for ratios of sums."""
        if self.den is None:
            return self.num
        return (self.num - self.value() * self.den) / max(self.den.mean(), MIN_KM)

    def restrict(self, route_ids) -> Cells:
        pos = [self.route_ids.index(r) for r in route_ids]
        den = None if self.den is None else self.den[:, pos]
        return Cells(self.num[:, pos], den, self.seeds, tuple(route_ids), self.counts)


def _metric_columns(metric: str) -> tuple[str, str | None, float]:
    """(numerator column, denominator column or None, scale) of a suite metric."""
    if metric in SCORE_METRICS:
        return metric, None, 1.0
    if metric.startswith(ABILITY):
        name = metric[len(ABILITY):]
        return f"ok_{name}", f"n_{name}", 100.0
    if metric == "OR":
        return "off_route_m", "km_driven", 0.1      # 100 x (m / 1000) / km: % of the driven distance
    return metric, "km_driven", 1.0


def _pivot(g: pd.DataFrame, column: str, seeds, repeats) -> pd.DataFrame:
    t = g.pivot_table(index=["_seed", "_repeat"], columns="_route", values=column, aggfunc="mean")
    return t.reindex(pd.MultiIndex.from_product([seeds, repeats], names=["_seed", "_repeat"]))


def cells(routes: pd.DataFrame, suite: str, method: str, metric: str = "DS") -> Cells:
    """A method's seeds x routes x repeats arrays on ``suite``; routes that some seed or repeat
    lacks are dropped. Raises ValueError without records, or when seeds have different repeats."""
    g = routes[(routes["suite"] == suite) & (routes["method"] == method)]
    if g.empty:
        raise ValueError(f"no per-route records for method {method!r} on suite {suite!r}")
    g = g.assign(_seed=g["seed"].astype(str), _route=g["route_id"].astype(str),
                 _repeat=g["repeat"].astype(str) if "repeat" in g else "0")
    per_seed = g.groupby("_seed")["_repeat"].nunique()
    if per_seed.nunique() > 1:
        raise ValueError(f"{method!r} on {suite!r}: seeds have different numbers of repeats "
                         f"({dict(per_seed)}); evaluate every seed with the same repeats")
    seeds, repeats = sorted(g["_seed"].unique()), sorted(g["_repeat"].unique())
    num_col, den_col, scale = _metric_columns(metric)
    num = _pivot(g, num_col, seeds, repeats).dropna(axis=1)
    route_ids = tuple(num.columns)
    shape = (len(seeds), len(repeats), len(route_ids))
    n = num.to_numpy(float).reshape(shape).transpose(0, 2, 1) * scale
    d = None
    if den_col:
        den = _pivot(g, den_col, seeds, repeats)[list(route_ids)]
        d = den.to_numpy(float).reshape(shape).transpose(0, 2, 1)
    return Cells(n, d, tuple(seeds), route_ids, metric.startswith(ABILITY))


def paired_cells(routes, suite, method, reference, metric="DS") -> tuple[Cells, Cells]:
    """Both methods' cells restricted to the routes both drove (in the same order)."""
    a, b = cells(routes, suite, method, metric), cells(routes, suite, reference, metric)
    common = [r for r in a.route_ids if r in set(b.route_ids)]
    if len(common) < 2:
        raise ValueError(f"paired comparison needs >= 2 common routes, got {len(common)}")
    return a.restrict(common), b.restrict(common)


# --------------------------------------------------------------------------- mean squares
def mean_squares(y: np.ndarray) -> dict:
    """Two-way ANOVA of a (..., seeds, routes, repeats) array on the cell-mean scale.

    Expected values: ``seed`` R sd_seed^2 + c, ``route`` S sd_route^2 + c, ``resid`` c, with
    c = sd_resid^2 + sd_repeat^2 / K; ``repeat`` sd_repeat^2 (within cells). NaN where the
    design has one level. Batch dimensions in front are kept (vectorised simulations)."""
    n_seeds, n_routes, n_rep = y.shape[-3:]
    cell = y.mean(-1)
    grand = cell.mean((-2, -1), keepdims=True)
    seed_mean, route_mean = cell.mean(-1, keepdims=True), cell.mean(-2, keepdims=True)
    nan = np.full(cell.shape[:-2], np.nan)
    resid = cell - seed_mean - route_mean + grand
    within = y - cell[..., None]
    return {
        "seed": n_routes * ((seed_mean - grand) ** 2).sum((-2, -1)) / (n_seeds - 1) if n_seeds > 1 else nan,
        "route": n_seeds * ((route_mean - grand) ** 2).sum((-2, -1)) / (n_routes - 1),
        "resid": (resid ** 2).sum((-2, -1)) / ((n_seeds - 1) * (n_routes - 1)) if n_seeds > 1 else nan,
        "repeat": (within ** 2).sum((-3, -2, -1)) / (n_seeds * n_routes * (n_rep - 1)) if n_rep > 1 else nan,
    }


def _route_diff_ms(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
    """Variance over routes of the seed- and repeat-averaged per-route difference."""
    d = ya.mean((-3, -1)) - yb.mean((-3, -1))
    return d.var(axis=-1, ddof=1)


def _satterthwaite(terms) -> tuple[np.ndarray, np.ndarray]:
    """(sum, df) of a linear combination of mean squares given as (coefficient x MS, df) pairs."""
    var = sum(t for t, _ in terms)
    denom = sum(t ** 2 / df for t, df in terms)
    df = np.where(denom > 0, var ** 2 / np.where(denom > 0, denom, 1.0), np.inf)
    return var, df


def _interaction_terms(ms_d, resid_terms, n_routes) -> list:
    """The route-sampling term MS_d / R - sum MS_resid / (R S), kept only where positive."""
    keep = ms_d - sum(t for t, _ in resid_terms) > 0
    terms = [(np.where(keep, ms_d / n_routes, 0.0), n_routes - 1.0)]
    return terms + [(np.where(keep, -t / n_routes, 0.0), df) for t, df in resid_terms]


def paired_variance(ya: np.ndarray, yb: np.ndarray, pair_seeds: bool = False):
    """(variance, Satterthwaite df) of mean(ya) - mean(yb), routes paired; arrays (..., S, R, K).

    The seed-level term is each method's variance of a seed mean (MS_seed / (R S): training seed
    plus the residual averaged over routes), the experimental unit being the training seed; the
    route term adds the method x route interaction, clipped at zero. ``pair_seeds``: seed s of
    both methods form a pair (same labels), the seed-level term is that of the differences.
    With a one-seed method the seed term cannot be estimated: routes (and the other method's
    seed variance) only."""
    n_routes = ya.shape[-2]
    ca, cb = ya.mean(-1, keepdims=True), yb.mean(-1, keepdims=True)   # repeats averaged per cell
    groups = [ca - cb] if pair_seeds else [ca, cb]
    ms_d = _route_diff_ms(ca, cb)
    if min(ca.shape[-3], cb.shape[-3]) < 2:
        return _one_seed_variance(ms_d, groups, n_routes)
    ms = [mean_squares(y) for y in groups]
    return variance_from_ms(ms_d, [m["seed"] for m in ms], [m["resid"] for m in ms],
                            [y.shape[-3] for y in groups], n_routes)


def variance_from_ms(ms_d, seed_ms, resid_ms, n_seeds, n_routes):
    """The test's (variance, df) from its mean squares: per seed group MS_seed and MS_resid
    (one group when seeds are paired, two when independent) and MS_d of the per-route difference."""
    seed_terms = [(m / (n_routes * s), s - 1.0) for m, s in zip(seed_ms, n_seeds)]
    resid_terms = [(m / s, (s - 1.0) * (n_routes - 1.0)) for m, s in zip(resid_ms, n_seeds)]
    return _satterthwaite(seed_terms + _interaction_terms(ms_d, resid_terms, n_routes))


def _one_seed_variance(ms_d, groups, n_routes):
    """Routes-only variance plus the pure seed variance of a method that has several seeds."""
    terms = [(ms_d / n_routes, n_routes - 1.0)]
    for y in groups:
        n_seeds = y.shape[-3]
        if n_seeds > 1:
            ms = mean_squares(y)
            keep = ms["seed"] > ms["resid"]
            scale = 1.0 / (n_routes * n_seeds)
            terms += [(np.where(keep, ms["seed"] * scale, 0.0), n_seeds - 1.0),
                      (np.where(keep, -ms["resid"] * scale, 0.0), (n_seeds - 1.0) * (n_routes - 1.0))]
    return _satterthwaite(terms)


def paired_t(diff, ya: np.ndarray, yb: np.ndarray, pair_seeds: bool = False):
    """(standard error, df, two-sided p) of a paired difference; vectorised over batch dims."""
    var, df = paired_variance(ya, yb, pair_seeds)
    se = np.sqrt(var)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(se > 0, np.abs(diff) / np.where(se > 0, se, 1.0), np.where(diff == 0, 0.0, np.inf))
    return se, df, 2.0 * stats.t.sf(t, df)


# --------------------------------------------------------------------------- bootstrap
def _resample(c: Cells, seeds_idx: np.ndarray, routes_idx: np.ndarray, rng: np.random.Generator):
    """Resampled (num, den) sums over seeds x routes x repeats, one per row of the index arrays."""
    n_boot, n_seeds = seeds_idx.shape
    n_routes, n_rep = c.shape[1:]
    s, r = seeds_idx[:, :, None, None], routes_idx[:, None, :, None]
    k = rng.integers(0, n_rep, (n_boot, n_seeds, n_routes, n_rep)) if n_rep > 1 else 0
    num = c.num[s, r, k].sum((1, 2, 3))
    den = None if c.den is None else c.den[s, r, k].sum((1, 2, 3))
    return num, den


def _stat(num, den, n_cells):
    return num / n_cells if den is None else num / np.maximum(den, MIN_KM)


def bootstrap_diff(a: Cells, b: Cells, n_resamples=4000, seed=0, pair_seeds=False) -> np.ndarray:
    """Hierarchical bootstrap of value(a) - value(b): route indices drawn once for both methods
    (paired), seeds drawn per method (or once for both with ``pair_seeds``), repeats within
    each drawn cell."""
    rng = np.random.default_rng(seed)
    routes_idx = rng.integers(0, a.shape[1], (n_resamples, a.shape[1]))
    seeds_a = rng.integers(0, a.shape[0], (n_resamples, a.shape[0]))
    seeds_b = seeds_a if pair_seeds else rng.integers(0, b.shape[0], (n_resamples, b.shape[0]))
    na, da = _resample(a, seeds_a, routes_idx, rng)
    nb, db = _resample(b, seeds_b, routes_idx, rng)
    return _stat(na, da, np.prod(a.shape)) - _stat(nb, db, np.prod(b.shape))


def bootstrap_value(c: Cells, n_resamples=2000, seed=0) -> np.ndarray:
    """Hierarchical bootstrap distribution of one method's suite value."""
    rng = np.random.default_rng(seed)
    routes_idx = rng.integers(0, c.shape[1], (n_resamples, c.shape[1]))
    seeds_idx = rng.integers(0, c.shape[0], (n_resamples, c.shape[0]))
    num, den = _resample(c, seeds_idx, routes_idx, rng)
    dist = _stat(num, den, np.prod(c.shape))
    return np.where(den > 0, dist, np.nan) if c.counts else dist


def _percentile(dist, confidence) -> tuple[float, float]:
    """Percentile interval; NaN draws (resamples without instances) are left out."""
    tail = 50.0 * (1.0 - confidence)
    if np.isnan(dist).all():
        return np.nan, np.nan
    lo, hi = np.nanpercentile(dist, [tail, 100.0 - tail])
    return float(lo), float(hi)


# --------------------------------------------------------------------------- paired test
@dataclass(frozen=True)
class PairedResult:
    """Method minus reference on one suite and metric.

    ``ci_low``/``ci_high``: hierarchical bootstrap percentile CI; ``p_value``: two-sided t-test
    (variance components, Satterthwaite ``df``); ``p_bootstrap``: the bootstrap p, for reference;
    ``seed_pairing``: "label" (seed s of both methods paired) or "independent"."""

    metric: str
    suite: str
    method: str
    reference: str
    estimate: float
    reference_value: float
    diff: float
    ci_low: float
    ci_high: float
    p_value: float
    se: float
    df: float
    p_bootstrap: float
    n_seeds_method: int
    n_seeds_reference: int
    n_routes: int
    n_repeats_method: int
    n_repeats_reference: int
    seed_pairing: str
    seed_variance_estimated: bool
    message: str

    def as_dict(self) -> dict:
        """The keys of ``ablate.results.paired_compare`` plus the seed-aware extras."""
        return asdict(self)


def _one_seed_message(method, reference, n_a, n_b) -> str:
    single = [m for m, n in ((method, n_a), (reference, n_b)) if n < 2]
    if not single:
        return ""
    return (f"{ONE_SEED} for {' and '.join(single)} (one seed): "
            "the p-value and CI cover routes and repeats only")


def seeds_pairable(a: Cells, b: Cells) -> bool:
    """Same seed labels, at least two: in this project seed s also seeds the evaluation traffic,
    so seed s of two methods drove the same traffic and their difference cancels it."""
    return a.seeds == b.seeds and len(a.seeds) > 1


def _resolve_pairing(a: Cells, b: Cells, seeds: str) -> bool:
    if seeds not in ("auto", "label", "independent"):
        raise ValueError(f"seeds must be auto, label or independent, got {seeds!r}")
    if seeds == "label" and not seeds_pairable(a, b):
        raise ValueError(f"seed labels differ ({a.seeds} vs {b.seeds}): cannot pair seeds by label")
    return seeds != "independent" and seeds_pairable(a, b)


def paired_test(routes: pd.DataFrame, suite: str, method: str, reference: str, metric: str = "DS", *,
                seeds="independent", confidence=0.95, n_resamples=4000, seed=0) -> PairedResult:
    """Seed-aware paired comparison of ``metric(method) - metric(reference)`` on the routes both
    drove. ``seeds``: "independent" resamples each method's seeds on its own; "label" pairs seed s
    of both methods (same evaluation traffic in this project), "auto" pairs when both have the
    same (>= 2) seed labels."""
    a, b = paired_cells(routes, suite, method, reference, metric)
    return compare_cells(a, b, metric=metric, suite=suite, method=method, reference=reference, seeds=seeds,
                         confidence=confidence, n_resamples=n_resamples, seed=seed)


def compare_cells(a: Cells, b: Cells, *, metric="DS", suite="", method="a", reference="b",
                  seeds="independent", confidence=0.95, n_resamples=4000, seed=0) -> PairedResult:
    """``paired_test`` on cell arrays with the same routes."""
    pair = _resolve_pairing(a, b, seeds)
    va, vb = a.value(), b.value()
    diff = va - vb
    se, df, p = paired_t(diff, a.linear(), b.linear(), pair)
    dist = bootstrap_diff(a, b, n_resamples, seed, pair)
    lo, hi = _percentile(dist, confidence)
    extreme = np.sum(np.abs(dist - diff) >= abs(diff) - 1e-12 * max(1.0, abs(diff)))
    p_boot = 1.0 if diff == 0 else min(1.0, float((1 + extreme) / (len(dist) + 1)))
    (n_a, n_routes, k_a), (n_b, _, k_b) = a.shape, b.shape
    return PairedResult(metric, suite, method, reference, va, vb, float(diff), lo, hi, float(p), float(se),
                        float(df), p_boot, n_a, n_b, n_routes, k_a, k_b, "label" if pair else "independent",
                        n_a > 1 and n_b > 1, _one_seed_message(method, reference, n_a, n_b))


# --------------------------------------------------------------------------- variance components
@dataclass(frozen=True)
class MethodComponents:
    """Variance components of one method's evaluations (metric units squared).

    ``route_var``: route-to-route (route + method x route; with one seed it keeps the residual);
    ``seed_var``: training seed; ``resid_var``: seed x route residual of one evaluation
    (evaluation noise included); ``repeat_var``: evaluation noise alone (NaN without repeats)."""

    method: str
    n_seeds: int
    n_routes: int
    n_repeats: int
    route_var: float
    seed_var: float
    resid_var: float
    repeat_var: float

    def sd(self, name: str) -> float:
        return math.sqrt(getattr(self, f"{name}_var"))


@dataclass(frozen=True)
class DiffComponents:
    """Variance components of a paired per-route difference (method minus reference).

    ``interaction_var``: of the two methods' route effects' difference (no seed averages it);
    ``seed_var``: training-seed variance of the difference; ``resid_var``: seed x route residual
    of one evaluation of the difference; ``repeat_var``: the part of ``resid_var`` that is
    evaluation noise (NaN: not measured); ``paired``: estimated on seed pairs (same labels)."""

    interaction_var: float
    seed_var: float
    resid_var: float
    repeat_var: float = float("nan")
    paired: bool = True

    def sd(self, name: str) -> float:
        return math.sqrt(getattr(self, f"{name}_var"))

    @property
    def pair_resid_var(self) -> float:
        """Of one seed pair's per-route difference, seed effects removed (interaction + residual)."""
        return self.interaction_var + self.resid_var


def _clip(x: float) -> float:
    return max(0.0, x) if np.isfinite(x) else np.nan


def components_of(y: np.ndarray, method: str = "") -> MethodComponents:
    """Method-of-moments components of a seeds x routes x repeats array (clipped at zero):
    seed = (MS_seed - MS_resid) / R, route = (MS_route - MS_resid) / S, residual of one
    evaluation = MS_resid + repeat (1 - 1/K), repeat = MS within cells."""
    n_seeds, n_routes, n_rep = y.shape
    ms = {k: float(v) for k, v in mean_squares(y).items()}
    repeat = ms["repeat"]
    resid = ms["resid"] + (0.0 if n_rep == 1 else repeat * (1.0 - 1.0 / n_rep))
    base = ms["resid"] if n_seeds > 1 else 0.0
    return MethodComponents(method, n_seeds, n_routes, n_rep, route_var=_clip((ms["route"] - base) / n_seeds),
                            seed_var=_clip((ms["seed"] - ms["resid"]) / n_routes), resid_var=_clip(resid),
                            repeat_var=repeat)


def method_components(routes, suite, method, metric="DS") -> MethodComponents:
    return components_of(cells(routes, suite, method, metric).linear(), method)


def diff_components_of(ya: np.ndarray, yb: np.ndarray, pair_seeds: bool) -> DiffComponents:
    """Components of the paired difference from both methods' arrays (same routes). Paired:
    the ANOVA of the per-seed-pair difference (repeats averaged per cell, their variances
    added); independent: each method's components added, the interaction from the per-route
    difference of seed means minus the residual that those means carry."""
    ca, cb = components_of(ya), components_of(yb)
    repeat = ca.repeat_var + cb.repeat_var
    if pair_seeds:
        d = ya.mean(-1, keepdims=True) - yb.mean(-1, keepdims=True)
        cd = components_of(d)
        rep_in_cells = 0.0 if not np.isfinite(repeat) else repeat - ca.repeat_var / ya.shape[-1] - \
            cb.repeat_var / yb.shape[-1]                       # back to one evaluation per cell
        return DiffComponents(cd.route_var, cd.seed_var, cd.resid_var + rep_in_cells, repeat, True)
    cell_resid = [mean_squares(y.mean(-1, keepdims=True))["resid"] / y.shape[0] for y in (ya, yb)]
    inter = float(_route_diff_ms(ya, yb)) - float(sum(cell_resid))
    return DiffComponents(_clip(inter), ca.seed_var + cb.seed_var, ca.resid_var + cb.resid_var, repeat, False)


def pair_components(routes, suite, method, reference, metric="DS", seeds="independent") -> DiffComponents:
    """Components of ``method - reference``; NaN terms when either method has one seed."""
    a, b = paired_cells(routes, suite, method, reference, metric)
    return diff_components_of(a.linear(), b.linear(), _resolve_pairing(a, b, seeds))


def estimated(comp: DiffComponents) -> bool:
    return bool(np.isfinite([comp.interaction_var, comp.seed_var, comp.resid_var]).all())


def pooled(components) -> DiffComponents:
    """Mean of each component over the comparisons whose components are all estimated."""
    ok = [c for c in components if estimated(c)]
    if not ok:
        raise ValueError("no comparison with >= 2 seeds on both sides: components not estimated")
    rep = [c.repeat_var for c in ok]
    return DiffComponents(*(float(np.mean([getattr(c, f) for c in ok]))
                            for f in ("interaction_var", "seed_var", "resid_var")),
                          repeat_var=float(np.mean(rep)) if np.isfinite(rep).all() else np.nan,
                          paired=all(c.paired for c in ok))


def with_repeat_share(comp: DiffComponents, share: float) -> DiffComponents:
    """Attribute ``share`` of the residual to evaluation noise when repeats were not measured."""
    if np.isfinite(comp.repeat_var):
        return comp
    return replace(comp, repeat_var=share * comp.resid_var)


# --------------------------------------------------------------------------- power
@dataclass(frozen=True)
class Design:
    """Seeds per method, routes (shared), evaluation repeats per (seed, route)."""

    n_seeds: int
    n_routes: int
    n_repeats: int = 1


def _expected_ms(comp: DiffComponents, design: Design) -> tuple[float, float, float, int]:
    """Expected (MS_seed, MS_resid) of each seed group and MS_d under ``design``, and the number
    of groups (1 paired, 2 independent: the two methods share the components equally)."""
    s, k = design.n_seeds, design.n_repeats
    rep = comp.repeat_var if np.isfinite(comp.repeat_var) else 0.0
    cell_resid = comp.resid_var - rep + rep / k              # of the difference, repeats averaged
    groups = 1 if comp.paired else 2
    seed_ms = (design.n_routes * comp.seed_var + cell_resid) / groups
    return seed_ms, cell_resid / groups, comp.interaction_var + cell_resid / s, groups


def diff_variance(comp: DiffComponents, design: Design) -> float:
    """Var of the paired difference of means:
    interaction / R + seed / S + (resid - repeat) / (S R) + repeat / (S R K)."""
    s, r = design.n_seeds, design.n_routes
    seed_ms, _, _, groups = _expected_ms(comp, design)
    return float(comp.interaction_var / r + groups * seed_ms / (r * s))


def _test_draws(comp: DiffComponents, design: Design, alpha: float, n_draws: int):
    """(z, critical |diff| per draw) of the t-test under ``design``: the mean squares drawn from
    their scaled chi-square laws (independent of the mean in a balanced Gaussian design), the
    test's variance and df computed from them exactly as ``paired_variance`` does."""
    rng = np.random.default_rng(0)                      # common draws: power is monotone in delta
    s, r = design.n_seeds, design.n_routes
    seed_ms, resid_ms, d_ms, groups = _expected_ms(comp, design)

    def scaled(mean, df):
        return mean * rng.chisquare(df, n_draws) / df

    seeds = [scaled(seed_ms, s - 1) for _ in range(groups)]
    resids = [scaled(resid_ms, (s - 1) * (r - 1)) for _ in range(groups)]
    var, df = variance_from_ms(scaled(d_ms, r - 1), seeds, resids, [s] * groups, r)
    return rng.standard_normal(n_draws), stats.t.ppf(1.0 - alpha / 2.0, df) * np.sqrt(var)


def power_at(delta: float, comp: DiffComponents, design: Design, alpha=0.05, approx="t",
             n_draws=20000) -> float:
    """Power of the two-sided paired test at a true difference ``delta``: ``approx="t"`` the
    seed-aware t-test as run (its estimated variance and df drawn ``n_draws`` times),
    ``"normal"`` a test with the variance known."""
    se = math.sqrt(diff_variance(comp, design))
    if approx == "normal":
        crit = stats.norm.ppf(1.0 - alpha / 2.0)
        return float(stats.norm.sf(crit - delta / se) + stats.norm.cdf(-crit - delta / se))
    z, crit = _test_draws(comp, design, alpha, n_draws)
    return float(np.mean(np.abs(delta + se * z) > crit))


def detectable_difference(comp: DiffComponents, design: Design, alpha=0.05, power=0.8, approx="t") -> float:
    """Smallest true difference the test detects with probability ``power``."""
    if design.n_seeds < 2:
        raise ValueError("a design needs >= 2 seeds per method to estimate seed variance")
    se = math.sqrt(diff_variance(comp, design))
    if se == 0:
        return 0.0
    if approx == "normal":
        return float(se * (stats.norm.ppf(1.0 - alpha / 2.0) + stats.norm.ppf(power)))
    z, crit = _test_draws(comp, design, alpha, 20000)
    gap = lambda d: np.mean(np.abs(d + se * z) > crit) - power  # noqa: E731 - brentq's target
    upper = se
    while gap(upper) < 0:                                # bracket: double until power is reached
        upper *= 2.0
    return float(optimize.brentq(gap, 0.0, upper, xtol=1e-4 * se))


def designs_reaching(delta: float, comp: DiffComponents, n_routes: int, seeds=range(2, 21),
                     repeats=(1, 2, 4, 8), alpha=0.05, power=0.8, approx="t") -> list[tuple[Design, float]]:
    """Per repeat count, the fewest seeds whose detectable difference is <= ``delta`` (routes
    fixed by the suite), with that difference; repeat counts that never reach it are left out.
    Bisection over ``seeds``: the detectable difference falls as seeds are added."""
    seeds, out = sorted(seeds), []
    for k in repeats:
        def detectable(s, k=k):
            return detectable_difference(comp, Design(s, n_routes, k), alpha, power, approx)
        if detectable(seeds[-1]) > delta:
            continue
        lo, hi = 0, len(seeds) - 1                       # seeds[hi] reaches delta
        while lo < hi:
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if detectable(seeds[mid]) <= delta else (mid + 1, hi)
        out.append((Design(seeds[hi], n_routes, k), detectable(seeds[hi])))
    return out


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (NaN kept out of the family and
    returned as NaN): rejecting where the adjusted p <= alpha keeps the family-wise error rate at
    alpha for any dependence between the tests."""
    p = np.asarray(p_values, float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    order = ok[np.argsort(p[ok], kind="stable")]
    steps = (len(order) - np.arange(len(order))) * p[order]
    out[order] = np.minimum(1.0, np.maximum.accumulate(steps))
    return out


# --------------------------------------------------------------------------- one method
def method_ci(routes, suite, method, metric="DS", *, confidence=0.95, n_resamples=2000,
              seed=0) -> tuple[float, float, float]:
    """(estimate, low, high): hierarchical bootstrap (seeds, routes, repeats) of one method's value."""
    c = cells(routes, suite, method, metric)
    return (c.value(), *_percentile(bootstrap_value(c, n_resamples, seed), confidence))


def seed_interval(values, confidence=0.95) -> tuple[float, float]:
    """t-interval of the mean over seeds (sources without per-route records); NaN with one seed."""
    v = np.asarray(pd.to_numeric(pd.Series(values), errors="coerce").dropna(), float)
    if len(v) < 2:
        return np.nan, np.nan
    half = stats.t.ppf(0.5 + confidence / 2.0, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return float(v.mean() - half), float(v.mean() + half)
