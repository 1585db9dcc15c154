"""Readers refuse what would give silently wrong numbers: each case names the file (and the line,
record or column) or the runs; the CLI turns it into `ablate table|plot: error: ...`, exit 1."""

import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
from _runs import make_results, write_evaluation, write_run

from ablate import config as C
from ablate import plots as P
from ablate import results as R
from ablate import tables as T
from ablate.cli import main
from ablate.sim.suites import get_suite

FIX = Path(__file__).parent / "fixtures"
REPO = Path(__file__).resolve().parents[1]
CSV_HEAD = ",".join(R.CSV_COLUMNS)
GOOD_ROW = "late,longest6,0,30.0,80.0,0.40,0.00,1.00,0.30,0.10,0.50,0.00,0.10,0.20"


def refused(match: str, fn, *args, **kw) -> str:
    with pytest.raises(R.ResultsError, match=match) as e:
        fn(*args, **kw)
    return str(e.value)


# --------------------------------------------------------------------------- CARLA result files (#17.6)
def carla(tmp_path, edit) -> Path:
    data = json.loads((FIX / "carla_transfuser.json").read_text())
    edit(data["_checkpoint"]["records"])
    p = tmp_path / "carla.json"
    p.write_text(json.dumps(data))
    return p


@pytest.mark.parametrize("edit, missing", [
    (lambda recs: recs[1].pop("scores"), "missing key 'scores'"),
    (lambda recs: recs[1].pop("meta"), "missing key 'meta'"),
    (lambda recs: recs[1]["meta"].pop("route_length"), "missing key 'meta.route_length'"),
    (lambda recs: recs[1]["scores"].pop("score_route"), "missing key\\(s\\) scores.score_route"),
    (lambda recs: recs[1]["scores"].pop("score_penalty"), "scores.score_penalty"),
    (lambda recs: recs[1].pop("infractions"), "missing key 'infractions'"),
    (lambda recs: recs[1]["infractions"].pop("collisions_vehicle"), "infractions.collisions_vehicle"),
])
def test_a_carla_record_without_a_key_is_refused_naming_file_record_and_key(tmp_path, edit, missing):
    msg = refused(missing, R.load_carla_json, carla(tmp_path, edit))
    assert str(tmp_path / "carla.json") in msg and "record 1 (route RouteScenario_1)" in msg


def test_a_carla_file_without_records_is_refused(tmp_path):
    refused("records is empty", R.load_carla_json, carla(tmp_path, lambda recs: recs.clear()))


def test_an_off_route_message_without_a_distance_is_refused(tmp_path):
    def edit(recs):
        recs[2]["infractions"]["outside_route_lanes"] = ["Agent went outside its route lanes"]
    msg = refused("gives no distance", R.load_carla_json, carla(tmp_path, edit))
    assert "record 2 (route RouteScenario_2)" in msg


@pytest.mark.parametrize("key, value, why", [
    ("score_route", 400.0, "out of range"), ("score_penalty", 7, "out of range"),
    ("score_composed", "forty", "not a finite number"), ("score_route", -90, "out of range")])
def test_carla_scores_out_of_range_are_refused(tmp_path, key, value, why):
    def edit(recs):
        recs[0]["scores"][key] = value
    refused(f"record 0 .*scores.{key} = .*{why}", R.load_carla_json, carla(tmp_path, edit))


def test_a_carla_driving_score_that_is_not_rc_times_is_is_refused(tmp_path):
    def edit(recs):
        recs[0]["scores"]["score_composed"] = 60.0
    refused("score_composed = 60 is not score_route x score_penalty = 39.9", R.load_carla_json,
            carla(tmp_path, edit))


def test_a_truncated_carla_file_is_named(tmp_path):
    p = tmp_path / "cut.json"
    p.write_text((FIX / "carla_transfuser.json").read_text()[:500])
    refused(f"CARLA result file {re.escape(str(p))} is not valid JSON", R.load_carla_json, p)


# --------------------------------------------------------------------------- the same run twice (#17.7)
def test_two_copies_of_a_run_directory_are_refused_naming_both(tmp_path):
    make_results(tmp_path / "a")
    name = "late-pe_default-se_default-s0"
    shutil.copytree(tmp_path / "a" / name, tmp_path / "b" / name)
    msg = refused("copies of one run", R.load_sources, [tmp_path / "a", tmp_path / "b"])
    assert str(tmp_path / "a" / name) in msg and str(tmp_path / "b" / name) in msg


