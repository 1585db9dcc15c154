"""`ablate.lights`: the next light's state and distance for every step of a training route, as
the frames were recorded (the expert's drive replayed with the collection seed)."""

import numpy as np

from ablate import config as C
from ablate import lights
from ablate.sim.scene import GREEN, RED, YELLOW
from ablate.sim.suites import get_suite

CFG = C.preset("tiny")


def _route_with_lights():
    return next(r for r in get_suite("train", CFG.world) if lights.next_light_tags(CFG, r))


def test_tags_follow_the_route_and_do_not_depend_on_rendering():
    route = _route_with_lights()
    tags = lights.next_light_tags(CFG, route)
    assert tags == lights.next_light_tags(CFG, route, sensors=True)    # the sensors' own stream
    steps = sorted(tags)
    dist = np.array([tags[k][0] for k in steps])
    assert {tags[k][1] for k in steps} <= {GREEN, YELLOW, RED}
    assert (dist > -1.0).all() and dist.max() <= route.length_m
    # approaching one stop line the distance only shrinks (or stays, while stopped)
    jumps = np.flatnonzero(np.diff(dist) > 1.0)        # passing a line: the next one is farther
    first = dist[: jumps[0] + 1] if len(jumps) else dist
    assert np.all(np.diff(first) <= 1e-9)


def test_format_rows_prints_one_line_per_cell():
    rows = [{"band": "[0, 8) m", "light": "red", "ego": "moving", "frames": 3, "expert_go": 0.0,
             "model_go": 1 / 3}]
    out = lights.format_rows(rows).splitlines()
    assert len(out) == 2 and out[1].split() == ["[0,", "8)", "m", "red", "moving", "3", "0.00", "0.33"]


def test_head_rows_score_a_perfect_and_an_inverted_head(tmp_path):
    import torch
    from ablate import dataset

    ds = dataset.ShardDataset(dataset.synthetic_dataset(CFG, tmp_path / "ds", frames=40, light=True,
                                                        standstill=0.4))

    class Oracle:
        def __init__(self, sign):
            self.sign = sign

        def eval(self):
            return self

        def outputs(self, b):
            logit = self.sign * ((b["light"] >= YELLOW).float() * 2 - 1) * 5.0
            return {"waypoints": b["waypoints"], "light": logit}

    for sign, want in ((1.0, 1.0), (-1.0, 0.0)):
        rows = {r["ego"]: r for r in lights.head_rows(lights.outputs(Oracle(sign), ds, batch=16), ds)}
        assert rows["all"]["frames"] == len(ds) == rows["stopped"]["frames"] + rows["moving"]["frames"]
        assert rows["all"]["auc"] == want and rows["all"]["accuracy"] == want
    labels = np.array([int(ds.raw(i)["light"]) >= YELLOW for i in range(len(ds))])
    assert rows["all"]["positives"] == labels.mean()
    assert torch.is_tensor(ds[[0]]["light"])
