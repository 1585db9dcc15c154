"""CARLA leaderboard 1.0 scoring against hand-computed cases."""

import math

import numpy as np
import pytest

from ablate.sim.scoring import (ENDING_NAMES, ENDINGS, KINDS, PINNED_M, AgentBlockedTest, Event, EventLog,
                                InRouteTest, LeaderboardEventLog, OutsideRouteLanesTest, ProgressBlockTest,
                                RouteRecord, aggregate, ds_losses, route_ending, score_route)


def rec(completion=1.0, length_m=1000.0, events=(), off_route_m=0.0, status="Completed", rid=0):
    return RouteRecord(suite="longest6", route_id=rid, map_name="m0", weather="Clear", daylight="Noon",
                       length_m=length_m, completion=completion, events=list(events), status=status,
                       duration_s=60.0, off_route_m=off_route_m)


def ev(kind, t=0.0, actor=None, value=0.0):
    return Event(kind, t, 1.0, 2.0, actor, value)


def test_clean_route():
    assert score_route(rec()) == {"DS": 100.0, "RC": 100.0, "IS": 1.0}


@pytest.mark.parametrize("kind,penalty", [("Ped", 0.50), ("Veh", 0.60), ("Stat", 0.65), ("Red", 0.70)])
def test_each_collision_and_red_penalty(kind, penalty):
    s = score_route(rec(events=[ev(kind)]))
    assert s["IS"] == pytest.approx(penalty)
    assert s["DS"] == pytest.approx(100 * penalty)
    s2 = score_route(rec(events=[ev(kind), ev(kind, t=10)]))
    assert s2["IS"] == pytest.approx(penalty ** 2)


def test_ds_losses_lift_one_factor_at_a_time():
    # RC 50 %, one vehicle and one red light, 10 % off-route: DS = 50 x 0.6 x 0.7 x 0.9 = 18.9
    r = rec(completion=0.5, off_route_m=50.0, events=[ev("Veh"), ev("Red", t=5), ev("OR", value=50.0)],
            status="Failed - Block")
    lost = ds_losses(r)
    ds = score_route(r)["DS"]
    assert ds == pytest.approx(18.9)
    assert lost == pytest.approx({"Ped": 0.0, "Veh": 50 * 0.7 * 0.9 - ds, "Stat": 0.0,
                                  "Red": 50 * 0.6 * 0.9 - ds, "OR": 50 * 0.6 * 0.7 - ds,
                                  "unfinished": 100 * 0.6 * 0.7 * 0.9 - ds})
    assert ds_losses(rec()) == pytest.approx(dict.fromkeys(lost, 0.0))   # a clean, finished route


@pytest.mark.parametrize("kind", ["Dev", "TO", "Block"])
def test_route_ending_events_cost_only_completion(kind):
    s = score_route(rec(completion=0.4, events=[ev(kind)], status=f"Failed - {kind}"))
    assert s == {"RC": pytest.approx(40.0), "IS": pytest.approx(1.0), "DS": pytest.approx(40.0)}


def test_off_route_penalty_is_percentage_of_completed_route():
    # 500 m driven (50 % of 1 km), 50 m of it off-route -> 10 % -> IS x 0.9
    s = score_route(rec(completion=0.5, off_route_m=50.0, events=[ev("OR", value=50.0)]))
    assert s["IS"] == pytest.approx(0.9)
    assert s["RC"] == pytest.approx(50.0)
    assert s["DS"] == pytest.approx(45.0)
    # OR events alone (off_route_m not filled) give the same result
    s2 = score_route(rec(completion=0.5, events=[ev("OR", value=30.0), ev("OR", value=20.0)]))
    assert s2["IS"] == pytest.approx(0.9)


def test_mixed_route_product():
    # vehicle 0.6 x red 0.7 x ped 0.5 x (1 - 20/100) ; RC 80
    s = score_route(rec(completion=0.8, off_route_m=160.0,
                        events=[ev("Veh", actor=3), ev("Red", actor=9), ev("Ped", actor=5),
                                ev("OR", value=160.0)]))
    is_ = 0.6 * 0.7 * 0.5 * 0.8
    assert s["IS"] == pytest.approx(is_)
    assert s["DS"] == pytest.approx(80 * is_)


