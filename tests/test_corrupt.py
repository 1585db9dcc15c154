"""Closed-loop corruption: specs parse with clear errors, each corruption changes the observation
as specified, draws are seeded, and the clean path is the agent itself (bit-identical)."""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from ablate import config as C
from ablate.corrupt import (CORRUPTIONS, CorruptedAgent, CorruptionError, Corruptor, box_blur, parse_spec,
                            parse_specs)
from ablate.sim.sensors import BEV_CLIP
from fusions.calibration import Calibration

CFG = C.preset("tiny")
CAL = Calibration.from_sensor_config(CFG.sensors)


def env(index=0, seed=0):
    """What a Corruptor reads from an env: the route, its seed and the calibration."""
    return SimpleNamespace(spec_route=SimpleNamespace(suite="longest6", index=index), init_seed=seed,
                           calibration=CAL)


def observation(seed=0):
    rng = np.random.default_rng(seed)
    (h, w), (hb, wb) = CAL.image_hw, CAL.bev_hw
    counts = rng.integers(0, BEV_CLIP + 1, (2, hb, wb))
    return {"camera": rng.integers(0, 256, (3, h, w), dtype=np.uint8),
            "lidar": (counts / BEV_CLIP).astype(np.float32),
            "target_point": np.array([10.0, 1.0], np.float32), "speed": np.array(3.0, np.float32)}


def run(specs, frames, seed=0, route=0):
    c = Corruptor(specs, seed)
    c.start(env(route))
    return [c(o) for o in frames]


# --------------------------------------------------------------------------- specs
def test_specs_parse_with_defaults_and_a_canonical_spelling():
    assert parse_spec("camera_drop:p=0.5").spec == "camera_drop:p=0.5:mode=zero"
    assert parse_spec("camera_drop:p=0.5:mode=stall")["mode"] == "stall"
    assert parse_spec("extrinsic:yaw_deg=3").spec == "extrinsic:yaw_deg=3:dx=0:dy=0"
    assert parse_spec("alternate")["mode"] == "stall"
    assert parse_specs([]) == [] and parse_specs(None) == []


@pytest.mark.parametrize("spec, words", [
    ("fog", "unknown corruption 'fog'"), ("camera_drop", "missing p"),
    ("camera_drop:p=1.5", "p must be in"), ("camera_drop:p=x", "must be a number"),
    ("camera_drop:q=1", "key in (p, mode)"), ("camera_drop:p=0.5:mode=late", "mode must be one of"),
    ("camera_blur:k=4", "odd integer"), ("lidar_range:m=-1", "m must be >= 0")])
def test_bad_specs_are_errors_naming_what_is_wrong(spec, words):
    with pytest.raises(CorruptionError, match=re.escape(words)):
        parse_spec(spec)


def test_an_unknown_kind_lists_every_kind_and_its_parameters():
    with pytest.raises(CorruptionError) as e:
        parse_spec("fog")
    for kind, params in CORRUPTIONS.items():
        assert kind in str(e.value)
        assert all(f"{p}=" in str(e.value) for p in params)
    assert isinstance(e.value, C.ConfigError)        # the CLI prints it as a message


# --------------------------------------------------------------------------- each corruption
def test_camera_drop_zero_and_stall():
    a, b = observation(0), observation(1)
    dead = run(["camera_drop:p=1"], [a])[0]
    assert not dead["camera"].any() and dead["lidar"] is a["lidar"]
    first, second = run(["camera_drop:p=1:mode=stall"], [a, b])
    assert np.array_equal(first["camera"], a["camera"])          # nothing to repeat yet
    assert np.array_equal(second["camera"], a["camera"])         # the last frame, repeated
    assert np.array_equal(second["lidar"], b["lidar"])
    assert run(["camera_drop:p=0"], [a])[0]["camera"] is a["camera"]


def test_camera_drop_rate_follows_p():
    frames = [observation(i % 3) for i in range(400)]
    dropped = sum(not o["camera"].any() for o in run(["camera_drop:p=0.3"], frames))
    assert 80 < dropped < 160


def test_lidar_drop_leaves_the_camera():
    a = observation(0)
    out = run(["lidar_drop:p=1"], [a])[0]
    assert not out["lidar"].any() and out["camera"] is a["camera"]