def test_a_copy_under_another_name_and_a_rerun_of_one_seed_are_refused(tmp_path):
    d = write_run(tmp_path / "a", "late", 0, 0.6, checkpoint_sha256="abc")
    shutil.copytree(d, tmp_path / "a" / "late-copy")
    refused("both run late-pe_default-se_default-s0", R.load_runs, tmp_path / "a")
    write_run(tmp_path / "b", "late", 0, 0.6, checkpoint_sha256="abc")
    write_run(tmp_path / "c", "late", 0, 0.6, checkpoint_sha256="def")
    (tmp_path / "c" / "late-pe_default-se_default-s0").rename(tmp_path / "c" / "rerun")
    metrics = tmp_path / "c" / "rerun" / "metrics.json"
    metrics.write_text(metrics.read_text().replace('"run": "late-pe_default-se_default-s0"',
                                                   '"run": "rerun"'))
    refused("both method Late Fusion, seed 0: the same seed twice", R.load_runs,
            [tmp_path / "b", tmp_path / "c"])


def test_a_directory_given_twice_under_two_spellings_is_read_once(tmp_path):
    make_results(tmp_path)
    once = R.load_sources([tmp_path])
    twice = R.load_sources([tmp_path, tmp_path / "late-pe_default-se_default-s0", tmp_path / "." / ".."
                            / tmp_path.name])
    assert len(twice.runs) == len(once.runs)


def test_duplicate_csv_rows_are_refused_naming_both_lines(tmp_path):
    p = tmp_path / "dup.csv"
    p.write_text(f"{CSV_HEAD}\n{GOOD_ROW}\n{GOOD_ROW.replace('30.0', '31.0')}\n")
    refused(f"summary CSV {re.escape(str(p))}: lines 2 and 3 are both method late, suite longest6, seed 0",
            R.load_csv, p)
    q = tmp_path / "other.csv"
    q.write_text(f"{CSV_HEAD}\n{GOOD_ROW}\n")
    refused("both hold method late, suite longest6, seed 0", R.load_sources,
            [q, _copy(q, tmp_path / "one.csv")])
    refused("given twice", R.load_sources, [q, q])


def _copy(src: Path, dst: Path) -> Path:
    shutil.copy(src, dst)
    return dst


def test_a_carla_file_given_twice_or_copied_is_refused(tmp_path):
    f = FIX / "carla_transfuser.json"
    refused("given twice", R.load_sources, [f"TransFuser={f}", f"TransFuser={f}"])
    refused("the same CARLA result file", R.load_sources,
            [f"TransFuser={f}", f"TransFuser={_copy(f, tmp_path / 'again.json')}"])


# --------------------------------------------------------------------------- impossible cells (#17.8)
@pytest.mark.parametrize("column, value, why", [
    ("DS", "forty", "not a number"), ("DS", "NaN", "not a finite number"),
    ("RC", "inf", "not a finite number"),
    ("DS", "400", "out of range .must be in \\[0, 100\\]"), ("RC", "-90", "out of range"),
    ("IS", "7", "out of range .must be in \\[0, 1\\]"), ("Veh", "-0.5", "out of range .must be >= 0"),
    ("seed", "-1", "out of range"), ("seed", "1.5", "not a whole number")])
def test_csv_cells_that_are_not_numbers_in_range_are_refused(tmp_path, column, value, why):
    cells = dict(zip(R.CSV_COLUMNS, GOOD_ROW.split(",")))
    cells[column] = value
    p = tmp_path / "bad.csv"
    p.write_text(f"{CSV_HEAD}\n{GOOD_ROW.replace(',0,', ',1,', 1)}\n{','.join(cells.values())}\n")
    refused(f"summary CSV {re.escape(str(p))} line 3: {column} = '{re.escape(value)}' is {why}",
            R.load_csv, p)


def test_an_empty_csv_cell_is_a_missing_value():
    res = R.load_csv(FIX / "seeds.csv")
    assert res.runs[res.runs["method"] == "spatial,sensor_enc=off"]["DS"].isna().sum() == 1


