"""`ablate export`: an evaluation written as CARLA leaderboard 1.0 result files.

Per suite, two files in the output directory:

* ``<suite>.json`` — the result file the leaderboard 1.0 writes (its ``statistics_manager`` and
  ``checkpoint_tools``): ``_checkpoint`` (``global_record``, ``progress``, ``records``),
  ``entry_status``, ``eligible``, ``labels``, ``sensors``, ``values``. One record per route with
  the leaderboard's infraction keys, message strings and status strings; ``meta`` carries the
  leaderboard's ``route_length`` / ``duration_game`` / ``duration_system`` plus ``town``,
  ``weather`` and ``daylight``, which ``ablate.results.load_carla_json`` reads.
* ``<suite>.xml`` — the suite's routes in the leaderboard's routes-file layout (one ``<route id
  town>`` with its waypoints and one ``<weather id=...>`` each), our map names as the towns.

Reading the JSON back with ``ablate table METHOD=<suite>.json@<suite>`` gives the numbers of
``metrics.json``. See ``docs/export.md`` for feeding the files to CARLA tooling and what differs.
"""

from __future__ import annotations

import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from ablate.files import ensure_dir, read_json
from ablate.sim.scoring import Event, RouteRecord, off_route_m, off_route_pct, score_route

FORMATS = ("carla",)

#: The leaderboard 1.0 RouteRecord's infraction lists, in its order.
INFRACTION_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light",
                   "stop_infraction", "outside_route_lanes", "route_dev", "route_timeout",
                   "vehicle_blocked")
#: Our event kinds -> the leaderboard's infraction list they go to (OR is written per route).
KIND_TO_KEY = {"Ped": "collisions_pedestrian", "Veh": "collisions_vehicle", "Stat": "collisions_layout",
               "Red": "red_light", "OR": "outside_route_lanes", "Dev": "route_dev",
               "TO": "route_timeout", "Block": "vehicle_blocked"}
#: ``labels`` and the infraction part of ``values``, in the order the leaderboard writes them.
LABELS = ("Avg. driving score", "Avg. route completion", "Avg. infraction penalty",
          "Collisions with pedestrians", "Collisions with vehicles", "Collisions with layout",
          "Red lights infractions", "Stop sign infractions", "Off-road infractions", "Route deviations",
          "Route timeouts", "Agent blocked")
VALUE_SCORES = ("score_composed", "score_route", "score_penalty")
VALUE_INFRACTIONS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light",
                     "stop_infraction", "outside_route_lanes", "route_dev", "route_timeout",
                     "vehicle_blocked")

#: Our statuses -> the leaderboard's ("Failed - " + its failure text).
STATUS_TO_CARLA = {
    "Completed": "Completed",
    "Failed - Dev": "Failed - Agent deviated from the route",
    "Failed - TO": "Failed - Agent timed out",
    "Failed - Block": "Failed - Agent got blocked",
    "Failed - Agent error": "Failed - Agent crashed",
}
CARLA_TO_STATUS = {v: k for k, v in STATUS_TO_CARLA.items()}

#: What the collided actor's CARLA type id starts with (consumers classify by the prefix).
ACTOR_TYPES = {"Ped": "walker.pedestrian", "Veh": "vehicle.car", "Stat": "static.prop"}
#: The leaderboard's icon names of the sensors our model agents read.
SENSOR_ICONS = {"camera": "carla_camera", "lidar": "carla_lidar", "speed": "carla_speedometer"}
#: The leaderboard's value for a duration it was not given; we do not time routes in wall-clock.
UNMEASURED_S = -1

