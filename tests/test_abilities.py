"""Scenario outcomes: each ability's family driven alone by the expert (it passes) and by an agent
that ignores it (it fails with the family's infraction); how windows judge events; the record
field; `ablate table --abilities` and the ability plot on synthetic runs."""

import json

import pytest
from _abilities import drive_one
from _runs import write_expert, write_run

from ablate import results as R
from ablate import stats as ST
from ablate import summary as S
from ablate.cli import main
from ablate.sim.scoring import Event, RouteRecord, ScenarioOutcome, ScenarioWindow, scenario_outcomes

# (ability, kind, suite, route, instance, the infraction that fails it when ignored)
FAMILIES = [
    ("traffic_signs", "late_light", "longest6", 0, 0, "Red"),
    ("give_way", "permissive_left", "longest6", 17, 0, "Ped"),
    ("give_way", "red_runner", "longest6", 29, 0, "Veh"),
    ("emergency_brake", "hard_brake", "longest6", 3, 0, "Veh"),
    ("emergency_brake", "cut_in", "longest6", 10, 0, "Veh"),
    ("merging", "blind_spot", "longest6", 3, 0, "Veh"),
    ("pedestrians", "occluded_ped", "longest6", 1, 0, "Ped"),
    ("dark_obstacles", "unlit_ped", "town05long", 5, 0, "Ped"),
    ("dark_obstacles", "unlit_obstacle", "longest6", 10, 0, "Stat"),
]
# what a manoeuvre needs that the scene without traffic does not give (drive_one's options)
SETTINGS = {
    # the car runs the red only while the ego's light is green with >= 5 s left at the trigger
    "red_runner": {"green": True},
    # the car overtakes from 25 m behind at the ego's speed + 4.5 m/s: the ego at the road's speed
    # (accelerating from 5 m/s it would outrun the car), on a lane with room for the ~160 m overtake;
    # the car cuts into the gap to a slower car ahead and brakes for it (with nothing ahead it would
    # pull away, and an agent ignoring it would never meet it)
    "cut_in": {"speed": 18.0, "lead": (90.0, 12.0)},
}


@pytest.mark.parametrize("ability,kind,suite,route,nth,fails", FAMILIES, ids=[f[1] for f in FAMILIES])
def test_the_expert_passes_each_family_and_an_agent_ignoring_it_fails(ability, kind, suite, route, nth,
                                                                      fails):
    setting = SETTINGS.get(kind, {})
    passed = drive_one(suite, route, kind, nth, **setting)
    assert (passed.ability, passed.outcome) == (ability, "success")
    assert passed.t_start is not None and passed.t_end is not None
    ignored = drive_one(suite, route, kind, nth, oblivious=True, **setting)
    assert ignored.outcome == fails
    assert {passed.outcome, ignored.outcome}.isdisjoint({"not_executed", "not_reached"})   # it happened


def _w(kind="hard_brake", t0=10.0, t1=20.0, fails=("Veh", "Dev", "TO", "Block"), executed=True):
    return ScenarioWindow(kind, "emergency_brake", 100.0, t0, t1, fails, executed)


def _ev(kind, t):
    return Event(kind, t, 0.0, 0.0)


def test_windows_judge_the_events_inside_them():
    events = [_ev("Veh", 5.0), _ev("Red", 12.0), _ev("Veh", 15.0)]
    out = scenario_outcomes([_w(), _w(t0=21.0, t1=30.0), _w(t0=None, t1=None), _w(executed=False)],
                            events, 40.0, True)
    assert [o.outcome for o in out] == ["Veh", "success", "not_reached", "not_executed"]
    assert [o.attempted for o in out] == [True, True, False, False]


def test_a_route_ending_in_an_open_window_fails_it_unless_an_earlier_failure_stuck_the_ego():
    block = _ev("Block", 200.0)
    alone = scenario_outcomes([_w(t1=None)], [block], 200.0, False)
    assert alone[0].outcome == "Block"
    stuck = scenario_outcomes([_w(t1=None), _w(kind="late_light", t0=15.0, t1=None)],
                              [_ev("Veh", 12.0), block], 200.0, False)
    assert [o.outcome for o in stuck] == ["Veh", "unfinished"]
    assert scenario_outcomes([_w(t1=None)], [], 50.0, False)[0].outcome == "unfinished"