@pytest.mark.parametrize("key, value", [("DS", 400.0), ("RC", -90.0), ("IS", 7.0), ("Veh", -1.0),
                                        ("DS", "forty"), ("n_routes", 0)])
def test_run_metrics_out_of_range_are_refused(tmp_path, key, value):
    d = write_run(tmp_path, "late", 0, 0.6)
    m = json.loads((d / "metrics.json").read_text())
    m["suites"]["longest6"][key] = value
    (d / "metrics.json").write_text(json.dumps(m))
    msg = refused(f"suite longest6: {key}", R.load_runs, tmp_path)
    assert str(d / "metrics.json") in msg


def test_a_run_metrics_entry_without_a_metric_is_refused(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.6)
    m = json.loads((d / "metrics.json").read_text())
    del m["suites"]["longest6"]["Veh"]
    (d / "metrics.json").write_text(json.dumps(m))
    refused("suite longest6: missing key\\(s\\) Veh", R.load_runs, tmp_path)


@pytest.mark.parametrize("key, value, why", [("completion", 1.5, "out of range"),
                                             ("length_m", "400", "not a finite"),
                                             ("suite", "town05long", "a record of suite")])
def test_a_route_record_out_of_range_is_refused_naming_the_line(tmp_path, key, value, why):
    d = write_run(tmp_path, "late", 0, 0.6)
    f = d / "routes" / "longest6.jsonl"
    lines = f.read_text().splitlines()
    rec = json.loads(lines[2])
    rec[key] = value
    lines[2] = json.dumps(rec)
    f.write_text("\n".join(lines) + "\n")
    refused(f"routes file {re.escape(str(f))} line 3.*{why}", R.load_runs, tmp_path)


# --------------------------------------------------------------------------- truncated files (#17.10)
def _cut(path: Path, keep: float = 0.5) -> None:
    text = path.read_text()
    path.write_text(text[:int(len(text) * keep)])


@pytest.mark.parametrize("name, what", [("metrics.json", "run metrics"), ("config.json", "run config")])
def test_a_truncated_run_file_is_named(tmp_path, name, what):
    d = write_run(tmp_path, "late", 0, 0.6)
    _cut(d / name)
    refused(f"{what} {re.escape(str(d / name))} is not valid JSON", R.load_runs, tmp_path)


def test_a_run_without_config_is_refused(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.6)
    (d / "config.json").unlink()
    refused(f"run config {re.escape(str(d / 'config.json'))} does not exist", R.load_runs, tmp_path)


def test_a_half_line_at_the_end_of_a_finished_routes_file_is_corruption(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.6)
    f = d / "routes" / "longest6.jsonl"
    text = f.read_text()
    f.write_text(text[:len(text) - 40])
    refused(f"routes file {re.escape(str(f))} line 6 is not valid JSON", R.load_runs, tmp_path)


def test_a_routes_file_short_of_the_routes_metrics_json_counts_is_refused(tmp_path):
    d = write_run(tmp_path, "late", 0, 0.6)
    f = d / "routes" / "longest6.jsonl"
    f.write_text("".join(f.read_text().splitlines(keepends=True)[:-1]))     # cut at a line end
    refused("gives 6 routes of longest6, its routes file .* holds 5", R.load_runs, tmp_path)


def test_a_truncated_csv_is_named(tmp_path):
    p = tmp_path / "cut.csv"
    p.write_text(f"{CSV_HEAD}\n{GOOD_ROW}\n{GOOD_ROW[:30]}")
    refused(f"summary CSV {re.escape(str(p))} line 3: 6 fields, the header has 14", R.load_csv, p)


def test_cli_errors_are_messages_with_exit_code_1(tmp_path, capsys):
    d = write_run(tmp_path, "late", 0, 0.6)
    _cut(d / "metrics.json")
    for cmd in ("table", "plot"):
        assert main([cmd, str(tmp_path), "--out-dir", str(tmp_path / "p")] if cmd == "plot"
                    else [cmd, str(tmp_path)]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"ablate {cmd}: error: run metrics {d / 'metrics.json'} is not valid JSON")
        assert "Traceback" not in err
    assert main(["table", str(tmp_path), "--rows", "nope"]) == 1        # the results are read first
    assert main(["table", str(tmp_path / "missing")]) == 2              # a bad argument