WAYPOINT_SPACING_M = 10.0
#: Nearest CARLA weather parameters of our weathers (cloudy, wet, mid_rain, hard_rain as the
#: longest6 routes file sets them; clear and fog have no counterpart there).
WEATHER_PARAMS = {
    "clear": dict(cloudiness=15.0, wind_intensity=0.35),
    "cloudy": dict(cloudiness=80.0, wind_intensity=0.35),
    "wet": dict(cloudiness=20.0, precipitation_deposits=50.0, wind_intensity=0.35),
    "mid_rain": dict(cloudiness=80.0, precipitation=30.0, precipitation_deposits=50.0, wind_intensity=0.4),
    "hard_rain": dict(cloudiness=90.0, precipitation=60.0, precipitation_deposits=100.0, wind_intensity=1.0),
    "fog": dict(cloudiness=60.0, wind_intensity=0.35, fog_density=60.0, fog_distance=10.0, fog_falloff=1.0),
}
#: Sun (azimuth, altitude) in degrees per daylight; altitudes as longest6's daytimes (dusk = twilight).
DAYLIGHT_SUN = {"noon": (180.0, 75.0), "morning": (135.0, 35.0), "sunset": (270.0, 15.0),
                "dusk": (270.0, 0.0), "dawn": (90.0, 5.0), "night": (0.0, -80.0)}
WEATHER_ATTRS = ("cloudiness", "precipitation", "precipitation_deposits", "wind_intensity",
                 "sun_azimuth_angle", "sun_altitude_angle", "fog_density", "fog_distance", "fog_falloff",
                 "wetness")


class ExportError(ValueError):
    """An evaluation that cannot be exported; the message names the directory or route."""


# --------------------------------------------------------------------------- statuses and messages
def carla_status(status: str) -> str:
    """Our route status as the leaderboard's; unknown statuses are kept as they are."""
    if status.startswith("Failed - Agent error"):   # carries the exception text after a colon
        return STATUS_TO_CARLA["Failed - Agent error"]
    return STATUS_TO_CARLA.get(status, status)


def status_from_carla(status: str) -> str:
    """The leaderboard's status as ours (inverse of ``carla_status``)."""
    return CARLA_TO_STATUS.get(status, status)


def _at(x: float, y: float) -> str:
    # the leaderboard rounds locations to 3 decimals; our world is flat, z = 0
    return f"(x={round(float(x), 3)}, y={round(float(y), 3)}, z=0.0)"


def _actor_id(ev: Event):
    return -1 if ev.actor_id is None else ev.actor_id


def event_message(ev: Event) -> str:
    """The leaderboard's message for one of our events (not OR: that one is per route)."""
    if ev.kind in ACTOR_TYPES:
        return (f"Agent collided against object with type={ACTOR_TYPES[ev.kind]} and id={_actor_id(ev)} "
                f"at {_at(ev.x, ev.y)}")
    if ev.kind == "Red":
        return f"Agent ran a red light {_actor_id(ev)} at {_at(ev.x, ev.y)}"
    if ev.kind == "Dev":
        return f"Agent deviated from the route at {_at(ev.x, ev.y)}"
    if ev.kind == "Block":
        return f"Agent got blocked at {_at(ev.x, ev.y)}"
    if ev.kind == "TO":
        return "Route timeout."
    raise ValueError(f"no per-event leaderboard message for kind {ev.kind!r}")


def off_route_message(rec: RouteRecord) -> str:
    """The leaderboard's single off-route message of a route; metres with 6 decimals (it writes
    3) so that the off-route rate read back from the text matches ours."""
    return (f"Agent went outside its route lanes for about {off_route_m(rec):.6f} meters "
            f"({round(off_route_pct(rec), 2)}% of the completed route)")


# --------------------------------------------------------------------------- result JSON
def route_index(rec: RouteRecord) -> int:
    try:
        return int(rec.route_id)
    except (TypeError, ValueError):
        raise ExportError(f"route id {rec.route_id!r} is not a route index of its suite") from None


def route_infractions(rec: RouteRecord) -> dict:
    infractions = {k: [] for k in INFRACTION_KEYS}
    for ev in rec.events:
        if ev.kind != "OR":
            infractions[KIND_TO_KEY[ev.kind]].append(event_message(ev))
    if off_route_m(rec) > 0:
        infractions["outside_route_lanes"].append(off_route_message(rec))
    return infractions


