"""The CARLA leaderboard 1.0 export: layout, strings, and a round trip through our reader."""

import argparse
import json
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from ablate import export as X
from ablate.results import load_carla_json
from ablate.sim.scoring import KINDS, Event, RouteRecord, aggregate

RUN = Path(__file__).resolve().parent / "fixtures" / "v1" / "late-pe_none-se_off-quick-s0"   # a v1 study run
SUITE = "longest6"

# What the leaderboard 1.0 writes (leaderboard/utils/checkpoint_tools.py create_default_json_msg,
# statistics_manager.py RouteRecord, compute_route_statistics, compute_global_statistics,
# save_global_record).
TOP_KEYS = {"_checkpoint", "entry_status", "eligible", "labels", "sensors", "values"}
CHECKPOINT_KEYS = {"global_record", "progress", "records"}
RECORD_KEYS = {"route_id", "index", "status", "infractions", "scores", "meta"}
GLOBAL_KEYS = RECORD_KEYS | {"scores_std_dev"}
INFRACTION_KEYS = {"collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light",
                   "stop_infraction", "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked"}
SCORE_KEYS = {"score_route", "score_penalty", "score_composed"}
ROUTE_META_KEYS = {"route_length", "duration_game", "duration_system"}
GLOBAL_META_KEYS = {"total_length", "duration_game", "duration_system"}
LABELS = ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty",
          "Collisions with pedestrians", "Collisions with vehicles", "Collisions with layout",
          "Red lights infractions", "Stop sign infractions", "Off-road infractions", "Route deviations",
          "Route timeouts", "Agent blocked"]
ENTRY_STATUSES = {"Finished", "Finished with missing data", "Finished with agent errors"}
CARLA_STATUSES = {"Completed", "Failed", "Failed - Agent deviated from the route", "Failed - Agent timed out",
                  "Failed - Agent got blocked", "Failed - Agent crashed", "Failed - Simulation crashed",
                  "Failed - Agent couldn't be set up"}
# TransFuser's tools/result_parser.py: the location and the off-route metres it reads from messages
LOCATION = re.compile(r"\(x=.*\)")
METRES = re.compile(r"\d+\.\d+")


def _cli(argv) -> int:
    parser = argparse.ArgumentParser()
    X.add_arguments(parser)
    return X.main(parser.parse_args(argv))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("carla")
    assert _cli([str(RUN), "--suite", SUITE, "--format", "carla", "-o", str(out)]) == 0
    return json.loads((out / f"{SUITE}.json").read_text()), out


@pytest.fixture(scope="module")
def records():
    lines = (RUN / "routes" / f"{SUITE}.jsonl").read_text().splitlines()
    return [RouteRecord.from_dict(json.loads(ln)) for ln in lines if ln.strip()]


def _off_route_tolerance(n_routes: int, km: float) -> float:
    # each route's metres are written with 6 decimals: at most 0.5e-6 m off per route
    return 100.0 * n_routes * 0.5e-6 / 1000.0 / km + 1e-12


def test_round_trip_through_our_reader_gives_metrics_json(exported):
    _, out = exported
    res = load_carla_json(out / f"{SUITE}.json", method="late", suite=SUITE, seed=0)
    got = res.runs.iloc[0]
    want = json.loads((RUN / "metrics.json").read_text())["suites"][SUITE]
    assert int(got["n_routes"]) == want["n_routes"]
    assert got["km_driven"] == pytest.approx(want["km_driven"], abs=1e-9)
    for k in ("DS", "RC", "IS") + tuple(k for k in KINDS if k != "OR"):
        assert got[k] == pytest.approx(want[k], abs=1e-9), k
    assert abs(got["OR"] - want["OR"]) <= _off_route_tolerance(want["n_routes"], want["km_driven"])


