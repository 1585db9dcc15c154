"""Does a model read the lights? Its plans on the validation frames, next to the expert's, split
by the state of the next signalised stop line ahead (`ablate evaluate --run R --offline`).

Only the camera shows a light's state, so this is the camera's exclusive information at work
(docs/benchmark.md). The frames carry no light label: each validation route is driven again by
the expert with its collection seed, without rendering (the sensors draw from their own random
stream, so the traffic and the lights are those the frames were recorded in), and each step is
tagged with the distance to the route's next signalised stop line and that light's state.
"""

from __future__ import annotations

import numpy as np

from ablate.sim.scene import GREEN, RED, YELLOW
from ablate.sim.suites import collection_seed

GO_SPEED = 1.0                          # m/s: a plan (or label) faster than this moves on
STOPPED_SPEED = 0.5                     # m/s: an ego slower than this stands at the light
BANDS = ((0.0, 8.0), (8.0, 20.0))       # metres to the stop line
STATE_NAMES = {GREEN: "green", YELLOW: "yellow", RED: "red"}


#: How far ahead a light labels a frame (`data.light_labels`): where the expert starts to care.
LIGHT_LABEL_M = 30.0


def light_label(env) -> int:
    """A frame's light label: the state of the next signalised stop line within LIGHT_LABEL_M,
    -1 for none."""
    tag = next_light(env, LIGHT_LABEL_M)
    return -1 if tag is None else tag[1]


def red_ahead(light):
    """The light loss's target from labels (numpy or torch): a red or yellow stop line ahead."""
    return light >= YELLOW


def next_light(env, max_m: float = np.inf):
    """(metres to the route's next signalised stop line ahead of the ego, its light's state) or
    None when there is none within `max_m`; a line passed by less than 1 m still counts."""
    ahead = [(s - env.progress, j, arm) for s, j, arm in env.route.stops if -1.0 < s - env.progress < max_m]
    if not ahead:
        return None
    d, j, arm = min(ahead)
    return float(d), int(env.world.junctions[j].state(arm, env.t))


def next_light_tags(cfg, route, sensors: bool = False) -> dict:
    """{control step: (metres to the next signalised stop line, its state)} of the expert's
    drive of training route `route` as collected; steps with no such line ahead are absent.
    `sensors` renders as collection did, to show that it changes nothing (tests)."""
    from ablate.sim.env import DrivingEnv
    from ablate.sim.expert import Expert
    seed = collection_seed(route.index)
    env = DrivingEnv(route, cfg, sensors=sensors, seed=seed)
    tags, step = {}, 0
    try:
        env.reset(seed=seed)
        expert = Expert(env)
        while True:
            tag = next_light(env)
            if tag is not None:
                tags[step] = tag
            _, _, terminated, truncated, _ = env.step(np.array(expert.act(), np.float32))
            step += 1
            if terminated or truncated:
                return tags
    finally:
        env.close()


def outputs(model, ds, batch: int = 256) -> dict:
    """One pass over `ds`: [N] arrays of the speed the model plans (`plan`), the speed the
    expert's label plans (`label_plan`) and, for a model with a light head, its red-ahead
    probability (`head`, else None)."""
    import torch

    from ablate.agent import planned_speed
    plan, label, head = [], [], []
    model.eval()
    with torch.inference_mode():
        for b in ds.batches(batch):
            out = model.outputs(b)
            plan += [planned_speed(w) for w in out["waypoints"].float().numpy()]
            label += [planned_speed(w) for w in b["waypoints"].numpy()]
            if "light" in out:
                head.append(torch.sigmoid(out["light"]).numpy())
    return {"plan": np.array(plan), "label_plan": np.array(label),
            "head": np.concatenate(head) if head else None}


def light_rows(outs: dict, ds, cfg, routes) -> list[dict]:
    """Per (distance band, state, ego stopped or moving): frames, and how often the expert's
    label and the model's plan (`outputs`) move on (planned speed > GO_SPEED)."""
    sim_hz = float(cfg.world.sim_hz)
    tags = {r.index: next_light_tags(cfg, r) for r in routes}
    none = (np.inf, -1)
    tagged = [tags[int(r)].get(int(round(float(t) * sim_hz)), none)
              for r, t in zip(ds.column("route"), ds.column("t"))]
    dist, state = np.array([d for d, _ in tagged]), np.array([st for _, st in tagged])
    moving = ds.column("speed") >= STOPPED_SPEED
    rows = []
    for lo, hi in BANDS:
        for st in (RED, YELLOW, GREEN):
            for mv in (False, True):
                m = (dist >= lo) & (dist < hi) & (state == st) & (moving == mv)
                if m.any():
                    rows.append({"band": f"[{lo:g}, {hi:g}) m", "light": STATE_NAMES[st],
                                 "ego": "moving" if mv else "stopped", "frames": int(m.sum()),
                                 "expert_go": float(np.mean(outs["label_plan"][m] > GO_SPEED)),
                                 "model_go": float(np.mean(outs["plan"][m] > GO_SPEED))})
    return rows


def head_rows(outs: dict, ds) -> list[dict]:
    """The light head's red-ahead predictions (`outputs` of a model with `light_head`) against
    the labels of `ds`: per ego stopped / moving / all, frames, share of positives, accuracy at
    0.5 and the area under the ROC curve (the Mann-Whitney statistic)."""
    from scipy.stats import mannwhitneyu
    p, y, v = outs["head"], red_ahead(ds.column("light")), ds.column("speed")
    rows = []
    groups = (("stopped", v < STOPPED_SPEED), ("moving", v >= STOPPED_SPEED), ("all", np.ones(len(v), bool)))
    for name, m in groups:
        if not m.any():
            continue
        pos, neg = p[m & y], p[m & ~y]
        auc = mannwhitneyu(pos, neg).statistic / (len(pos) * len(neg)) if len(pos) and len(neg) else np.nan
        rows.append({"ego": name, "frames": int(m.sum()), "positives": float(y[m].mean()),
                     "accuracy": float(((p[m] > 0.5) == y[m]).mean()), "auc": float(auc)})
    return rows


def format_head_rows(rows: list[dict]) -> str:
    lines = [f"{'ego':<9}{'frames':>7}{'red ahead':>11}{'accuracy':>10}{'AUC':>7}"]
    for r in rows:
        lines.append(f"{r['ego']:<9}{r['frames']:>7}{r['positives']:>11.2f}{r['accuracy']:>10.2f}{r['auc']:>7.3f}")
    return "\n".join(lines)


def format_rows(rows: list[dict]) -> str:
    lines = [f"{'next light':<14}{'state':<8}{'ego':<9}{'frames':>7}{'expert go':>11}{'model go':>10}"]
    for r in rows:
        lines.append(f"{r['band']:<14}{r['light']:<8}{r['ego']:<9}{r['frames']:>7}"
                     f"{r['expert_go']:>11.2f}{r['model_go']:>10.2f}")
    return "\n".join(lines)