def test_alternate_keeps_one_sensor_fresh_per_step():
    f = [observation(i) for i in range(3)]
    o = run(["alternate"], f)
    assert np.array_equal(o[0]["camera"], f[0]["camera"]) and np.array_equal(o[0]["lidar"], f[0]["lidar"])
    assert np.array_equal(o[1]["camera"], f[0]["camera"]) and np.array_equal(o[1]["lidar"], f[1]["lidar"])
    assert np.array_equal(o[2]["camera"], f[2]["camera"]) and np.array_equal(o[2]["lidar"], f[1]["lidar"])
    z = run(["alternate:mode=zero"], f)
    assert not z[0]["lidar"].any() and not z[1]["camera"].any()


def test_camera_noise_blur_exposure():
    a = observation(0)
    noisy = run(["camera_noise:sigma=10"], [a])[0]["camera"].astype(float)
    assert 4 < np.abs(noisy - a["camera"]).mean() < 12
    flat = dict(a, camera=np.full_like(a["camera"], 100))
    assert np.array_equal(run(["camera_blur:k=5"], [flat])[0]["camera"], flat["camera"])
    blurred = run(["camera_blur:k=5"], [a])[0]["camera"].astype(float)
    assert blurred.std() < 0.5 * a["camera"].std()
    assert np.allclose(blurred[:, 5, 5], a["camera"][:, 3:8, 3:8].astype(float).mean((1, 2)), atol=0.5)
    assert box_blur(a["camera"], 1) is a["camera"]
    dark = run(["camera_exposure:gain=0.5"], [a])[0]["camera"].astype(float)
    assert np.abs(dark - np.rint(a["camera"] * 0.5)).max() <= 0.5
    bright = run(["camera_exposure:gain=3"], [a])[0]["camera"]
    assert bright.max() == 255


def test_lidar_point_drop_thins_counts_binomially():
    a = observation(0)
    counts = np.rint(a["lidar"] * BEV_CLIP)
    kept = np.rint(run(["lidar_point_drop:p=0.5"], [a])[0]["lidar"] * BEV_CLIP)
    assert (kept <= counts).all() and abs(kept.sum() / counts.sum() - 0.5) < 0.05
    assert not run(["lidar_point_drop:p=1"], [a])[0]["lidar"].any()
    assert np.array_equal(run(["lidar_point_drop:p=0"], [a])[0]["lidar"], a["lidar"])


def test_lidar_range_empties_cells_beyond_the_range():
    a = observation(0)
    out = run(["lidar_range:m=12"], [a])[0]["lidar"]
    dist = np.hypot(*np.moveaxis(CAL.bev_cell_centres(), -1, 0))
    assert not out[:, dist > 12].any()
    assert np.array_equal(out[:, dist <= 12], a["lidar"][:, dist <= 12])


def _one_return(x, y):
    bev = np.zeros((2, *CAL.bev_hw), np.float32)
    r, c = CAL.ego_to_bev(np.array([[x, y]]))[0]
    bev[1, r, c] = 1.0
    return dict(observation(0), lidar=bev)


def _where(bev):
    (r, c), = np.argwhere(bev[1] > 0)
    return tuple(CAL.bev_cell_centres()[r, c])


def test_extrinsic_error_moves_the_bev_and_not_the_camera():
    a = _one_return(20.0, 0.0)
    assert np.array_equal(run(["extrinsic:yaw_deg=0"], [a])[0]["lidar"], a["lidar"])
    out = run(["extrinsic:yaw_deg=10"], [a])[0]
    x, y = _where(out["lidar"])
    want = (20 * math.cos(math.radians(10)), 20 * math.sin(math.radians(10)))    # rotated left
    assert abs(x - want[0]) <= 1.5 and abs(y - want[1]) <= 1.5
    assert out["camera"] is a["camera"]
    x, y = _where(run(["extrinsic:dx=3:dy=-3"], [a])[0]["lidar"])
    assert abs(x - 23) <= 1.5 and abs(y + 3) <= 1.5


def test_corruptions_apply_in_order():
    a = observation(0)
    out = run(["camera_exposure:gain=2", "camera_drop:p=1"], [a])[0]
    assert not out["camera"].any()