def test_off_route_clipped_and_not_moving():
    assert score_route(rec(completion=0.1, off_route_m=500.0))["IS"] == 0.0
    s = score_route(rec(completion=0.0, off_route_m=1.0))
    assert s == {"DS": 0.0, "RC": 0.0, "IS": 0.0}


def test_event_log_dedup_same_actor_window():
    log = EventLog(window_s=2.0)
    assert log.add("Veh", 0.0, 0, 0, actor_id=7)
    assert not log.add("Veh", 0.5, 0, 0, actor_id=7)      # repeat
    assert not log.add("Veh", 1.9, 0, 0, actor_id=7)      # still inside 2 s of the counted hit
    assert log.add("Veh", 0.6, 0, 0, actor_id=8)          # another actor
    assert log.add("Stat", 1.0, 0, 0, actor_id=7)         # another kind
    assert log.add("Veh", 2.5, 0, 0, actor_id=7)          # window over
    assert log.add("OR", 3.0, 0, 0, value=4.0)            # no actor: always counted
    assert log.add("OR", 3.1, 0, 0, value=4.0)
    assert log.count("Veh") == 3 and len(log) == 6


def test_unknown_kind():
    with pytest.raises(ValueError, match="Ped"):
        Event("Foo", 0, 0, 0)


def test_roundtrip():
    r = rec(completion=0.7, events=[ev("Veh", t=1.5, actor=3), ev("OR", value=12.5)], off_route_m=12.5,
            status="Failed - TO", rid="r3")
    d = r.to_dict()
    import json
    r2 = RouteRecord.from_dict(json.loads(json.dumps(d)))
    assert r2 == r
    assert r2.events[0].actor_id == 3


def test_aggregate_hand_computed():
    r1 = rec(completion=1.0, length_m=1000, events=[ev("Veh", actor=1), ev("Red", actor=2)], rid=1)
    r2 = rec(completion=0.5, length_m=2000, events=[ev("Ped", actor=3), ev("TO")],
             status="Failed - TO", off_route_m=100.0, rid=2)
    r3 = rec(completion=0.25, length_m=2000, events=[ev("Block"), ev("Stat", actor=4), ev("Veh", actor=5)],
             status="Failed - Block", rid=3)
    a = aggregate([r1, r2, r3])
    # route scores
    ds1, is1 = 100 * 0.6 * 0.7, 0.6 * 0.7
    is2 = 0.5 * (1 - 100 / 1000)          # 100 m off-route of 1000 m driven
    ds2 = 50 * is2
    is3 = 0.65 * 0.6
    ds3 = 25 * is3
    assert a["DS"] == pytest.approx((ds1 + ds2 + ds3) / 3)
    assert a["RC"] == pytest.approx((100 + 50 + 25) / 3)
    assert a["IS"] == pytest.approx((is1 + is2 + is3) / 3)
    # km driven = 1.0 + 1.0 + 0.5 = 2.5
    assert a["km_driven"] == pytest.approx(2.5)
    assert a["n_routes"] == 3
    assert a["Veh"] == pytest.approx(2 / 2.5)
    assert a["Ped"] == pytest.approx(1 / 2.5)
    assert a["Stat"] == pytest.approx(1 / 2.5)
    assert a["Red"] == pytest.approx(1 / 2.5)
    assert a["Dev"] == 0.0
    assert a["TO"] == pytest.approx(1 / 2.5)
    assert a["Block"] == pytest.approx(1 / 2.5)
    # OR: 0.1 km off-route / 2.5 km driven x 100 = 4 (% of the driven distance)
    assert a["OR"] == pytest.approx(4.0)
    assert set(KINDS) <= set(a)


def test_aggregate_not_the_leaderboard_sum_of_route_rates():
    # leaderboard 1.0 would give 1/0.1 + 0/1 = 10 collisions per km; corrected: 1 / 1.1
    a = aggregate([rec(completion=0.1, events=[ev("Veh", actor=1)]), rec(completion=1.0)])
    assert a["Veh"] == pytest.approx(1 / 1.1)


def test_aggregate_empty_and_zero_km():
    a = aggregate([])
    assert a["n_routes"] == 0 and math.isnan(a["DS"])
    z = aggregate([rec(completion=0.0, events=[ev("Veh", actor=1)])])
    assert z["km_driven"] == 0.0 and z["Veh"] == pytest.approx(1000.0)


