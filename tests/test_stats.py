"""Seed-aware statistics (ablate.stats) on synthetic per-route frames with known components."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from ablate import results as R
from ablate import stats as S


def simulate(rng, n, n_seeds, n_routes, *, seed_sd, resid_sd, inter_sd=0.0, shared_sd=0.0, delta=0.0,
             n_repeats=1, repeat_sd=0.0, route_sd=30.0):
    """n studies of two methods as (n, seeds, routes, repeats) arrays; the *_sd are those of the
    difference (each method gets half the variance); ``shared_sd``: traffic common to seed s of both."""
    half = 1.0 / math.sqrt(2.0)
    route = rng.normal(0, route_sd, (n, 1, 1, n_routes, 1))
    inter = rng.normal(0, inter_sd * half, (n, 2, 1, n_routes, 1))
    shared = rng.normal(0, shared_sd, (n, 1, n_seeds, n_routes, 1))
    seed = rng.normal(0, seed_sd * half, (n, 2, n_seeds, 1, 1))
    resid = rng.normal(0, resid_sd * half, (n, 2, n_seeds, n_routes, 1))
    rep = rng.normal(0, repeat_sd * half, (n, 2, n_seeds, n_routes, n_repeats))
    y = 50.0 + route + inter + shared + seed + resid + rep
    y[:, 0] += delta
    return y[:, 0], y[:, 1]


def tidy(arrays: dict, suite="longest6") -> pd.DataFrame:
    """A routes frame from {method: (seeds, routes, repeats) array}; a repeat column when K > 1."""
    rows = []
    for method, y in arrays.items():
        for (s, r, k), v in np.ndenumerate(y):
            rows.append({"run": f"{method}-s{s}", "method": method, "seed": s, "suite": suite, "route_id": r,
                         "repeat": k, "DS": v, "km_driven": 1.0})
    df = pd.DataFrame(rows)
    return df if any(y.shape[2] > 1 for y in arrays.values()) else df.drop(columns="repeat")


def with_seed_effects(rng, effects_a, effects_b, n_routes=36, resid_sd=5.0):
    """Two methods with no true difference and the given per-seed offsets."""
    route = rng.normal(50, 30, n_routes)
    arrays = {}
    for name, eff in (("a", effects_a), ("b", effects_b)):
        eff = np.asarray(eff, float)[:, None, None]
        arrays[name] = route[None, :, None] + eff + rng.normal(0, resid_sd, (len(eff), n_routes, 1))
    return tidy(arrays)


# --------------------------------------------------------------------------- old vs new
def test_large_seed_variance_route_only_test_claims_significance_and_new_test_does_not():
    df = with_seed_effects(np.random.default_rng(0), [20.0, -5.0, 3.0], [-4.0, 8.0, -10.0])
    old = R.route_bootstrap_compare(df, "longest6", "a", "b", "DS", n_resamples=2000)
    new = S.paired_test(df, "longest6", "a", "b", "DS", n_resamples=2000)
    assert old["diff"] == pytest.approx(new.diff)
    assert old["p_value"] < 0.01                   # the seed offsets read as a method effect
    assert new.p_value > 0.2
    assert new.ci_low < 0 < new.ci_high and not old["ci_low"] < 0 < old["ci_high"]


@pytest.mark.parametrize("seeds", ["label", "independent"])
def test_no_seed_variance_both_tests_agree(seeds):
    rng = np.random.default_rng(1)
    for delta, significant in ((0.0, False), (15.0, True)):
        ya, yb = simulate(rng, 1, 3, 36, seed_sd=0.0, resid_sd=15.0, delta=delta)
        df = tidy({"a": ya[0], "b": yb[0]})
        old = R.route_bootstrap_compare(df, "longest6", "a", "b", "DS", n_resamples=2000)
        new = S.paired_test(df, "longest6", "a", "b", "DS", seeds=seeds, n_resamples=2000)
        assert new.diff == pytest.approx(old["diff"])
        assert (old["p_value"] < 0.05) == (new.p_value < 0.05) == significant
        old_se = (old["ci_high"] - old["ci_low"]) / 3.92
        assert 0.6 < new.se / old_se < 1.6


# --------------------------------------------------------------------------- calibration
NULL_CASES = [(0.0, 0.0, 0.0), (4.0, 0.0, 16.0), (8.0, 8.0, 0.0), (8.0, 16.0, 0.0), (16.0, 0.0, 0.0)]


def null_rejection_rate(pair, seed_sd, inter_sd, shared_sd, n=4000):
    ya, yb = simulate(np.random.default_rng(2), n, 3, 36, seed_sd=seed_sd, resid_sd=23.0, inter_sd=inter_sd,
                      shared_sd=shared_sd)
    _, _, p = S.paired_t(ya.mean((1, 2, 3)) - yb.mean((1, 2, 3)), ya, yb, pair)
    return float((p < 0.05).mean())                # binomial sd 0.0035 at 4000 studies


@pytest.mark.parametrize("seed_sd,inter_sd,shared_sd", NULL_CASES)
def test_false_positive_rate_at_most_alpha_with_3_seeds_x_36_routes(seed_sd, inter_sd, shared_sd):
    rate = null_rejection_rate(False, seed_sd, inter_sd, shared_sd)
    assert 0.01 <= rate <= 0.05                    # a test that never rejects is not calibrated either


@pytest.mark.parametrize("seed_sd,inter_sd,shared_sd", NULL_CASES[:3] + NULL_CASES[4:])
def test_label_paired_false_positive_rate(seed_sd, inter_sd, shared_sd):
    """Label pairing is a t-test on 3 seed differences (exact when the seed term dominates, so
    up to 2 binomial sd above alpha); a large interaction makes it liberal (docs/statistics.md)."""
    assert 0.01 <= null_rejection_rate(True, seed_sd, inter_sd, shared_sd) <= 0.057


def test_route_only_variance_is_anticonservative_under_seed_variance():
    """The same simulation through the old decomposition (seed means per route, routes only)."""
    ya, yb = simulate(np.random.default_rng(3), 4000, 3, 36, seed_sd=8.0, resid_sd=23.0)
    d = ya.mean((1, 3)) - yb.mean((1, 3))
    t = d.mean(-1) / (d.std(-1, ddof=1) / 6.0)
    assert (2 * sps.t.sf(np.abs(t), 35) < 0.05).mean() > 0.15


def test_frame_path_matches_vectorised_path():
    ya, yb = simulate(np.random.default_rng(4), 5, 3, 12, seed_sd=5.0, resid_sd=10.0, inter_sd=4.0)
    _, _, p = S.paired_t(ya.mean((1, 2, 3)) - yb.mean((1, 2, 3)), ya, yb, True)
    for i in range(5):
        res = S.paired_test(tidy({"a": ya[i], "b": yb[i]}), "longest6", "a", "b", seeds="label",
                            n_resamples=200)
        assert res.seed_pairing == "label" and res.p_value == pytest.approx(p[i], rel=1e-9)


# --------------------------------------------------------------------------- components
def test_method_components_recovered():
    rng = np.random.default_rng(5)
    route = rng.normal(0, 30, (1, 200, 1))
    seed = rng.normal(0, 6, (20, 1, 1))
    y = 50 + route + seed + rng.normal(0, 20, (20, 200, 1)) + rng.normal(0, 10, (20, 200, 3))
    c = S.method_components(tidy({"m": y}), "longest6", "m")
    assert (c.n_seeds, c.n_routes, c.n_repeats) == (20, 200, 3)
    assert c.sd("route") == pytest.approx(30, rel=0.15)
    assert c.sd("seed") == pytest.approx(6, rel=0.35)         # 20 seeds: the seed sd is the loosest
    assert c.sd("resid") == pytest.approx(math.hypot(20, 10), rel=0.05)
    assert c.sd("repeat") == pytest.approx(10, rel=0.05)


@pytest.mark.parametrize("pair", [False, True])
def test_difference_components_recovered(pair):
    ya, yb = simulate(np.random.default_rng(6), 1, 20, 200, seed_sd=8.0, resid_sd=23.0, inter_sd=10.0,
                      n_repeats=2, repeat_sd=12.0)
    c = S.diff_components_of(ya[0], yb[0], pair)
    assert c.paired == pair
    assert c.sd("interaction") == pytest.approx(10, rel=0.2)
    assert c.sd("seed") == pytest.approx(8, rel=0.35)
    assert c.sd("resid") == pytest.approx(math.hypot(23, 12), rel=0.05)
    assert c.sd("repeat") == pytest.approx(12, rel=0.05)


def test_label_pairing_removes_shared_traffic():
    ya, yb = simulate(np.random.default_rng(7), 1, 10, 100, seed_sd=0.0, resid_sd=10.0, shared_sd=20.0)
    df = tidy({"a": ya[0], "b": yb[0]})
    paired = S.pair_components(df, "longest6", "a", "b", seeds="label")
    independent = S.pair_components(df, "longest6", "a", "b", seeds="independent")
    assert paired.sd("resid") == pytest.approx(10, rel=0.1)
    assert independent.sd("resid") == pytest.approx(math.hypot(10, 20 * math.sqrt(2)), rel=0.1)
    p_lab = S.paired_test(df, "longest6", "a", "b", seeds="label", n_resamples=1000)
    p_ind = S.paired_test(df, "longest6", "a", "b", seeds="independent", n_resamples=1000)
    assert p_lab.ci_high - p_lab.ci_low < 0.6 * (p_ind.ci_high - p_ind.ci_low)


# --------------------------------------------------------------------------- power
@pytest.mark.parametrize("pair,n_seeds,comp", [
    (True, 5, S.DiffComponents(25.0, 16.0, 529.0, paired=True)),
    (False, 3, S.DiffComponents(0.0, 36.0, 529.0, paired=False)),
    (False, 10, S.DiffComponents(9.0, 4.0, 529.0, paired=False)),
])
def test_power_formula_matches_simulation(pair, n_seeds, comp):
    design = S.Design(n_seeds, 36)
    delta = S.detectable_difference(comp, design)
    assert S.power_at(delta, comp, design) == pytest.approx(0.8, abs=1e-3)
    ya, yb = simulate(np.random.default_rng(8), 3000, n_seeds, 36, seed_sd=comp.sd("seed"),
                      resid_sd=comp.sd("resid"), inter_sd=comp.sd("interaction"), delta=delta)
    _, _, p = S.paired_t(ya.mean((1, 2, 3)) - yb.mean((1, 2, 3)), ya, yb, pair)
    assert (p < 0.05).mean() == pytest.approx(0.8, abs=0.06)


def test_power_variance_formula_and_repeats():
    comp = S.DiffComponents(interaction_var=4.0, seed_var=9.0, resid_var=400.0, repeat_var=100.0)
    d = S.Design(3, 36, 4)
    assert S.diff_variance(comp, d) == pytest.approx(4 / 36 + 9 / 3 + 300 / (3 * 36) + 100 / (3 * 36 * 4))
    more = [S.detectable_difference(comp, S.Design(s, 36, k)) for s, k in ((3, 1), (3, 4), (6, 1))]
    assert more[0] > more[1] and more[0] > more[2]
    normal = S.detectable_difference(comp, d, approx="normal")
    assert normal == pytest.approx((1.959964 + 0.841621) * math.sqrt(S.diff_variance(comp, d)), rel=1e-4)
    assert S.detectable_difference(comp, d) > normal       # the t-test pays for estimating the variance


def test_designs_reaching_delta_are_minimal():
    comp = S.DiffComponents(interaction_var=0.0, seed_var=16.0, resid_var=529.0, repeat_var=200.0)
    reach = S.designs_reaching(8.0, comp, 36, range(2, 31), (1, 4))
    assert [d.n_repeats for d, _ in reach] == [1, 4]
    for design, value in reach:
        assert value <= 8.0
        fewer = S.Design(design.n_seeds - 1, 36, design.n_repeats)
        assert S.detectable_difference(comp, fewer) > 8.0
    assert reach[1][0].n_seeds <= reach[0][0].n_seeds
    assert S.designs_reaching(0.5, comp, 36, range(2, 5)) == []
    with pytest.raises(ValueError):
        S.detectable_difference(comp, S.Design(1, 36))


def test_repeat_share_only_fills_unmeasured_repeats():
    comp = S.DiffComponents(0.0, 9.0, 400.0)
    assert S.with_repeat_share(comp, 0.5).repeat_var == 200.0
    measured = S.DiffComponents(0.0, 9.0, 400.0, 50.0)
    assert S.with_repeat_share(measured, 0.5).repeat_var == 50.0


# --------------------------------------------------------------------------- flags, frames, metrics
def test_one_seed_is_flagged():
    ya, yb = simulate(np.random.default_rng(9), 1, 3, 20, seed_sd=4.0, resid_sd=10.0)
    df = tidy({"a": ya[0][:1], "b": yb[0]})
    res = S.paired_test(df, "longest6", "a", "b", n_resamples=200)
    assert not res.seed_variance_estimated and (res.n_seeds_method, res.n_seeds_reference) == (1, 3)
    assert S.ONE_SEED in res.message and "a" in res.message and res.seed_pairing == "independent"
    assert math.isnan(S.pair_components(df, "longest6", "a", "b").seed_var)
    both = S.paired_test(tidy({"a": ya[0], "b": yb[0]}), "longest6", "a", "b", n_resamples=200)
    assert both.seed_variance_estimated and both.message == ""
    d = both.as_dict()
    assert {"diff", "ci_low", "ci_high", "p_value", "n_routes", "estimate", "reference_value"} <= set(d)


def test_repeats_are_averaged_and_must_be_balanced():
    ya, yb = simulate(np.random.default_rng(10), 1, 2, 8, seed_sd=1.0, resid_sd=5.0, n_repeats=3,
                      repeat_sd=5.0)
    df = tidy({"a": ya[0], "b": yb[0]})
    res = S.paired_test(df, "longest6", "a", "b", n_resamples=300)
    assert (res.n_repeats_method, res.n_repeats_reference, res.n_routes) == (3, 3, 8)
    assert res.diff == pytest.approx(ya[0].mean() - yb[0].mean())
    with pytest.raises(ValueError, match="repeats"):
        S.cells(df.drop(df[(df["method"] == "a") & (df["seed"] == 0) & (df["repeat"] == 2)].index),
                "longest6", "a")


def test_rate_metric_is_a_ratio_of_sums():
    rng = np.random.default_rng(11)
    rows = [{"method": m, "seed": s, "suite": "x", "route_id": r, "DS": 0.0,
             "Veh": int(rng.poisson(2 if m == "a" else 1)), "km_driven": float(rng.uniform(0.2, 2.0))}
            for m in "ab" for s in range(3) for r in range(30)]
    df = pd.DataFrame(rows)
    res = S.paired_test(df, "x", "a", "b", "Veh", n_resamples=500)
    rate = {m: g["Veh"].sum() / g["km_driven"].sum() for m, g in df.groupby("method")}
    assert res.diff == pytest.approx(rate["a"] - rate["b"])
    assert res.ci_low < res.diff < res.ci_high and res.p_value < 0.05 and res.se > 0


def test_errors_name_the_problem():
    df = tidy({"a": np.zeros((2, 3, 1)), "b": np.zeros((3, 3, 1))})
    with pytest.raises(ValueError, match="no per-route records"):
        S.paired_test(df, "longest6", "a", "missing")
    with pytest.raises(ValueError, match="seed labels differ"):
        S.paired_test(df, "longest6", "a", "b", seeds="label")
    with pytest.raises(ValueError, match="common routes"):
        S.paired_test(df[df["route_id"] == 0], "longest6", "a", "b")


def test_method_ci_and_seed_interval():
    ya, _ = simulate(np.random.default_rng(12), 1, 3, 36, seed_sd=6.0, resid_sd=20.0)
    df = tidy({"a": ya[0]})
    est, lo, hi = S.method_ci(df, "longest6", "a", n_resamples=1000)
    assert est == pytest.approx(ya[0].mean()) and lo < est < hi
    _, route_lo, route_hi = R.bootstrap_ci(df, "longest6", "a", "DS", n_resamples=1000)
    assert hi - lo == pytest.approx(route_hi - route_lo, rel=0.25)   # the same scheme without repeats
    lo, hi = S.seed_interval([40.0, 42.0, 47.0])
    half = sps.t.ppf(0.975, 2) * np.std([40.0, 42.0, 47.0], ddof=1) / math.sqrt(3)
    assert (lo, hi) == pytest.approx((43.0 - half, 43.0 + half))
    assert all(math.isnan(x) for x in S.seed_interval([40.0]))


def test_holm_adjusts_step_down_and_keeps_the_family_wise_rate():
    adj = S.holm([0.01, 0.04, 0.03, np.nan])
    assert adj[:3] == pytest.approx([0.03, 0.06, 0.06]) and np.isnan(adj[3])   # 3 x, 2 x, then monotone
    assert S.holm([0.5, 0.9]).tolist() == [1.0, 1.0]
    rng = np.random.default_rng(0)
    null = rng.uniform(size=(4000, 8))                                   # 8 true nulls a family
    assert np.mean([(S.holm(p) <= 0.05).any() for p in null]) <= 0.06    # 0.049 expected, sd 0.0035
    assert np.mean((null <= 0.05).any(axis=1)) > 0.3                    # what uncorrected tests give