# --------------------------------------------------------------------------- seeding
def test_the_same_seed_gives_the_same_sequence_and_another_seed_another():
    frames = [observation(i % 2) for i in range(40)]
    specs = ["camera_drop:p=0.5", "camera_noise:sigma=5"]
    one, two = run(specs, frames, seed=3), run(specs, frames, seed=3)
    assert all(np.array_equal(x["camera"], y["camera"]) for x, y in zip(one, two, strict=True))
    other = run(specs, frames, seed=4)
    assert not all(np.array_equal(x["camera"], y["camera"]) for x, y in zip(one, other, strict=True))
    route1 = run(specs, frames, seed=3, route=1)
    assert not all(np.array_equal(x["camera"], y["camera"]) for x, y in zip(one, route1, strict=True))


# --------------------------------------------------------------------------- the agent wrapper
class Recorder:
    """An agent that records what it sees; due every other step, like model_every = 2."""

    def __init__(self):
        self.seen, self.steps = [], 0

    def reset(self, env=None):
        self.seen, self.steps = [], 0

    def due(self):
        return self.steps % 2 == 0

    def act(self, obs, waypoints=None):
        self.seen.append(obs)
        self.steps += 1
        return np.zeros(2, np.float32)


def test_no_corruption_is_the_agent_itself():
    agent = Recorder()
    assert CorruptedAgent(agent, [], 0) is agent
    assert CorruptedAgent(agent, None, 0) is agent


def test_the_wrapper_corrupts_network_steps_only_and_once_per_observation():
    inner = Recorder()
    agent = CorruptedAgent(inner, ["camera_drop:p=1"], seed=0)
    agent.reset(env())
    frames = [observation(i) for i in range(4)]
    first = agent.observe(frames[0])
    assert agent.observe(frames[0]) is first                  # asked twice: one draw
    for o in frames:
        agent.act(o)
    assert [not s["camera"].any() for s in inner.seen] == [True, False, True, False]
    assert inner.seen[1] is frames[1]                          # untouched between network runs
    assert agent.due is not None and agent.steps == 4          # the rest is the wrapped agent's
    assert agent.specs == ["camera_drop:p=1:mode=zero"]


def test_a_model_agent_with_a_no_op_corruption_drives_bit_identically():
    import torch
    from ablate.agent import ModelAgent
    from fusions.model import build_model
    torch.manual_seed(0)
    model = build_model(CFG.model, CAL, "transfuser")
    clean, wrapped = ModelAgent(model, CFG), CorruptedAgent(ModelAgent(model, CFG), ["camera_drop:p=0"], 0)
    clean.reset()
    wrapped.reset(env())
    for i in range(4):
        o = observation(i)
        assert np.array_equal(clean.act(o), wrapped.act(o))
        assert np.array_equal(clean.wp, wrapped.wp)


def test_run_route_drives_the_corrupted_agent():
    """make_agent wrapping the agent (the wiring of eval.corrupt) makes run_route feed it
    corrupted frames, with the env's calibration for the geometric corruptions."""
    from ablate import evaluate
    from ablate.sim.suites import get_suite
    inner = Recorder()
    agent = CorruptedAgent(inner, ["camera_drop:p=1", "lidar_range:m=10"], seed=0)
    route = get_suite("longest6", CFG.world)[0]
    evaluate.run_route(CFG, route, agent, needs_sensors=True, max_steps=4)
    assert len(inner.seen) == 4
    assert not any(s["camera"].any() for s in inner.seen[::2])
    dist = np.hypot(*np.moveaxis(CAL.bev_cell_centres(), -1, 0))
    assert not any(s["lidar"][:, dist > 10].any() for s in inner.seen[::2])



# --------------------------------------------------------------------------- tables and plots
def _study(root):
    """late / transfuser at 2 seeds, each with a clean evaluation and corrupted ones in eval/."""
    from _runs import write_evaluation, write_run
    for fusion, q in (("late", 0.6), ("transfuser", 0.8)):
        for seed in (0, 1):
            run = write_run(root, fusion, seed, q)
            write_evaluation(run, "camdrop", {"eval.corrupt": ["camera_drop:p=0.5"]}, quality=q - 0.4)
            write_evaluation(run, "yaw", {"eval.corrupt": ["extrinsic:yaw_deg=3"]}, quality=q - 0.1)
    return root


