"""Result frames, importers and statistics against hand-computed values."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _runs import make_results, write_run

from ablate import results as R
from fusions.registry import fusion_defaults, fusion_label, list_fusions

FIX = Path(__file__).parent / "fixtures"


def test_method_ids_and_labels():
    assert R.method_id("spatial", "sinusoidal", True) == "spatial"
    assert R.method_id("spatial", "default", "default") == "spatial"
    assert R.method_id("spatial", "sinusoidal", False) == "spatial,sensor_enc=off"
    assert R.method_id("spatial", "none", "on") == "spatial,pos_enc=none"
    assert R.method_id("transfuser", "learned", "off") == "transfuser"
    assert R.method_label("spatial,sensor_enc=off") == "Ours w/o sensor enc."
    assert R.method_label("spatial,pos_enc=none") == "Ours w/o pos. enc."
    assert R.method_label("camera_only") == "Camera only"
    assert R.method_label("lidar_only") == "LiDAR only"
    assert R.method_label("latent") == "Latent TransFuser"
    assert R.method_label("spatial,train.lr=0.0003") == "Ours (train.lr=0.0003)"
    assert R.method_label("spatial", {"spatial": "Spatial fusion"}) == "Spatial fusion"
    assert R.method_label("spatial,sensor_enc=off", {"spatial": "SF"}) == "SF w/o sensor enc."
    assert R.canonical_method("TransFuser") == "transfuser" and R.canonical_method("Ours") == "spatial"
    assert R.method_label("expert [blind=camera]") == "Expert [w/o camera]"
    assert R.method_label("expert [expert_control=pid]") == "Expert [plan via PID]"
    assert R.method_label("expert [expert_control=pid repeats=1]") == "Expert [plan via PID, 1 repeat]"
    order = R.default_order(["spatial,pos_enc=none", "lidar_only", "spatial", "late", "latent", "camera_only",
                             "transfuser", "geometric", "spatial,sensor_enc=off"])
    assert order == ["latent", "late", "geometric", "transfuser", "spatial", "spatial,pos_enc=none",
                     "spatial,sensor_enc=off", "camera_only", "lidar_only"]


@pytest.mark.parametrize("fusion", list_fusions())
def test_every_fusion_is_labelled_and_found_by_its_label(fusion):
    label = fusion_label(fusion)
    assert R.method_label(fusion) == label
    assert R.method_label(f"{fusion},pos_enc=none") == f"{label} w/o pos. enc."
    assert R.canonical_method(label) == fusion and R.canonical_method(f" {label.lower()} ") == fusion
    d = fusion_defaults(fusion)
    assert R.method_id(fusion, d["pos_enc"], d["sensor_enc"]) == fusion


def test_rows_follow_the_registry_roles_and_table_order():
    table = list_fusions(table=True)
    baselines = list_fusions("baseline", table=True)
    order = R.default_order(list(reversed(table)) + ["unknown"])
    assert order[:len(baselines)] == baselines
    assert order[len(baselines):] == list_fusions("ours", table=True) + list_fusions("control", table=True) \
        + ["unknown"]
    assert R.method_label("unknown") == "unknown" and R.canonical_method("unknown") == "unknown"
    assert R.method_id("unknown", "learned", "on") == "unknown,pos_enc=learned,sensor_enc=on"


def test_load_runs_frames(tmp_path):
    res = R.load_runs(make_results(tmp_path))
    assert len(res.runs) == 7 * 2
    assert set(res.runs["method"]) == {"late", "transfuser", "spatial", "spatial,sensor_enc=off"}
    assert len(res.routes) == 7 * (6 + 2)
    # the suite row of a run equals the aggregate of its routes
    for (run, suite), g in res.routes.groupby(["run", "suite"]):
        row = res.runs[(res.runs["run"] == run) & (res.runs["suite"] == suite)].iloc[0]
        agg = R.summarize_routes(g)
        for k in R.METRICS + ("km_driven",):
            assert row[k] == pytest.approx(agg[k]), (run, suite, k)


def test_resolved_encodings_and_varying_fields(tmp_path):
    # what ablate.pipeline writes: concrete encodings, sensor_enc as bool
    write_run(tmp_path, "spatial", 0, 0.8, pos_enc="sinusoidal", sensor_enc=True)
    write_run(tmp_path, "spatial", 1, 0.8, pos_enc="sinusoidal", sensor_enc=False)
    assert set(R.load_runs(tmp_path).runs["method"]) == {"spatial", "spatial,sensor_enc=off"}
    write_run(tmp_path, "spatial", 0, 0.8, pos_enc="sinusoidal", sensor_enc=True, lr=0.0003)
    methods = set(R.load_runs(tmp_path).runs["method"])
    assert "spatial,train.lr=0.0003" in methods and "spatial,sensor_enc=off,train.lr=0.001" in methods


def test_summarize_mean_std_over_seeds():
    res = R.load_csv(FIX / "seeds.csv")
    s = R.summarize(res.runs, "longest6").set_index(["method", "metric"])
    assert s.loc[("transfuser", "DS"), "mean"] == pytest.approx(42.0)
    assert s.loc[("transfuser", "DS"), "std"] == pytest.approx(2.0)          # sample std of 40, 44, 42
    assert s.loc[("transfuser", "OR"), "std"] == pytest.approx(1.0)
    assert s.loc[("transfuser", "RC"), "std"] == pytest.approx(4.0)
    assert s.loc[("transfuser", "DS"), "n"] == 3
    assert s.loc[("spatial,sensor_enc=off", "DS"), "n"] == 1                 # the empty row is ignored
    assert math.isnan(s.loc[("spatial,sensor_enc=off", "DS"), "std"])
    assert math.isnan(s.loc[("camera_only", "DS"), "std"])


def _routes(matrix, method="a", metric="DS", km=None):
    rows = []
    for s, vals in enumerate(matrix):
        for r, v in enumerate(vals):
            row = {"run": f"{method}{s}", "method": method, "seed": s, "suite": "x", "route_id": r,
                   "DS": 0.0, "RC": 0.0, "IS": 0.0, **{k: 0 for k in R.RATES}, "off_route_m": 0.0,
                   "km_driven": 1.0 if km is None else km[s][r]}
            row[metric] = v
            rows.append(row)
    return pd.DataFrame(rows)


def test_bootstrap_ci_over_routes_and_seeds():
    # seed effect 4, route effect 2: every crossed resample mean lies in {0, 1, ..., 6} and the
    # extremes (both seeds and both routes drawn the same) each have probability 1/16 > 2.5 %
    df = _routes([[0, 2], [4, 6]])
    est, lo, hi = R.bootstrap_ci(df, "x", "a", "DS", n_resamples=4000)
    assert (est, lo, hi) == (3.0, 0.0, 6.0)
    # seeds held fixed: route means over seeds are 2 and 4
    assert R.bootstrap_ci(df, "x", "a", "DS", over=("routes",), n_resamples=4000) == (3.0, 2.0, 4.0)
    # a constant has a degenerate interval
    assert R.bootstrap_ci(_routes([[5, 5, 5], [5, 5, 5]]), "x", "a", "DS") == (5.0, 5.0, 5.0)


def test_bootstrap_ci_of_a_rate_is_total_over_km():
    # 1 seed; events 0, 2 on routes of 1 km and 0.5 km driven: rate = 2 / 1.5
    df = _routes([[0, 2]], metric="Veh", km=[[1.0, 0.5]])
    est, lo, hi = R.bootstrap_ci(df, "x", "a", "Veh", n_resamples=4000)
    assert est == pytest.approx(2 / 1.5)
    # resamples: (r0, r0) -> 0, (r1, r1) -> 4, mixed -> 2/1.5; each extreme has p = 1/4
    assert lo == 0.0 and hi == pytest.approx(4.0)


def test_paired_compare_hand_computed():
    a = _routes([[3.0, 5.0, 7.0]], method="a")
    b = _routes([[1.0, 3.0, 5.0]], method="b")
    c = R.route_bootstrap_compare(pd.concat([a, b]), "x", "a", "b", "DS", n_resamples=999)
    assert c["diff"] == pytest.approx(2.0)
    assert (c["ci_low"], c["ci_high"]) == (pytest.approx(2.0), pytest.approx(2.0))
    assert c["p_value"] == pytest.approx(1 / 1000)           # no resample is as far from 2 as 0 is
    assert c["n_routes"] == 3
    same = R.route_bootstrap_compare(pd.concat([a, _routes([[3.0, 5.0, 7.0]], method="b")]),
                                     "x", "a", "b", "DS")
    assert same["diff"] == 0.0 and same["p_value"] == 1.0
    # differences 0 and 2: the bootstrap means are 0, 1, 1, 2 (each resample equally likely),
    # shifted by the observed 1: |d* - 1| >= 1 for half of them -> p ~ 0.5
    d = R.route_bootstrap_compare(pd.concat([_routes([[1.0, 3.0]], method="a"),
                                             _routes([[1.0, 1.0]], method="b")]),
                                  "x", "a", "b", "DS", n_resamples=8000)
    assert d["diff"] == pytest.approx(1.0) and d["p_value"] == pytest.approx(0.5, abs=0.03)
    # averaged over each side's own seeds first
    a2 = _routes([[2.0, 4.0], [4.0, 6.0]], method="a")
    b2 = _routes([[1.0, 3.0]], method="b")
    assert R.route_bootstrap_compare(pd.concat([a2, b2]), "x", "a", "b", "DS")["diff"] == pytest.approx(2.0)


def test_seed_ci():
    assert R.seed_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    lo, hi = R.seed_ci([40.0, 44.0, 42.0])
    assert 40.0 <= lo < 42.0 < hi <= 44.0
    assert all(math.isnan(x) for x in R.seed_ci([1.0]))


def test_csv_importer():
    res = R.load_csv(FIX / "paper_tables.csv")
    assert list(res.runs["method"].unique()) == ["latent", "late", "geometric", "transfuser", "spatial"]
    assert res.runs["seed"].isna().all()
    t = res.runs[(res.runs["suite"] == "longest6") & (res.runs["method"] == "spatial")].iloc[0]
    assert (t["DS"], t["RC"], t["IS"], t["Veh"]) == (45.64, 73.60, 0.65, 0.35)


def test_csv_importer_rejects_missing_columns(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("method,suite,DS\nx,longest6,1\n")
    with pytest.raises(ValueError, match="seed"):
        R.load_csv(p)


def test_carla_importer_corrected_per_km():
    res = R.load_carla_json(FIX / "carla_transfuser.json", method="TransFuser", seed=0)
    assert len(res.routes) == 3
    row = res.runs.iloc[0]
    assert row["method"] == "transfuser"
    # km driven = 1.0 x 1 km + 0.5 x 2 km + 0.25 x 1 km = 2.25
    assert row["km_driven"] == pytest.approx(2.25)
    for k in ("Ped", "Veh", "Stat", "Red", "TO", "Block"):
        assert row[k] == pytest.approx(1 / 2.25), k
    assert row["Dev"] == 0.0
    # OR: (50 m + 25 m) off-route = 0.075 km / 2.25 km x 100
    assert row["OR"] == pytest.approx(0.075 / 2.25 * 100)
    assert row["DS"] == pytest.approx((39.9 + 26.0 + 11.25) / 3)
    assert row["RC"] == pytest.approx((100 + 50 + 25) / 3)
    assert row["IS"] == pytest.approx((0.399 + 0.52 + 0.45) / 3)
    # the leaderboard's own global_record (sum of per-route rates) is not used
    assert row["Veh"] != pytest.approx(10.5)


def carla_seed_file(tmp_path) -> Path:
    """Another seed of the fixture's CARLA run: the first route's vehicle collision gone."""
    data = json.loads((FIX / "carla_transfuser.json").read_text())
    rec = data["_checkpoint"]["records"][0]
    rec["infractions"]["collisions_vehicle"] = []
    rec["scores"].update(score_penalty=0.665, score_composed=66.5)
    p = tmp_path / "carla_transfuser_s1.json"
    p.write_text(json.dumps(data))
    return p


def test_load_sources_mix(tmp_path):
    make_results(tmp_path / "res")
    # two CARLA files of one method are its seeds 0 and 1 (the same file twice is refused:
    # tests/test_readers.py)
    res = R.load_sources([tmp_path / "res", FIX / "seeds.csv", f"TransFuser={FIX / 'carla_transfuser.json'}",
                          f"TransFuser={carla_seed_file(tmp_path)}"])
    tf = res.runs[(res.runs["method"] == "transfuser") & res.runs["source"].str.endswith(".json")]
    assert sorted(tf["seed"]) == [0, 1]
    assert "camera_only" in set(res.runs["method"])
    frame = R.table_frame(res, "longest6", ["transfuser", "spatial"], ci=True, n_resamples=200)
    assert frame.loc["spatial", "DS_lo"] <= frame.loc["spatial", "DS"] <= frame.loc["spatial", "DS_hi"]
    assert np.isfinite(frame.loc["transfuser", "Veh_lo"])
    with pytest.raises(ValueError, match="available"):
        R.table_frame(res, "longest6", ["nope"])


def test_metrics_json_of_a_route_file_without_metrics(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.5)
    m = json.loads((d / "metrics.json").read_text())
    m["suites"].pop("town05long")
    (d / "metrics.json").write_text(json.dumps(m))
    res = R.load_runs(tmp_path)
    assert set(res.runs["suite"]) == {"longest6", "town05long"}   # recomputed from routes/*.jsonl


def test_a_run_mid_evaluation_is_read_without_its_partial_file(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.5)
    (d / "routes" / ".longest6.partial.jsonl").write_text(json.dumps({"key": "abc"}) + "\n")
    res = R.load_runs(tmp_path)
    assert set(res.runs["suite"]) == {"longest6", "town05long"}
