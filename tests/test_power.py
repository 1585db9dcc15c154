"""`ablate power`: components and detectable differences from runs, and its errors."""

import argparse
import json
import math

import numpy as np
import pytest
from _runs import write_run
from test_stats import simulate, tidy

from ablate import power
from ablate import stats as S


def parse(*argv):
    p = argparse.ArgumentParser()
    power.add_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """spatial and transfuser with 3 seeds, late with one (synthetic route records)."""
    root = tmp_path_factory.mktemp("runs")
    for seed in range(3):
        write_run(root, "spatial", seed, 0.8, suites=(("longest6", 8),))
        write_run(root, "transfuser", seed, 0.7, suites=(("longest6", 8),))
    write_run(root, "late", 0, 0.6, suites=(("longest6", 8),))
    return root


def test_report_on_runs(sweep, capsys):
    assert power.main(parse(str(sweep), "--delta", "30", "--repeats", "1,2")) == 0
    out = capsys.readouterr().out
    assert "longest6: DS, paired against spatial" in out
    assert "seed variance not estimated" in out            # late has one seed
    assert "detectable difference with 3 seeds x 8 routes x 1 repeat(s)" in out
    assert "reaching 30:" in out


def test_json_matches_the_statistics(sweep, capsys):
    assert power.main(parse(str(sweep), "--suite", "longest6", "--json")) == 0
    r = json.loads(capsys.readouterr().out)
    pairs = {p["method"]: p for p in r["pairs"]}
    assert pairs["late"]["detectable"] is None and pairs["transfuser"]["detectable"] > 0
    from ablate.results import load_sources
    routes = load_sources([str(sweep)]).routes
    comp = S.pair_components(routes, "longest6", "transfuser", "spatial")
    assert pairs["transfuser"]["seed_sd"] == pytest.approx(math.sqrt(comp.seed_var))
    assert r["present"]["detectable"] == pytest.approx(S.detectable_difference(comp, S.Design(3, 8)))
    assert pairs["transfuser"]["detectable_at_study_seeds"] == pytest.approx(
        S.detectable_difference(comp, S.Design(power.STUDY_SEEDS, 8)))
    assert {g["seeds"] for g in r["grid"]} == set(power.GRID_SEEDS)
    assert {g["routes"] for g in r["grid"]} == {8}                       # the suite's own count


def test_the_projection_is_to_the_reference_study():
    from ablate.sweep import REFERENCE_SEEDS
    assert power.STUDY_SEEDS == len(REFERENCE_SEEDS)


def _three_methods(n_routes=12, n_seeds=4):
    """spatial and two methods against it: `close` differs from spatial by seed and residual
    noise only, `wide` also by a route-by-route offset (interaction sd 12)."""
    rng = np.random.default_rng(3)
    ref = 50.0 + rng.normal(0, 30, (1, n_routes, 1)) + rng.normal(0, 15, (n_seeds, n_routes, 1))

    def noisy(y):
        return y + rng.normal(0, 6, (n_seeds, 1, 1)) + rng.normal(0, 15, (n_seeds, n_routes, 1))
    close = noisy(ref.mean(0, keepdims=True))
    wide = noisy(ref.mean(0, keepdims=True) + rng.normal(0, 12, (1, n_routes, 1)))
    return tidy({"spatial": ref, "wide": wide, "close": close})


def test_each_comparison_is_projected_from_its_own_components():
    routes = _three_methods()
    r = power.suite_report(routes, "longest6", parse())
    pairs = {p["method"]: p for p in r["pairs"]}
    for m in ("wide", "close"):
        comp = S.pair_components(routes, "longest6", m, "spatial")
        assert pairs[m]["detectable_at_study_seeds"] == pytest.approx(
            S.detectable_difference(comp, S.Design(power.STUDY_SEEDS, 12)))
        assert pairs[m]["detectable_at_study_seeds"] < pairs[m]["detectable"]
    assert pairs["wide"]["detectable_at_study_seeds"] > pairs["close"]["detectable_at_study_seeds"]


