"""BEV occupancy labels (`data.bev_labels`) and the auxiliary loss they feed (`model.aux_bev`).

A label is one uint8 bitmask [1,Hb,Wb] on the LiDAR's BEV grid, so the yaw augmentation warps
it exactly as it warps the LiDAR. It is read from the simulator's own Scene, not from the
sensors: bit k is class k of `fusions.head.BEV_CLASSES` (drivable road, statics and poles,
vehicles and pedestrians), set where a cell centre lies on it. A box also sets the cell of its
centre, so a pole thinner than a cell is not lost. The loss max-pools the bits to the head's
grid and scores every cell of every class with binary cross-entropy, balanced between the
occupied and the free cells of each class.
"""

from __future__ import annotations

import functools

import numpy as np

from ablate.sim.actors import EgoVehicle
from ablate.sim.frames import ego_to_world
from ablate.sim.scene import (CROSSWALK, MARK_WHITE, MARK_YELLOW, PEDESTRIAN, POLE, ROAD, STATIC, STOP_LINE,
                              VEHICLE, not_ego)
from fusions.head import BEV_CLASSES

DRIVABLE = (ROAD, MARK_WHITE, MARK_YELLOW, STOP_LINE, CROSSWALK)
CLASS_OF_KIND = {STATIC: 1, POLE: 1, VEHICLE: 2, PEDESTRIAN: 2}     # box kind -> index in BEV_CLASSES


@functools.cache
def _cell_centres(calib) -> np.ndarray:
    return calib.bev_cell_centres().reshape(-1, 2)                            # [N,2] ego x, y


def _near_grid(boxes, calib) -> np.ndarray:
    """Indices of the boxes (not the ego) that may cover a cell of the grid."""
    (x0, x1), (y0, y1) = calib.bev_x_range, calib.bev_y_range
    r = np.hypot(boxes.size[:, 0], boxes.size[:, 1]) / 2
    x, y = boxes.xy[:, 0], boxes.xy[:, 1]
    near = (x + r >= x0) & (x - r <= x1) & (y + r >= y0) & (y - r <= y1)
    return np.flatnonzero(near & not_ego(boxes))


def occupancy_label(scene, calib) -> np.ndarray:
    """uint8 [1,Hb,Wb]: the bitmask of BEV_CLASSES of every cell of `calib`'s BEV grid."""
    hb, wb = calib.bev_hw
    centres = _cell_centres(calib)
    sem, _ = scene.map.lookup(ego_to_world(centres, scene.ego_xy, scene.ego_heading))
    bits = np.isin(sem, DRIVABLE).astype(np.uint8)                            # [N] road = bit 0
    boxes = scene.boxes
    for k in _near_grid(boxes, calib) if len(boxes) else ():
        cls = CLASS_OF_KIND.get(int(boxes.kind[k]))
        if cls is None:
            continue
        c, s = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        d = centres - boxes.xy[k]                                             # [N,2]
        inside = ((np.abs(d[:, 0] * c + d[:, 1] * s) <= boxes.size[k, 0] / 2)
                  & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= boxes.size[k, 1] / 2))
        bits[inside] |= np.uint8(1 << cls)
        r, col = calib.ego_to_bev(boxes.xy[k][None])[0]
        if 0 <= r < hb and 0 <= col < wb:
            bits[r * wb + col] |= np.uint8(1 << cls)
    return bits.reshape(1, hb, wb)


def occupancy_targets(label, hw):
    """uint8 [B,1,Hb,Wb] labels -> float [B,C,h,w]: a class is on in a cell of the (h, w) grid
    when any label cell it covers has it."""
    import torch
    bits = torch.stack([(label[:, 0] >> k) & 1 for k in range(len(BEV_CLASSES))], 1).float()
    return torch.nn.functional.adaptive_max_pool2d(bits, tuple(hw))


def occupancy_loss(logits, label):
    """Class-balanced binary cross-entropy of the BEV head's logits [B,C,h,w] against the labels
    [B,1,Hb,Wb]: per class, the mean over its occupied cells and the mean over its free cells
    count half each. Statics and agents cover about 1% of the cells, so a plain mean is lowest
    for a head that never predicts them (measured: validation IoU 0 for both)."""
    import torch
    target = occupancy_targets(label, logits.shape[-2:])                     # [B,C,h,w]
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits.float(), target, reduction="none")
    on = target.sum(dim=(0, 2, 3))                                            # [C]
    off = target[:, :1].numel() - on
    occupied = (bce * target).sum(dim=(0, 2, 3)) / on.clamp(min=1)
    free = (bce * (1 - target)).sum(dim=(0, 2, 3)) / off.clamp(min=1)
    return (0.5 * (occupied + free)).mean()


def occupancy_counts(logits, label) -> tuple[np.ndarray, np.ndarray]:
    """([C] intersection, [C] union) cell counts of the head's maps (logit > 0) and the labels,
    per class over the batch."""
    target = occupancy_targets(label, logits.shape[-2:]).bool()
    pred = logits > 0
    return (pred & target).sum(dim=(0, 2, 3)).numpy(), (pred | target).sum(dim=(0, 2, 3)).numpy()


def validation_iou(model, ds, batch: int = 256) -> np.ndarray:
    """[C] intersection over union per class of the BEV head on every frame of `ds` (nan for
    a class no frame or prediction has): does the fused vector hold the layout?"""
    import torch
    inter, union = np.zeros(len(BEV_CLASSES)), np.zeros(len(BEV_CLASSES))
    model.eval()
    with torch.inference_mode():
        for b in ds.batches(batch):
            n, u = occupancy_counts(model.outputs(b)["bev"], b["bev"])
            inter, union = inter + n, union + u
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, np.nan)


FRONT_M = EgoVehicle.LENGTH / 2                      # the ego's front bumper, ego x
PLAN_CLEARANCE_M = EgoVehicle.WIDTH / 2 + 0.375      # half the ego's width and half a 0.75 m cell


def plan_clearance(waypoints: np.ndarray, label: np.ndarray, calib, step: float = 0.25) -> np.ndarray:
    """[N] least distance (m) from the path ego -> waypoints [N,T,2] to a cell ahead of the front
    bumper holding a static or pole in the occupancy labels [N,1,Hb,Wb]; inf without one. A plan
    nearer than PLAN_CLEARANCE_M drives the ego into it."""
    bit = np.uint8(1 << BEV_CLASSES.index("static"))
    centres = calib.bev_cell_centres()                                        # [Hb,Wb,2]
    out = np.full(len(label), np.inf)
    for n in range(len(label)):
        cells = centres[(np.asarray(label[n, 0]) & bit) != 0]                 # [M,2]
        cells = cells[cells[:, 0] > FRONT_M]
        if len(cells):
            path = _densify(np.asarray(waypoints[n], np.float64), step)       # [K,2]
            out[n] = np.linalg.norm(path[:, None] - cells[None], axis=-1).min()
    return out


def _densify(waypoints: np.ndarray, step: float) -> np.ndarray:
    """[K,2] points about `step` m apart along the polyline from the ego through [T,2]."""
    pts = np.concatenate([np.zeros((1, 2)), waypoints])
    parts = [a + (b - a) * np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / step) + 1))[:, None]
             for a, b in zip(pts[:-1], pts[1:])]
    return np.concatenate(parts)