# --------------------------------------------------------------------------- pooling across revisions (#18)
def test_seeds_of_one_method_from_different_code_are_refused_unless_allowed(tmp_path, capsys):
    a = write_run(tmp_path, "late", 0, 0.6, git_rev="0974e22-dirty")
    b = write_run(tmp_path, "late", 1, 0.6, git_rev="2e504af")
    msg = refused("runs of Late Fusion made from different code or data", R.load_runs, tmp_path)
    assert f"{a} (git_rev 0974e22-dirty" in msg and f"{b} (git_rev 2e504af" in msg and "--allow-mixed" in msg
    res = R.load_runs(tmp_path, allow_mixed=True)
    assert len(res.runs) == 4 and "0974e22-dirty" in res.warnings[0]
    assert main(["table", str(tmp_path), "--allow-mixed", "--no-header"]) == 0
    err = capsys.readouterr().err
    assert err.startswith("ablate table: warning: pooled: runs of Late Fusion") and "2e504af" in err
    assert main(["table", str(tmp_path)]) == 1
    assert "different code or data" in capsys.readouterr().err


def test_the_code_hash_decides_when_both_runs_have_one(tmp_path):
    write_run(tmp_path, "late", 0, 0.6, git_rev="aaa", code_hash="c1")
    write_run(tmp_path, "late", 1, 0.6, git_rev="bbb", code_hash="c1")      # a docs-only commit between
    assert len(R.load_runs(tmp_path).runs) == 4
    write_run(tmp_path, "late", 2, 0.6, git_rev="bbb", code_hash="c2")
    refused("code_hash c2, git_rev bbb", R.load_runs, tmp_path)


def test_seeds_trained_on_different_datasets_are_refused(tmp_path):
    write_run(tmp_path, "late", 0, 0.6, dataset="d1")
    write_run(tmp_path, "late", 1, 0.6, dataset="d2")
    refused("dataset d2", R.load_runs, tmp_path)


def test_the_committed_reference_study_has_every_trained_row_at_the_same_seeds():
    res = R.load_sources([REPO / "results", REPO / "results" / "expert-quick" / "eval"])
    assert res.warnings == []
    runs = res.runs
    trained = runs[runs["method"].map(lambda m: R.split_evaluation(m)[0]) != R.EXPERT]
    seeds = {(m, s): set(g["seed"]) for (m, s), g in trained.groupby(["method", "suite"])}
    assert {s for _, s in seeds} == {"longest6", "town05long"}
    assert len({m for m, _ in seeds}) == 9
    assert len({frozenset(v) for v in seeds.values()}) == 1, seeds          # the same seeds everywhere
    assert (trained.groupby("suite")["n_routes"].nunique() == 1).all()   # and the same routes
    experts = set(runs["method"]) - set(trained["method"])
    assert experts == {"expert", "expert [blind=camera]", "expert [blind=lidar]",
                       "expert [expert_control=pid repeats=1]"}     # the references and the plan via PID


def test_each_committed_run_is_finished_under_its_own_config():
    from ablate import identity
    runs = [d for d in sorted((REPO / "results").iterdir())
            if (d / "config.json").exists() and not d.name.startswith("expert")]
    assert len(runs) >= 9
    for rd in runs:
        assert identity.is_finished(identity.run_config(rd), rd), rd.name


def test_a_committed_run_is_not_finished_for_another_suite_size():
    from ablate import identity
    rd = next(d for d in sorted((REPO / "results").iterdir()) if d.name.startswith("late-"))
    cfg = identity.run_config(rd)
    routes = cfg.world.longest6_routes
    more = C.from_dict(C.RunConfig, C.merge(C.to_dict(cfg), {"world": {"longest6_routes": routes + 36}}))
    assert identity.is_finished(cfg, rd) and not identity.is_finished(more, rd)


def test_a_v1_study_run_is_finished_under_its_own_config():
    # fields added since (train.val_min_routes, data.standstill_keep, ...) read as their legacy
    # value and stay out of the training hash there: `ablate run --config <run>/config.json`
    # finds the run finished instead of retraining it
    from ablate import identity
    rd = Path(__file__).resolve().parent / "fixtures" / "v1" / "late-pe_none-se_off-quick-s0"
    assert R.load_sources([rd]).warnings == []
    cfg = identity.run_config(rd)
    assert cfg.train.val_min_routes == 0 and cfg.world.suite_version == "v1"
    assert identity.is_finished(cfg, rd)