def test_routes_project_the_grid_and_the_target():
    r = power.suite_report(_three_methods(), "longest6", parse("--routes", "48,12,48", "--repeats", "1",
                                                               "--delta", "12", "--max-seeds", "40"))
    pool = S.DiffComponents(*(r["pooled"][k] ** 2 for k in ("interaction", "seed", "resid")),
                            repeat_var=np.nan, paired=False)          # the seeds are independent
    assert pool.seed_var > 0 and pool.interaction_var > 0
    at = {(g["routes"], g["seeds"]): g["detectable"] for g in r["grid"]}
    assert sorted({n for n, _ in at}) == [12, 48]                        # its own first, each once
    assert at[(48, 5)] == pytest.approx(S.detectable_difference(pool, S.Design(5, 48)), rel=1e-6)
    assert all(at[(48, s)] < at[(12, s)] for s in power.GRID_SEEDS)     # more routes resolve more
    need = {d["routes"]: d["seeds"] for d in r["reaching"]}
    assert set(need) == {12, 48} and need[48] <= need[12]
    assert all(d["detectable"] <= 12 for d in r["reaching"])


def test_routes_print_a_grid_per_count(sweep, capsys):
    assert power.main(parse(str(sweep), "--routes", "32", "--repeats", "1", "--delta", "0.1")) == 0
    out = capsys.readouterr().out
    assert "x repeats (columns), 32 routes:" in out and "x repeats (columns), 8 routes:" in out
    assert "not with 8, 32 routes within the seeds considered" in out


@pytest.mark.parametrize("flag,value", [("--routes", "many"), ("--routes", "1"), ("--repeats", "1,x")])
def test_bad_counts_name_their_flag(sweep, tmp_path, capsys, flag, value):
    assert power.main(parse(str(sweep), flag, value)) == 2
    assert f"ablate power: error: {flag} takes" in capsys.readouterr().err
    write_run(tmp_path, "spatial", 0, 0.8, suites=(("longest6", 8),))      # power not estimated
    write_run(tmp_path, "late", 0, 0.6, suites=(("longest6", 8),))
    assert power.main(parse(str(tmp_path), flag, value)) == 2
    assert f"{flag} takes" in capsys.readouterr().err


def test_known_components_are_reported():
    ya, yb = simulate(np.random.default_rng(0), 1, 12, 120, seed_sd=8.0, resid_sd=20.0, inter_sd=6.0)
    r = power.suite_report(tidy({"spatial": yb[0], "transfuser": ya[0]}), "longest6", parse("--delta", "8"))
    assert r["pooled"]["seed"] == pytest.approx(8.0, rel=0.4)
    assert r["pooled"]["resid"] == pytest.approx(20.0, rel=0.1)
    assert r["pooled"]["interaction"] == pytest.approx(6.0, rel=0.4)
    assert r["present"]["detectable_known_variance"] < r["present"]["detectable"]
    for d in r["reaching"]:
        assert d["detectable"] <= 8.0


def test_errors(sweep, tmp_path, capsys):
    assert power.main(parse(str(tmp_path))) == 2
    assert "no runs with per-route records" in capsys.readouterr().err
    assert power.main(parse(str(sweep), "--suite", "town05long")) == 2
    assert "available: longest6" in capsys.readouterr().err
    assert power.main(parse(str(sweep), "--reference", "geometric")) == 2
    assert "reference 'geometric'" in capsys.readouterr().err


def test_runs_of_two_revisions_are_refused_unless_allowed(tmp_path, capsys):
    for seed in range(2):
        write_run(tmp_path, "spatial", seed, 0.8, suites=(("longest6", 8),), code_hash=f"rev{seed}")
    assert power.main(parse(str(tmp_path))) == 2
    assert "--allow-mixed" in capsys.readouterr().err                 # the way out it names exists
    assert power.main(parse(str(tmp_path), "--allow-mixed")) == 0
    out = capsys.readouterr()
    assert "warning: pooled" in out.err and "longest6: DS, paired against spatial" in out.out