def route_entry(rec: RouteRecord) -> dict:
    """One ``_checkpoint.records`` entry of the leaderboard 1.0."""
    s = score_route(rec)
    n = route_index(rec)
    meta = {"duration_game": rec.duration_s, "duration_system": UNMEASURED_S, "route_length": rec.length_m,
            "town": rec.map_name, "weather": rec.weather, "daylight": rec.daylight}
    if rec.status.startswith("Failed - Agent error:"):   # the leaderboard's status drops the reason
        meta["agent_error"] = rec.status.split(":", 1)[1].strip()
    return {"route_id": f"RouteScenario_{n}", "index": n, "status": carla_status(rec.status),
            "infractions": route_infractions(rec), "meta": meta,
            "scores": {"score_route": s["RC"], "score_penalty": s["IS"], "score_composed": s["DS"]}}


def _per_km_sums(entries: list[dict]) -> dict:
    # the leaderboard sums each route's infractions per km; routes never started are skipped
    sums = {k: 0 for k in INFRACTION_KEYS}
    for e in entries:
        if e["scores"]["score_route"] == 0:
            continue
        km = e["scores"]["score_route"] / 100 * e["meta"]["route_length"] / 1000.0
        for k in INFRACTION_KEYS:
            sums[k] += len(e["infractions"][k]) / km
    return sums


def _score_stats(entries: list[dict], total_routes: int) -> tuple[dict, dict]:
    keys = ("score_route", "score_penalty", "score_composed")
    mean = {k: sum(e["scores"][k] for e in entries) / float(total_routes) for k in keys}
    if total_routes == 1:
        return mean, {k: "NaN" for k in keys}
    std = {k: math.sqrt(sum((e["scores"][k] - mean[k]) ** 2 for e in entries) / float(total_routes - 1))
           for k in keys}
    return mean, std


def global_record(entries: list[dict], total_routes: int) -> dict:
    """``_checkpoint.global_record`` by the leaderboard 1.0 formula: scores averaged over the
    suite's routes, infractions as the *sum* of per-route rates per km."""
    mean, std = _score_stats(entries, total_routes)
    meta = {"total_length": sum(e["meta"]["route_length"] for e in entries),
            "duration_game": sum(e["meta"]["duration_game"] for e in entries),
            "duration_system": sum(e["meta"]["duration_system"] for e in entries)}
    failed = [[e["route_id"], e["index"], e["status"]] for e in entries if e["status"] != "Completed"]
    if failed:
        meta["exceptions"] = failed
    return {"route_id": -1, "index": -1, "status": "Failed" if failed else "Completed",
            "infractions": _per_km_sums(entries), "scores": mean, "scores_std_dev": std, "meta": meta}


def entry_status(entries: list[dict], total_routes: int) -> tuple[str, bool]:
    """(entry_status, eligible) as the leaderboard 1.0 sets them at the end of an evaluation.
    Its test is "Agent" anywhere in a route status, so a blocked or deviated route counts too."""
    if len(entries) != total_routes:
        return "Finished with missing data", False
    if any("Agent" in e["status"] for e in entries):
        return "Finished with agent errors", True
    return "Finished", True


def result_file(records: list[RouteRecord], total_routes: int | None = None, sensors=()) -> dict:
    """The whole leaderboard 1.0 result file of one suite's route records."""
    if not records:
        raise ExportError("no route records to export")
    total = len(records) if total_routes is None else int(total_routes)
    entries = [route_entry(r) for r in records]
    glob = global_record(entries, total)
    status, eligible = entry_status(entries, total)
    values = [f"{glob['scores'][k]:.3f}" for k in VALUE_SCORES]
    values += [f"{glob['infractions'][k]:.3f}" for k in VALUE_INFRACTIONS]
    return {"_checkpoint": {"global_record": glob, "progress": [len(entries), total], "records": entries},
            "entry_status": status, "eligible": eligible, "labels": list(LABELS), "sensors": list(sensors),
            "values": values}


