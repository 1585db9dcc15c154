"""Batched closed-loop evaluation (ablate.batched): one batched forward per control step for the
routes due one, each route with its own env, sensors, controller and network phase; the same
records as one route at a time when the network is exact per sample; errors recorded per route;
and the `bench eval` smoke test."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from ablate import batched
from ablate import config as C
from ablate import evaluate as ev
from ablate.agent import ModelAgent, predict_batch
from ablate.perf.eval import initial_checkpoint
from ablate.sim.suites import get_suite
from fusions.registry import list_fusions

CFG = C.preset("tiny", {"world": {"longest6_routes": 3, "route_length_m": 40.0}})


class FollowTarget(torch.nn.Module):
    """Waypoints towards the target point at 5 m/s: row-wise arithmetic only, so a batched call
    gives every row exactly its batch-1 value and any difference in the records comes from the
    driver. Notes the batch size of every call."""

    def __init__(self, n_waypoints: int = 4, fail_batched: bool = False):
        super().__init__()
        self.steps = torch.arange(1, n_waypoints + 1, dtype=torch.float32)      # [T]
        self.fail_batched, self.sizes = fail_batched, []

    def forward(self, batch):
        tp = batch["target_point"].float()                                     # [B,2]
        if self.fail_batched and len(tp) > 1:
            raise RuntimeError("batched call refused")
        self.sizes.append(len(tp))
        unit = tp / tp.norm(dim=1, keepdim=True).clamp_min(1e-3)               # [B,2]
        return unit[:, None, :] * (2.5 * self.steps)[None, :, None]            # [B,T,2]

    def outputs(self, batch):                                                  # what the agent reads
        return {"waypoints": self(batch)}


class FailsOnRoute(ModelAgent):
    """An agent whose control step raises on one route after a few steps."""

    bad_route = None

    def reset(self, env=None):
        super().reset(env)
        self.route_index = None if env is None else env.spec_route.index

    def _control(self, obs, speed, wp):
        if self.route_index == self.bad_route and self.steps > 5:
            raise RuntimeError("controller exploded")
        return super()._control(obs, speed, wp)


def straight_checkpoint(cfg, directory):
    """A checkpoint of the config's real model whose head always says "straight on at 5 m/s"
    (output layer zero, bias 2.5 m per 0.5 s): the whole network runs, and a route ends within
    seconds (completed or off the route) instead of at its time budget."""
    from ablate.checkpoint import CKPT_FORMAT, save_checkpoint
    from ablate.checkpoint import build_model as build
    torch.manual_seed(cfg.seed)
    model = build(cfg)
    with torch.no_grad():
        model.head.out.weight.zero_()
        model.head.out.bias.copy_(torch.tensor([2.5, 0.0]))
    path = directory / "checkpoint.pt"
    save_checkpoint(path, {"format": CKPT_FORMAT, "config": C.to_dict(cfg), "model": model.state_dict()},
                    {"complete": True})
    return path


def _cfg(model_every: int = 2):
    return dataclasses.replace(CFG, agent=dataclasses.replace(CFG.agent, model_every=model_every))


def _jobs(lengths=(20.0, 40.0, 28.0)):
    """Routes of different lengths (the suite's routes, replanned at these lengths)."""
    routes = get_suite("longest6", CFG.world)
    return [(dataclasses.replace(routes[i % len(routes)], index=i, length_m=length), 0)
            for i, length in enumerate(lengths)]


def _one_route_at_a_time(cfg, jobs, agent):
    return [ev.run_route(cfg, route, agent, True, repeat=k) for route, k in jobs]


def _lines(records, drop=()):
    out = []
    for r in sorted(records, key=lambda r: (r.route_id, r.repeat)):
        d = {k: v for k, v in r.to_dict().items() if k not in drop}
        out.append(json.dumps(d, sort_keys=True))
    return out


def _observations(cfg, n, seed=0):
    rng = np.random.default_rng(seed)
    (h, w), (hb, wb) = cfg.sensors.camera_hw, cfg.sensors.bev_hw
    return [{"camera": rng.integers(0, 256, (3, h, w), dtype=np.uint8),
             "lidar": (rng.integers(0, 6, (2, hb, wb)) / 5).astype(np.float32),
             "target_point": rng.normal(0, 10, 2).astype(np.float32),
             "speed": np.float32(rng.uniform(0, 10))} for _ in range(n)]


@pytest.mark.parametrize("fusion", list_fusions())
def test_batched_forward_matches_batch_one(fusion, one_torch_thread):
    from ablate.checkpoint import build_model
    cfg = C.preset("tiny", {"fusion": fusion})
    torch.manual_seed(0)
    agent = ModelAgent(build_model(cfg), cfg)
    obs = _observations(cfg, 5)
    together = np.stack([p["waypoints"] for p in predict_batch(agent.model, obs)])   # [5,T,2]
    alone = np.stack([agent.predict(o)["waypoints"] for o in obs])                  # [5,T,2]
    assert together.shape == alone.shape == (5, cfg.model.n_waypoints, 2)
    assert np.abs(together - alone).max() < 1e-4


def test_one_slot_gives_the_one_route_records_and_batch_one_is_todays_path():
    cfg, jobs, model = _cfg(), _jobs(), FollowTarget()
    today = _one_route_at_a_time(cfg, jobs, ModelAgent(model, cfg))
    got = []
    batched.drive_batched(cfg, [ModelAgent(model, cfg)], jobs, got.append)
    assert _lines(got) == _lines(today)
    assert all(r.status == "Completed" for r in today), [r.status for r in today]


@pytest.mark.parametrize("model_every", [1, 3])
def test_lockstep_routes_of_different_lengths_keep_their_own_network_phase(model_every):
    cfg, jobs = _cfg(model_every), _jobs()
    today = _one_route_at_a_time(cfg, jobs, ModelAgent(FollowTarget(), cfg))
    model, got = FollowTarget(), []
    sizes = batched.drive_batched(cfg, [ModelAgent(model, cfg) for _ in range(2)], jobs, got.append)
    assert _lines(got) == _lines(today)
    # every route ran its network on its own steps 0, n, 2n, ... (a refilled slot starts at 0)
    steps = [round(r.duration_s * cfg.world.sim_hz) for r in today]
    assert sum(sizes) == sum(-(-s // model_every) for s in steps)
    assert max(sizes) == 2
    if model_every > 1:
        assert 1 in sizes, "routes at different phases are never all due at once"


def test_an_erroring_route_is_recorded_and_the_batch_continues(capsys):
    cfg, jobs = _cfg(), _jobs()
    FailsOnRoute.bad_route = 1
    model = FollowTarget()
    today = _one_route_at_a_time(cfg, jobs, FailsOnRoute(model, cfg))
    got = []
    batched.drive_batched(cfg, [FailsOnRoute(model, cfg) for _ in range(3)], jobs, got.append)
    by_id = {r.route_id: r for r in got}
    assert by_id[1].status == "Failed - Agent error: RuntimeError: controller exploded"
    assert by_id[1].completion == 0.0
    assert _lines(got, drop=("duration_s",)) == _lines(today, drop=("duration_s",))   # wall time of an error
    assert all(by_id[i].status == "Completed" for i in (0, 2))
    assert "controller exploded" in capsys.readouterr().err


def test_a_route_that_cannot_start_and_a_refused_batched_call():
    cfg, jobs = _cfg(), _jobs()
    jobs[2] = (dataclasses.replace(jobs[2][0], map_name="Nowhere"), 0)
    today = _one_route_at_a_time(cfg, jobs, ModelAgent(FollowTarget(), cfg))
    model, got = FollowTarget(fail_batched=True), []
    sizes = batched.drive_batched(cfg, [ModelAgent(model, cfg) for _ in range(3)], jobs, got.append)
    assert set(sizes) == {1} and set(model.sizes) == {1}     # batched calls fell back to one per route
    assert _lines(got, drop=("duration_s",)) == _lines(today, drop=("duration_s",))
    assert [r.status.startswith("Failed - Agent error") for r in sorted(got, key=lambda r: r.route_id)] \
        == [False, False, True]


def test_evaluate_batched_and_batch_one_write_the_same_routes_file(tmp_path, monkeypatch):
    cfg = _cfg()
    ckpt = initial_checkpoint(cfg, tmp_path)
    monkeypatch.setattr(ev, "model_from_checkpoint", lambda path: (FollowTarget(), cfg))
    routes = [r for r, _ in _jobs()]
    files = {}
    for batch in (1, 3):
        out = tmp_path / f"batch{batch}"
        ev.evaluate(cfg, ckpt, "longest6", out, workers=1, progress=False, routes=routes, batch=batch)
        files[batch] = (out / "routes" / "longest6.jsonl").read_text()
    agent, _ = ev.make_agent(ckpt, cfg)
    records = _one_route_at_a_time(cfg, [(r, 0) for r in routes], agent)
    today = "".join(line + "\n" for line in _lines(records))
    assert files[1] == files[3] == today
    assert ev.batch_slots(ckpt, 8, 36) == 8 and ev.batch_slots(ckpt, 8, 3) == 3
    assert ev.batch_slots("expert", 8, 36) == 1


def test_workers_each_run_a_lockstep_batch(tmp_path):
    cfg = _cfg()
    ckpt = straight_checkpoint(cfg, tmp_path)
    routes = [r for r, _ in _jobs((20.0, 20.0, 20.0))]
    m = ev.evaluate(cfg, ckpt, "longest6", tmp_path / "out", workers=2, progress=False, batch=2,
                    routes=routes)
    lines = (tmp_path / "out" / "routes" / "longest6.jsonl").read_text().splitlines()
    assert [json.loads(x)["route_id"] for x in lines] == [0, 1, 2]
    assert m["n_routes"] == 3 and m["n_errors"] == 0


def test_bench_eval_json_smoke(tmp_path):
    ckpt = straight_checkpoint(_cfg(), tmp_path)
    r = subprocess.run([sys.executable, "-m", "ablate", "bench", "eval", "--json", "--checkpoint", str(ckpt),
                        "--routes", "2", "--rounds", "1", "--batch", "2", "--set", "world.route_length_m=20"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    for path in ("batch1", "batched"):
        assert out[path]["routes_per_min"] > 0 and out[path]["steps"] > 0
        shares = sum(out[path][f"{k}_share"] for k in ("env", "sensors", "model", "other"))
        assert abs(shares - 1.0) < 1e-6
        assert out[path]["model_ms_per_step"] > 0 and out[path]["sensors_ms_per_step"] > 0
    assert out["ratio"] > 0 and len(out["load_avg"]) == 3 and out["routes"] == 2