def test_corrupted_evaluations_are_named_apart_and_never_mixed_with_the_clean_one(tmp_path):
    from ablate import results as R
    from ablate import summary as S
    root = _study(tmp_path)
    clean = R.load_runs([root])                                 # the standard rows: no eval/ inside
    assert set(clean.runs["method"]) == {"late", "transfuser"}
    res, columns = S.robustness_results([root])
    assert columns == ["clean", "camera_drop:p=0.5:mode=zero", "extrinsic:yaw_deg=3:dx=0:dy=0"]
    assert set(res.runs["method"]) == {f"{m}{c}" for m in ("late", "transfuser")
                                       for c in ("", " [camera_drop:p=0.5:mode=zero]",
                                                 " [extrinsic:yaw_deg=3:dx=0:dy=0]")}
    for mid in ("late", "transfuser"):                          # the clean column is the run's own
        a = clean.runs[clean.runs["method"] == mid].sort_values("seed")["DS"].to_numpy()
        b = res.runs[res.runs["method"] == mid].sort_values("seed")["DS"].to_numpy()
        assert np.array_equal(a, b)
    frame = S.robustness_frame(res, columns, "longest6", n_resamples=200)
    assert list(frame.index) == ["late", "transfuser"]
    assert (frame[columns[1]] < frame["clean"]).all()          # much worse quality written for it
    assert (frame[[f"{c}_n" for c in columns]] == 2).all().all()
    assert (frame[[f"{c}_lo" for c in columns]].to_numpy() <= frame[columns].to_numpy() + 1e-9).all()


def test_robustness_table_and_its_refusals(tmp_path):
    from _runs import write_evaluation, write_run
    from ablate import tables as T
    root = _study(tmp_path)
    md = T.robustness_table([root], "longest6", n_resamples=200)
    head = next(line for line in md.splitlines() if line.startswith("| Method"))
    assert head == "| Method | clean | camera_drop:p=0.5:mode=zero | extrinsic:yaw_deg=3:dx=0:dy=0 |"
    late = next(line for line in md.splitlines() if line.startswith("| Late Fusion"))
    assert late.count("[") == 3 and late.count("(-") == 2
    assert "\\begin{tabular}{c|ccc}" in T.robustness_table([root], "longest6", fmt="latex", n_resamples=200)
    other = write_run(tmp_path / "other", "late", 5, 0.6)
    write_evaluation(other, "both", {"eval.corrupt": ["lidar_drop:p=0.5"], "eval.route_seed": 7})
    warnings = []
    text = T.robustness_table([root, tmp_path / "other"], "longest6", n_resamples=200, warnings=warnings)
    assert "lidar_drop" not in text and "more than its corruption" in warnings[0]
    with pytest.raises(ValueError, match="no corrupted evaluations"):
        T.robustness_table([tmp_path / "other" / other.name], "longest6")


def test_table_and_plot_commands_draw_the_robustness(tmp_path, capsys):
    import argparse
    from ablate import plots, tables
    root = _study(tmp_path)

    def parse(module, argv):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        args = p.parse_args(argv)
        args._argv = argv
        return args
    out = tmp_path / "robustness.md"
    assert tables.main(parse(tables, [str(root), "--robustness", "--format", "markdown", "--n-resamples",
                                      "200", "-o", str(out)])) == 0
    assert "camera_drop:p=0.5:mode=zero" in out.read_text()
    assert plots.main(parse(plots, [str(root), "--kind", "robustness", "--n-resamples", "100",
                                    "--out-dir", str(tmp_path / "plots")])) == 0
    assert (tmp_path / "plots" / "robustness_longest6.png").is_file()
    clean_only = tmp_path / "clean"
    from _runs import write_run
    write_run(clean_only, "late", 0, 0.6)
    assert plots.main(parse(plots, [str(clean_only), "--kind", "all", "--n-resamples", "100",
                                    "--out-dir", str(tmp_path / "p2")])) == 0
    assert "skipping the robustness plot" in capsys.readouterr().err