# ------------------------------------------------------------- leaderboard 1.0 criteria (suite v2)
DT = 0.1


def test_frozen_in_contact_with_one_cone_for_150_s_is_one_event():
    log = LeaderboardEventLog()
    n = 0
    for k in range(1, 1501):                      # 150 s at 10 Hz, the cone touched every tick
        n += log.add("Stat", k * DT, 10.0, 5.0, actor_id=42)
        log.update(k * DT, 10.0, 5.0)
    assert n == 1 and log.count("Stat") == 1


def test_repeated_hits_on_one_vehicle():
    log = LeaderboardEventLog()
    assert log.add("Veh", 0.0, 0.0, 0.0, actor_id=7)
    log.update(0.0, 0.0, 0.0)
    log.update(3.0, 6.0, 0.0)                     # 6 m away: the location is forgotten
    assert not log.add("Veh", 3.0, 6.0, 0.0, actor_id=7)      # the last actor, within 5 s
    log.update(5.0, 6.0, 0.0)
    assert not log.add("Veh", 5.0, 6.0, 0.0, actor_id=7)      # 5 s is not "more than 5 s"
    log.update(5.1, 6.0, 0.0)
    assert log.add("Veh", 5.1, 6.0, 0.0, actor_id=7)          # id forgotten, far from the first hit
    log.update(10.3, 7.0, 0.0)
    assert not log.add("Veh", 10.3, 7.0, 0.0, actor_id=7)     # id forgotten, but 1 m from the last hit
    assert log.count("Veh") == 2


def test_two_collisions_2_m_apart_with_different_actors_count_once():
    log = LeaderboardEventLog()
    assert log.add("Veh", 0.0, 0.0, 0.0, actor_id=1)
    log.update(0.0, 0.0, 0.0)
    assert not log.add("Ped", 0.5, 2.0, 0.0, actor_id=2)      # 2 m <= 3 m from a registered hit
    assert log.add("Stat", 0.6, 3.5, 0.0, actor_id=3)         # 3.5 m: a new collision
    assert [e.kind for e in log] == ["Veh", "Stat"]


def test_a_location_is_forgotten_beyond_5_m_and_kept_within():
    log = LeaderboardEventLog()
    log.add("Stat", 0.0, 0.0, 0.0, actor_id=1)
    log.update(1.0, 5.0, 0.0)                     # exactly 5 m: kept
    assert not log.add("Veh", 2.0, 1.0, 0.0, actor_id=2)
    log.update(3.0, 5.5, 0.0)                     # 5.5 m: forgotten
    assert log.add("Veh", 4.0, 1.0, 0.0, actor_id=2)


def test_map_layout_hits_are_deduplicated_by_location_only():
    log = LeaderboardEventLog()
    assert log.add("Stat", 0.0, 0.0, 0.0, actor_id=1_000_003, layout=True)
    log.update(0.0, 0.0, 0.0)
    assert not log.add("Stat", 0.5, 2.0, 0.0, actor_id=1_000_003, layout=True)
    assert log.add("Stat", 1.0, 4.0, 0.0, actor_id=1_000_003, layout=True)   # an actor would be ignored
    a = LeaderboardEventLog()
    a.add("Stat", 0.0, 0.0, 0.0, actor_id=9)
    assert not a.add("Stat", 1.0, 4.0, 0.0, actor_id=9)


def test_red_light_never_twice_in_a_row_for_one_light():
    log = LeaderboardEventLog()
    assert log.add("Red", 0.0, 0, 0, actor_id="J1:0")
    assert not log.add("Red", 60.0, 0, 0, actor_id="J1:0")
    assert log.add("Red", 70.0, 0, 0, actor_id="J2:1")
    assert log.add("Red", 80.0, 0, 0, actor_id="J1:0")
    assert log.add("OR", 80.0, 0, 0, value=3.0) and log.add("OR", 80.1, 0, 0, value=3.0)


def _stand_still(test, until_s: float) -> bool:
    t = 0.0
    while t < until_s - 1e-9:
        t = round(t + DT, 6)
        test.update(t, 0.0, 0.0)
    return test.blocked(t)


def test_agent_blocked_at_181_s_not_at_179_s():
    assert not _stand_still(AgentBlockedTest(), 179.0)
    assert not _stand_still(AgentBlockedTest(), 180.1)     # 180 s since the first tick at 0.1 s
    assert _stand_still(AgentBlockedTest(), 180.2)
    assert _stand_still(AgentBlockedTest(), 181.0)


