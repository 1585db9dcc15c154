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


def test_routes_project_the_grid_and_the_target(sweep, capsys):
    assert power.main(parse(str(sweep), "--routes", "8,32", "--repeats", "1", "--delta", "60", "--json")) == 0
    r = json.loads(capsys.readouterr().out)
    pool = S.DiffComponents(*(r["pooled"][k] ** 2 for k in ("interaction", "seed", "resid")),
                            repeat_var=np.nan, paired=False)          # the seeds are independent
    at = {(g["routes"], g["seeds"]): g["detectable"] for g in r["grid"]}
    assert at[(32, 5)] == pytest.approx(S.detectable_difference(pool, S.Design(5, 32)), rel=1e-6)
    assert all(at[(32, s)] < at[(8, s)] for s in power.GRID_SEEDS)      # more routes resolve more
    assert {d["routes"] for d in r["reaching"]} <= {8, 32}
    assert power.main(parse(str(sweep), "--routes", "8,32", "--repeats", "1")) == 0
    out = capsys.readouterr().out
    assert "x repeats (columns), 32 routes:" in out and "x repeats (columns), 8 routes:" in out


@pytest.mark.parametrize("flag,value", [("--routes", "many"), ("--routes", "0"), ("--repeats", "1,x")])
def test_bad_counts_name_their_flag(sweep, capsys, flag, value):
    assert power.main(parse(str(sweep), flag, value)) == 2
    assert f"ablate power: error: {flag} takes" in capsys.readouterr().err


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