def sensor_icons(fusion: str | None) -> list[str]:
    """Sensors the agent read, by the leaderboard's icon names; none for the privileged expert."""
    if not fusion:
        return []
    from fusions.registry import fusion_defaults, list_fusions
    if fusion not in list_fusions():
        return [SENSOR_ICONS[n] for n in ("camera", "lidar", "speed")]
    d = fusion_defaults(fusion)        # the inputs the fusion declares, never its name
    given = (("camera", d["camera_input"] != "none"), ("lidar", d["lidar_input"] == "lidar"))
    used = [s for s, on in given if on]
    return [SENSOR_ICONS[n] for n in (*used, "speed")]


# --------------------------------------------------------------------------- routes XML
def weather_id(weather: str, daylight: str) -> str:
    """CamelCase weather then daytime ("hard_rain", "noon" -> "HardRainNoon"): TransFuser's
    parser takes the last capitalised word as the daytime and the rest as the weather."""
    return "".join(w.capitalize() for w in f"{weather}_{daylight}".split("_"))


def weather_attributes(weather: str, daylight: str) -> dict:
    params = {k: 0.0 for k in WEATHER_ATTRS}
    params.update(WEATHER_PARAMS.get(weather, {}))
    params["sun_azimuth_angle"], params["sun_altitude_angle"] = DAYLIGHT_SUN.get(daylight, (0.0, 75.0))
    return {"id": weather_id(weather, daylight), **{k: f"{params[k]:.6f}" for k in WEATHER_ATTRS}}


def waypoints(route) -> list[tuple[float, float, float]]:
    """(x, y, yaw in degrees) every WAYPOINT_SPACING_M along a planned route, and its end.
    Our frame, like CARLA's, has y pointing right of x seen from above, so yaw carries over."""
    import numpy as np
    marks = np.arange(0.0, route.length, WAYPOINT_SPACING_M)
    idx = np.unique(np.append(np.searchsorted(route.s, marks), len(route.s) - 1))
    return [(float(route.xy[i, 0]), float(route.xy[i, 1]), math.degrees(float(route.heading[i])))
            for i in idx]


def _num(v: float) -> str:
    return repr(round(v, 4))     # 0.1 mm / 0.0001 deg: far below the planner's resolution


def route_element(spec, route) -> ET.Element:
    el = ET.Element("route", {"id": str(spec.index), "town": spec.map_name})
    for x, y, yaw in waypoints(route):
        ET.SubElement(el, "waypoint", {"pitch": "0.0", "roll": "0.0", "x": _num(x), "y": _num(y),
                                       "yaw": _num(yaw), "z": "0.0"})
    ET.SubElement(el, "weather", weather_attributes(spec.weather, spec.daylight))
    return el


def routes_xml(pairs) -> ET.ElementTree:
    """The leaderboard routes file of (RouteSpec, planned Route) pairs."""
    root = ET.Element("routes")
    for spec, route in pairs:
        root.append(route_element(spec, route))
    tree = ET.ElementTree(root)
    ET.indent(tree, space="   ")
    return tree


def plan_suite(suite: str, world_cfg, records: list[RouteRecord]) -> list:
    """(RouteSpec, Route) of every route of the suite; checks the records were driven on them."""
    from ablate.sim.suites import get_suite
    from ablate.sim.world import get_world, plan_route
    specs = get_suite(suite, world_cfg)
    worlds = {}     # get_world builds a map on every call: once per map here
    for s in specs:
        if (s.map_name, s.map_seed) not in worlds:
            worlds[s.map_name, s.map_seed] = get_world(s.map_name, s.map_seed)
    pairs = [(s, plan_route(worlds[s.map_name, s.map_seed], s.route_seed, s.length_m)) for s in specs]
    for rec in records:
        n = route_index(rec)
        if not 0 <= n < len(pairs) or pairs[n][0].map_name != rec.map_name \
                or abs(pairs[n][1].length - rec.length_m) > 1e-6:
            raise ExportError(f"route {rec.route_id} of {suite} was not driven on the suite's route {n} "
                              f"at this world config (a different preset or suite version?)")
    return pairs