# --------------------------------------------------------------------------- evaluations with other settings
def test_an_evaluation_with_other_settings_stays_out_of_the_standard_rows(tmp_path):
    make_results(tmp_path / "res")
    run = tmp_path / "res" / "late-pe_default-se_default-s0"
    ev = write_evaluation(run, "route_seed=7-1a2b3c", {"suite_version": "v2", "route_seed": 7})
    standard = R.load_runs(tmp_path / "res")
    assert set(standard.runs["source"]) == {str(p) for p in sorted((tmp_path / "res").iterdir())}
    both = R.load_sources([tmp_path / "res", ev])
    extra = both.runs[both.runs["source"] == str(ev)]
    assert list(extra["method"]) == ["late [route_seed=7]"] and list(extra["seed"]) == [0]
    assert R.method_label("late [route_seed=7]") == "Late Fusion [route_seed=7]"
    late = both.runs[(both.runs["method"] == "late") & (both.runs["suite"] == "longest6")]
    assert len(late) == 2                                    # the standard seeds, unchanged
    tex = T.make_table([tmp_path / "res", run / "eval"], "longest6", stat="mean")
    rows = [line.split(" & ")[0] for line in tex.splitlines() if " & " in line][1:]
    assert rows.index("Late Fusion [route\\_seed=7]$^\\dagger$") == rows.index("Late Fusion") + 1


# --------------------------------------------------------------------------- newcomer defaults (#18)
def test_table_and_plot_read_runs_by_default_and_say_so_without_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for cmd in ("table", "plot"):
        assert main([cmd]) == 2
        err = capsys.readouterr().err
        assert "no runs/ directory" in err and f"ablate {cmd} results" in err
    make_results(tmp_path / "runs")
    assert main(["table", "--no-header", "--suite", "town05long"]) == 0
    assert "Late Fusion" in capsys.readouterr().out


def test_plots_go_next_to_the_results_read_never_to_paper_tables(tmp_path, monkeypatch):
    make_results(tmp_path / "res")
    monkeypatch.chdir(tmp_path)
    assert P.out_dir([str(tmp_path / "res")]) == tmp_path / "res" / "plots"
    assert P.out_dir([str(FIX / "seeds.csv")]) == FIX / "plots"
    assert P.out_dir(["a", "b"]) == Path(".")
    assert P.out_dir(["a"], "elsewhere") == Path("elsewhere")
    assert main(["plot", "res", "--kind", "scores", "--n-resamples", "50"]) == 0
    assert sorted(p.name for p in (tmp_path / "res" / "plots").iterdir()) == ["scores_longest6.pdf",
                                                                            "scores_longest6.png"]
    assert not (tmp_path / "paper_tables").exists()
    assert "--out-dir paper_tables" in (REPO / "paper_tables" / "make.sh").read_text()


def test_one_seed_plots_say_one_seed_and_draw_no_error_bar(tmp_path):
    res = R.load_runs(make_results(tmp_path))
    single = P.one_seed_methods(res, "longest6", res.methods("longest6"), R.RATES)
    assert single == {"spatial,sensor_enc=off"}
    one = P.infractions_title("longest6", ["spatial,sensor_enc=off"], single)
    assert one == "longest6: infractions per km (one seed: no error bars)" and "over one seed" not in one
    assert "† one seed" in P.infractions_title("longest6", res.methods("longest6"), single)
    assert P.infractions_title("longest6", ["late"], set()).endswith("(mean ± std over seeds)")
    scores = P.scores_title("longest6", ["spatial,sensor_enc=off"], single, 0.95)
    assert scores.endswith("(one seed: CIs over routes only)")
    fig_paths = P.plot_infractions(res, "longest6", tmp_path / "inf", ["spatial,sensor_enc=off"])
    assert all(p.stat().st_size > 2000 for p in fig_paths)


def _suite_routes(suite: str, **world) -> pd.DataFrame:
    cfg = C.preset("quick", {"world": world} if world else None).world
    return pd.DataFrame([{"route_id": s.index, "map_name": s.map_name, "weather": s.weather,
                          "daylight": s.daylight} for s in get_suite(suite, cfg)])