def test_agent_blocked_timer_restarts_at_the_speed_threshold():
    b = AgentBlockedTest()
    b.update(0.1, 0.0, 0.0)
    b.update(100.0, 0.0, 0.1)                     # 0.1 m/s is not below 0.1 m/s
    b.update(279.0, 0.0, 0.09)
    assert not b.blocked(279.0)
    b.update(280.1, 0.0, 0.0)
    assert b.blocked(280.1)


def test_v1_block_is_no_progress_for_90_s():
    b = ProgressBlockTest(90.0, 1.0)
    b.restart(0.0, 0.0)
    b.update(50.0, 0.9, 5.0)                      # moving but 0.9 m of progress: no reset
    assert not b.blocked(90.0) and b.blocked(90.1)
    b.update(91.0, 1.0, 0.0)
    assert not b.blocked(181.0) and b.blocked(181.1)


def _straight(n=1001):
    xy = np.stack([np.arange(n, dtype=float), np.zeros(n)], 1)
    return xy, np.arange(n, dtype=float), np.zeros(n)


def test_in_route_30_m_from_the_route_is_a_deviation():
    xy, s, _ = _straight()
    assert not InRouteTest(xy, s).deviated(0.0, 29.9)
    assert InRouteTest(xy, s).deviated(0.0, 30.0)


def test_in_route_more_than_30_percent_driven_beyond_15_m():
    xy, s, _ = _straight()                        # 1000 m route
    test = InRouteTest(xy, s)
    assert not test.deviated(0.0, 20.0)
    for x in range(1, 301):                       # 300 m beside the route, 20 m away: 30 %, allowed
        assert not test.deviated(float(x), 20.0)
    assert test.out_route_m == 300.0
    assert test.deviated(301.0, 20.0)             # 30.1 %
    back = InRouteTest(xy, s)
    for x in range(1, 400):                       # 14 m away is the safe route: never counted
        assert not back.deviated(float(x), 14.0)
    assert back.out_route_m == 0.0


def test_outside_route_lanes_counts_route_metres_passed_outside():
    xy, _, hd = _straight()
    test = OutsideRouteLanesTest(xy, hd)
    for x in np.arange(0.5, 10.01, 0.5):          # 10 m outside, then 10 m inside
        test.update(float(x), 4.0, outside=True)
    for x in np.arange(10.5, 20.01, 0.5):
        test.update(float(x), 0.0, outside=False)
    # a point counts once the ego is past it: 9 m passed outside (points 1..9), 10 inside (10..19)
    assert test.wrong_m == pytest.approx(9.0) and test.total_m == pytest.approx(19.0)
    r = rec(completion=test.total_m / 1000.0, off_route_m=test.wrong_m)
    assert score_route(r)["IS"] == pytest.approx(1 - 9.0 / 19.0)    # statistics_manager: x (1 - %/100)


def test_a_route_stopped_for_good_ends_at_what_the_ego_hit_there():
    def ending(status, *events):
        return route_ending(rec(0.3, events=events, status=status))

    pole = Event("Stat", 10.0, 5.0, 5.0, None, label="pole")
    assert ending("Completed") == "completed"
    assert ending("Failed - Dev", pole, Event("Dev", 20.0, 50.0, 5.0)) == "deviated"
    assert ending("Failed - Block", pole, Event("Block", 190.0, 5.5, 7.0)) == "at_static"
    hit_car = Event("Veh", 50.0, 40.0, 5.0, 7)
    assert ending("Failed - TO", pole, hit_car, Event("TO", 240.0, 41.0, 6.0)) == "at_vehicle"
    hit_ped = Event("Ped", 60.0, 40.5, 5.0, 8)                 # two contacts beside the end: the last
    assert ending("Failed - TO", hit_car, hit_ped, Event("TO", 240.0, 41.0, 6.0)) == "at_pedestrian"
    assert ending("Failed - TO") == "no_contact"               # a record without the TO event
    assert ending("Failed - TO", pole, Event("TO", 240.0, 5.0 + PINNED_M + 0.1, 5.0)) == "no_contact"
    assert ending("Failed - Agent error: ValueError: boom") == "error"
    assert set(ENDING_NAMES) == set(ENDINGS)