def test_every_key_the_leaderboard_writes(exported, records):
    data, _ = exported
    assert TOP_KEYS <= set(data)
    cp = data["_checkpoint"]
    assert CHECKPOINT_KEYS <= set(cp)
    assert cp["progress"] == [len(records), len(records)]
    assert data["labels"] == LABELS
    assert len(data["values"]) == len(LABELS)
    assert all(re.fullmatch(r"-?\d+\.\d{3}", v) for v in data["values"])
    assert data["entry_status"] in ENTRY_STATUSES and isinstance(data["eligible"], bool)
    assert data["sensors"] == ["carla_camera", "carla_lidar", "carla_speedometer"]
    for i, r in enumerate(cp["records"]):
        assert RECORD_KEYS <= set(r) and set(r["infractions"]) == INFRACTION_KEYS
        assert set(r["scores"]) == SCORE_KEYS
        assert ROUTE_META_KEYS | {"town", "weather", "daylight"} <= set(r["meta"])
        assert r["route_id"] == f"RouteScenario_{records[i].route_id}" and r["index"] == records[i].route_id
        assert r["infractions"]["stop_infraction"] == []      # our maps have no stop signs
    g = cp["global_record"]
    assert GLOBAL_KEYS <= set(g) and set(g["infractions"]) == INFRACTION_KEYS
    assert set(g["scores"]) == set(g["scores_std_dev"]) == SCORE_KEYS and GLOBAL_META_KEYS <= set(g["meta"])
    assert g["route_id"] == -1 and g["index"] == -1 and g["status"] in ("Completed", "Failed")


def test_global_record_is_the_leaderboards_formula(exported):
    data, _ = exported
    recs, g = data["_checkpoint"]["records"], data["_checkpoint"]["global_record"]
    n = len(recs)
    for k in SCORE_KEYS:
        mean = sum(r["scores"][k] for r in recs) / n
        std = math.sqrt(sum((r["scores"][k] - mean) ** 2 for r in recs) / (n - 1))
        assert g["scores"][k] == pytest.approx(mean, rel=1e-12)
        assert g["scores_std_dev"][k] == pytest.approx(std, rel=1e-12)
    driven = [r for r in recs if r["scores"]["score_route"] > 0]
    for k in INFRACTION_KEYS:     # a sum of per-route rates, not events / total km
        rate = sum(len(r["infractions"][k]) / (r["scores"]["score_route"] / 1e5 * r["meta"]["route_length"])
                   for r in driven)
        assert g["infractions"][k] == pytest.approx(rate, rel=1e-12)
    assert data["values"][0] == f"{g['scores']['score_composed']:.3f}"
    assert data["values"][-1] == f"{g['infractions']['vehicle_blocked']:.3f}"
    failed = [[r["route_id"], r["index"], r["status"]] for r in recs if r["status"] != "Completed"]
    assert g["meta"].get("exceptions", []) == failed


def test_status_strings_round_trip(exported, records):
    data, out = exported
    written = [r["status"] for r in data["_checkpoint"]["records"]]
    assert "Failed - Agent got blocked" in written and "Failed - Agent timed out" in written
    assert set(written) <= CARLA_STATUSES
    assert [X.status_from_carla(s) for s in written] == [r.status for r in records]
    read = load_carla_json(out / f"{SUITE}.json", method="late", suite=SUITE, seed=0).routes["status"]
    assert list(read) == written
    for ours in ("Completed", "Failed - Dev", "Failed - TO", "Failed - Block", "Failed - Agent error"):
        assert X.carla_status(ours) in CARLA_STATUSES and X.status_from_carla(X.carla_status(ours)) == ours
    assert X.carla_status("Failed - Agent error: RuntimeError: boom") == "Failed - Agent crashed"


def test_routes_xml_has_one_route_per_record_with_a_weather(exported, records):
    _, out = exported
    root = ET.parse(out / f"{SUITE}.xml").getroot()
    routes = list(root.iter("route"))
    assert root.tag == "routes" and len(routes) == len(records) == len(list(root.iter("weather")))
    for el, rec in zip(routes, records):
        assert el.get("id") == str(rec.route_id) and el.get("town") == rec.map_name
        pts = [(float(w.get("x")), float(w.get("y")), float(w.get("z"))) for w in el.iter("waypoint")]
        assert len(pts) >= 2
        chord = sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))
        assert 0.95 * rec.length_m <= chord <= rec.length_m + 1e-3
        weather = el.find("weather")
        assert weather.get("id") == X.weather_id(rec.weather, rec.daylight)
        assert set(weather.attrib) == {"id", *X.WEATHER_ATTRS}
        words = re.findall("[A-Z][^A-Z]*", weather.get("id"))   # how TransFuser's parser splits it
        assert words[-1].lower() == rec.daylight
    assert X.weather_id("hard_rain", "noon") == "HardRainNoon"