def test_records_keep_their_scenarios_and_old_records_have_none():
    sc = ScenarioOutcome("blind_spot", "merging", 80.0, 3.0, 12.5, "Veh")
    rec = RouteRecord("longest6", 0, "m", "Clear", "Noon", 400.0, 1.0, scenarios=[sc])
    back = RouteRecord.from_dict(json.loads(json.dumps(rec.to_dict())))
    assert back == rec and back.scenarios[0].outcome == "Veh"
    old = rec.to_dict()
    del old["scenarios"]
    assert RouteRecord.from_dict(old).scenarios is None
    assert "scenarios" not in RouteRecord.from_dict(old).to_dict()
    with pytest.raises(ValueError, match="outcome"):
        ScenarioOutcome("blind_spot", "merging", 80.0, 3.0, 12.5, "crashed")
    row = R.route_row(rec)
    assert (row["n_merging"], row["ok_merging"], row["n_give_way"]) == (1, 0, 0)
    assert R.route_row(RouteRecord.from_dict(old))["n_merging"] != R.route_row(rec)["n_merging"]   # NaN


@pytest.fixture()
def sweep(tmp_path):
    for fusion, q in (("late", 0.4), ("spatial", 0.9)):
        for seed in (0, 1):
            write_run(tmp_path, fusion, seed, q, abilities=True)
    write_run(tmp_path, "transfuser", 0, 0.7)               # records without scenario outcomes
    write_expert(tmp_path)
    blind = write_expert(tmp_path, "camera", 0.5)
    return tmp_path, blind


def test_ability_rates_are_passed_over_attempted_with_seed_aware_intervals(sweep):
    root, blind = sweep
    res = R.load_sources([root, blind], suite="longest6")
    assert {"expert", "expert [blind=camera]"} <= set(res.methods("longest6"))
    g = res.routes[(res.routes["method"] == "spatial") & (res.routes["suite"] == "longest6")]
    for a in ("traffic_signs", "emergency_brake"):
        n, ok = g[f"n_{a}"].sum(), g[f"ok_{a}"].sum()
        if n:
            v = S.ability_value(res, "longest6", "spatial", a, n_resamples=200)
            assert v["mean"] == pytest.approx(100.0 * ok / n) and v["n"] == n
            assert v["lo"] <= v["mean"] <= v["hi"]
    c = ST.cells(res.routes, "longest6", "spatial", ST.ABILITY + "merging")
    assert c.counts and c.shape[0] == 2
    frame = S.ability_frame(res, "longest6", n_resamples=100)
    assert "transfuser" not in frame.index and "expert [blind=camera]" in frame.index


def test_table_abilities_markdown_and_latex(sweep, capsys):
    root, blind = sweep
    assert main(["table", str(root), str(blind), "--abilities", "--format", "markdown", "--no-header",
                 "--n-resamples", "100"]) == 0
    md = capsys.readouterr().out
    assert "| Method | Traffic signs | Give way | Emergency brake | Merging | Pedestrians | Night/fog " in md
    assert "| Expert [w/o camera] |" in md and "(n=" in md and "Transfuser" not in md
    assert main(["table", str(root), "--abilities", "--no-header", "--n-resamples", "100"]) == 0
    tex = capsys.readouterr().out
    assert "\\label{tab:abilities}" in tex and "$n$=" in tex and "Expert &" in tex


def test_old_records_only_is_an_error(tmp_path, capsys):
    write_run(tmp_path, "late", 0, 0.5)
    assert main(["table", str(tmp_path), "--abilities"]) == 2
    assert "scenario outcomes" in capsys.readouterr().err


def test_plot_abilities(sweep, capsys):
    root, blind = sweep
    assert main(["plot", str(root), str(blind), "--kind", "abilities", "--out-dir", str(root / "p"),
                 "--n-resamples", "50"]) == 0
    assert (root / "p" / "abilities_longest6.png").stat().st_size > 5000
    assert (root / "p" / "abilities_longest6.pdf").is_file()