def test_the_weather_heatmap_says_what_a_cell_is_for_each_suite():
    single = "each cell is a single route: weather is confounded with the route"
    assert P.weather_note(_suite_routes("longest6")) == single                  # 36 routes, 36 pairs
    assert P.weather_note(_suite_routes("town05long")) == single
    assert P.weather_note(_suite_routes("longest6", longest6_routes=72)) == \
        "each cell holds up to 2 routes of one map: weather is confounded with the map"


def test_a_one_seed_row_is_flagged_in_latex_and_markdown(tmp_path):
    make_results(tmp_path)
    tex = T.make_table([tmp_path], "longest6")
    assert "Ours w/o sensor enc.$^\\dagger$ & " in tex and "Ours & " in tex
    assert tex.count("one seed: no seed variance") == 1
    md = T.make_table([tmp_path], "longest6", fmt="markdown")
    assert "| Ours w/o sensor enc.† | " in md and md.rstrip().endswith("† one seed: no seed variance")
    assert "no seed variance" not in T.make_table([FIX / "paper_tables.csv"], "longest6")   # no seeds known



def test_export_reads_routes_files_with_the_same_checks(tmp_path):
    from ablate import export as X
    d = write_run(tmp_path, "late", 0, 0.6)
    f = d / "routes" / "longest6.jsonl"
    f.write_text(f.read_text()[:-40])
    with pytest.raises(X.ExportError, match=f"routes file {re.escape(str(f))} line 6 is not valid JSON"):
        X.read_records(d, "longest6")


def test_an_evaluation_is_labelled_from_the_settings_ablate_evaluate_records(tmp_path):
    run = write_run(tmp_path, "late", 0, 0.6)
    settings = {"key": "abc", "world.suite_version": "v2", "eval.route_seed": 7, "eval.seed": 0,
                "eval.suites": ["longest6", "town05long"]}
    ev = write_evaluation(run, "route_seed=7-1a2b3c", {})
    m = json.loads((ev / "metrics.json").read_text())
    m.pop("evaluation")
    m["evaluations"] = {"longest6": settings}
    (ev / "metrics.json").write_text(json.dumps(m))
    assert set(R.load_runs(ev).runs["method"]) == {"late [route_seed=7]"}
    m["evaluations"]["longest6"]["eval.route_seed"] = R.read_run_dir(run).flat.get("eval.route_seed")
    (ev / "metrics.json").write_text(json.dumps(m))
    assert set(R.load_runs(ev).runs["method"]) == {"late [route_seed=7-1a2b3c]"}   # nothing differs


def test_evaluations_of_two_benchmark_revisions_never_share_a_table(tmp_path):
    old = write_run(tmp_path / "a", "late", 0, 0.6)
    new = write_run(tmp_path / "b", "late", 1, 0.6)
    m = json.loads((new / "metrics.json").read_text())
    m["evaluations"] = {"longest6": {"key": "k", "world.suite_version": "v2", "world.revision": 2},
                        "town05long": {"key": "k", "world.suite_version": "v2"}}
    (new / "metrics.json").write_text(json.dumps(m))
    for allow in (False, True):
        with pytest.raises(R.ResultsError, match=r"longest6 evaluations of different benchmark revisions: "
                                                 r".*\(revision 0\); .*\(revision 2\)"):
            R.load_runs([old, new], allow_mixed=allow)
    m["evaluations"]["longest6"].pop("world.revision")          # both at revision 0: one table
    (new / "metrics.json").write_text(json.dumps(m))
    assert len(R.load_runs([old, new]).runs) > 0


def test_runs_of_two_benchmark_versions_never_share_a_table(tmp_path):
    v2 = write_run(tmp_path / "a", "late", 0, 0.6)
    v1 = write_run(tmp_path / "b", "late", 1, 0.6)
    cfg = json.loads((v1 / "config.json").read_text())
    cfg["world"]["suite_version"] = "v1"
    (v1 / "config.json").write_text(json.dumps(cfg))
    for allow in (False, True):
        with pytest.raises(R.ResultsError, match="different benchmark versions.*benchmark v1.*benchmark v2"):
            R.load_runs([v2, v1], allow_mixed=allow)