def _synthetic_records() -> list[RouteRecord]:
    ev = [Event("Ped", 1.0, 10.25, -3.5, 7), Event("Veh", 2.0, 11.0, 4.0, 8),
          Event("Stat", 3.0, 12.0, 5.0, 9), Event("Red", 4.0, 13.0, 6.0, 3),
          Event("OR", 5.0, 14.0, 7.0, None, 12.3456789),
          Event("OR", 6.0, 15.0, 8.0, None, 2.0)]
    return [
        RouteRecord(SUITE, 0, "town01", "clear", "noon", 400.0, 1.0, ev, "Completed", 60.0, 14.3456789),
        RouteRecord(SUITE, 1, "town02", "fog", "dusk", 500.0, 0.4, [Event("Dev", 9.0, 1.0, 2.0)],
                    "Failed - Dev", 30.0),
        RouteRecord(SUITE, 2, "town03", "wet", "night", 450.0, 0.3, [Event("TO", 99.0, 3.0, 4.0)],
                    "Failed - TO", 99.0),
        RouteRecord(SUITE, 3, "town04", "mid_rain", "dawn", 420.0, 0.6, [Event("Block", 50.0, 5.0, 6.0)],
                    "Failed - Block", 50.0),
        RouteRecord(SUITE, 4, "town05", "hard_rain", "sunset", 410.0, 0.0, [],
                    "Failed - Agent error: RuntimeError: boom", 1.5),
    ]


def test_synthetic_records_with_every_event_kind(tmp_path):
    recs = _synthetic_records()
    data = X.result_file(recs, total_routes=len(recs))
    inf = [r["infractions"] for r in data["_checkpoint"]["records"]]
    assert [len(inf[0][X.KIND_TO_KEY[k]]) for k in ("Ped", "Veh", "Stat", "Red", "OR")] == [1, 1, 1, 1, 1]
    assert inf[0]["collisions_pedestrian"][0] == \
        "Agent collided against object with type=walker.pedestrian and id=7 at (x=10.25, y=-3.5, z=0.0)"
    assert inf[0]["red_light"][0] == "Agent ran a red light 3 at (x=13.0, y=6.0, z=0.0)"
    assert inf[0]["outside_route_lanes"][0].startswith(
        "Agent went outside its route lanes for about 14.345679 meters (3.59% of the completed route)")
    assert inf[1]["route_dev"] == ["Agent deviated from the route at (x=1.0, y=2.0, z=0.0)"]
    assert inf[2]["route_timeout"] == ["Route timeout."]
    assert inf[3]["vehicle_blocked"] == ["Agent got blocked at (x=5.0, y=6.0, z=0.0)"]
    for msg in inf[0]["collisions_vehicle"] + inf[1]["route_dev"] + inf[3]["vehicle_blocked"]:
        xyz = LOCATION.findall(msg)[0][1:-1].split(", ")
        assert [float(c[2:]) for c in xyz][2] == 0.0
    assert float(METRES.findall(inf[0]["outside_route_lanes"][0])[0]) == pytest.approx(14.3456789, abs=5e-7)
    assert [r["status"] for r in data["_checkpoint"]["records"]][1:] == [
        "Failed - Agent deviated from the route", "Failed - Agent timed out", "Failed - Agent got blocked",
        "Failed - Agent crashed"]
    assert data["_checkpoint"]["records"][4]["meta"]["agent_error"] == "RuntimeError: boom"
    path = tmp_path / "synthetic.json"
    path.write_text(json.dumps(data))
    got, want = load_carla_json(path, method="x", suite=SUITE, seed=0).runs.iloc[0], aggregate(recs)
    for k in ("DS", "RC", "IS") + tuple(k for k in KINDS if k != "OR"):
        assert got[k] == pytest.approx(want[k], abs=1e-9), k
    assert abs(got["OR"] - want["OR"]) <= _off_route_tolerance(len(recs), want["km_driven"])


def test_entry_status_as_the_leaderboard_sets_it():
    recs = _synthetic_records()
    assert X.result_file(recs[:1])["entry_status"] == "Finished"
    assert X.result_file(recs[:1])["_checkpoint"]["global_record"]["scores_std_dev"]["score_route"] == "NaN"
    assert X.result_file(recs)["entry_status"] == "Finished with agent errors"
    partial = X.result_file(recs, total_routes=36)
    assert (partial["entry_status"], partial["eligible"], partial["_checkpoint"]["progress"]) == \
        ("Finished with missing data", False, [5, 36])


def test_missing_suite_names_the_directory_and_its_suites(tmp_path, capsys):
    assert X.suites_in(RUN) == ["longest6", "town05long"]
    with pytest.raises(X.ExportError, match=r"late-pe_none-se_off-quick-s0.*longest6, town05long"):
        X.export_carla(RUN, "train", tmp_path)
    assert _cli([str(RUN), "--suite", "train", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "ablate export: error:" in err and str(RUN) in err and "longest6, town05long" in err
    assert not list(tmp_path.iterdir())