# --------------------------------------------------------------------------- a directory
def suites_in(eval_dir) -> list[str]:
    """Suites with finished route records in a run / evaluation directory."""
    return [p.stem for p in sorted((Path(eval_dir) / "routes").glob("*.jsonl")) if not p.name.startswith(".")]


def read_records(eval_dir, suite: str) -> list[RouteRecord]:
    path = Path(eval_dir) / "routes" / f"{suite}.jsonl"
    if not path.is_file():
        have = ", ".join(suites_in(eval_dir)) or "none"
        raise ExportError(f"{eval_dir}: no route records for suite {suite!r} (routes/{suite}.jsonl); "
                          f"suites there: {have}")
    from ablate.results import ResultsError, read_routes
    try:
        return read_routes(eval_dir, suite)
    except ResultsError as e:
        raise ExportError(str(e)) from e


def _read_json(path: Path) -> dict:
    return read_json(path, "run metrics", error=ExportError) if path.is_file() else {}


def _world_config(eval_dir: Path):
    from ablate import config as C
    path = eval_dir / "config.json"
    if not path.is_file():
        raise ExportError(f"{eval_dir}: no config.json; its world config fixes the suite's route geometry")
    # the world section alone: the rest of a run's config is not needed (nor its model registry)
    world = read_json(path, "run config", error=ExportError).get("world", {})
    return C.from_dict(C.WorldConfig, world, "world.")


def export_carla(eval_dir, suite: str, out_dir, world_cfg=None) -> list[Path]:
    """Write ``out_dir/<suite>.json`` (leaderboard 1.0 result file) and ``out_dir/<suite>.xml``
    (its routes file) for one evaluated suite of ``eval_dir``; returns the two paths.
    ``world_cfg`` defaults to the world config of ``eval_dir/config.json``."""
    eval_dir, out_dir = Path(eval_dir), Path(out_dir)
    records = read_records(eval_dir, suite)
    if not records:
        raise ExportError(f"{eval_dir}: routes/{suite}.jsonl holds no route records")
    pairs = plan_suite(suite, world_cfg or _world_config(eval_dir), records)
    # a run's metrics.json names its fusion; an expert evaluation's does not (no sensors)
    fusion = _read_json(eval_dir / "metrics.json").get("fusion")
    data = result_file(records, total_routes=len(pairs), sensors=sensor_icons(fusion))
    ensure_dir(out_dir)
    json_path, xml_path = out_dir / f"{suite}.json", out_dir / f"{suite}.xml"
    # indent 4 and sorted keys: the leaderboard's own json.dump settings
    json_path.write_text(json.dumps(data, indent=4, sort_keys=True) + "\n")
    routes_xml(pairs).write(xml_path, encoding="UTF-8", xml_declaration=True)
    return [json_path, xml_path]


# --------------------------------------------------------------------------- CLI
def add_arguments(p) -> None:
    p.add_argument("eval_dir", metavar="RUN_OR_EVAL_DIR",
                   help="a run or evaluation directory (config.json, routes/<suite>.jsonl)")
    p.add_argument("--suite", action="append", default=None,
                   help="suite to export (repeatable; default: every suite with route records there)")
    p.add_argument("--format", choices=FORMATS, default="carla",
                   help="carla: leaderboard 1.0 result JSON + routes XML per suite")
    p.add_argument("-o", "--out", default=None, help="output directory (default: RUN_OR_EVAL_DIR/carla)")


def main(args) -> int:
    eval_dir = Path(args.eval_dir)
    out = Path(args.out) if args.out else eval_dir / "carla"
    suites = args.suite or suites_in(eval_dir)
    try:
        if not suites:
            raise ExportError(f"{eval_dir}: no routes/<suite>.jsonl, nothing evaluated to export")
        for suite in suites:
            for path in export_carla(eval_dir, suite, out):
                print(f"wrote {path}")
    except ExportError as e:
        print(f"ablate export: error: {e}", file=sys.stderr)
        return 2
    return 0
