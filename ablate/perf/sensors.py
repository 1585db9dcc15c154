"""`ablate bench sensors`: per-frame cost of the surrogate camera and LiDAR+BEV.

Renders a dense synthetic scene (24 vehicles, 8 pedestrians, cones, a traffic light; see
ablate/sim/sensor_scenes.py) under a rotation of weathers and daylights, at each preset, on
one thread, and reports the median per-frame time of the camera and of the LiDAR point cloud
plus its BEV histogram.  Target at the quick preset: each <= 5 ms per frame.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

from ablate.perf import load_average

TARGET_MS = 5.0
CONDITIONS = [("clear", "noon"), ("hard_rain", "dusk"), ("fog", "morning"), ("wet", "night"),
              ("cloudy", "sunset"), ("mid_rain", "dawn")]


def add_arguments(p):
    p.add_argument("--presets", default="quick,paper", help="comma-separated presets (default: quick,paper)")
    p.add_argument("--frames", type=int, default=60, help="timed frames per preset and sensor (default: 60)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def _median_ms(fn, frames: int) -> tuple[float, float]:
    """(median wall-clock ms, median CPU ms of this thread) per call.  The CPU time is the
    better figure on a shared machine: it does not count time the thread spent preempted."""
    import numpy as np
    for _ in range(3):
        fn(0)
    wall, cpu = [], []
    for i in range(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(i)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def measure(preset: str, frames: int = 60) -> dict:
    import numpy as np

    from ablate import config
    from ablate.sim.sensor_scenes import dense_scene
    from ablate.sim.sensors import SensorRig
    from fusions.calibration import Calibration

    cfg = config.preset(preset)
    cal = Calibration.from_sensor_config(cfg.sensors)
    rig = SensorRig(cfg.sensors, cal)
    base = dense_scene(0)
    scenes = [dataclasses.replace(base, weather=w, daylight=d) for w, d in CONDITIONS]
    rng = np.random.default_rng(0)
    rig.camera(base, rng)                        # builds the per-map texture pyramid once
    cam_ms, cam_cpu = _median_ms(lambda i: rig.camera(scenes[i % len(scenes)], rng), frames)
    lidar_ms, lidar_cpu = _median_ms(lambda i: rig.bev(rig.lidar_points(scenes[i % len(scenes)], rng)),
                                     frames)
    pts = rig.lidar_points(base, rng)
    points_ms, points_cpu = _median_ms(lambda i: rig.lidar_points(scenes[i % len(scenes)], rng), frames)
    return {"preset": preset, "camera_hw": list(cal.image_hw), "bev_hw": list(cal.bev_hw),
            "lidar_rays": int(cfg.sensors.lidar_channels * cfg.sensors.lidar_azimuths),
            "lidar_points": int(len(pts)), "boxes": len(base.boxes), "frames": frames,
            "camera_ms": round(cam_ms, 3), "lidar_bev_ms": round(lidar_ms, 3),
            "lidar_points_ms": round(points_ms, 3),
            "camera_cpu_ms": round(cam_cpu, 3), "lidar_bev_cpu_ms": round(lidar_cpu, 3),
            "lidar_points_cpu_ms": round(points_cpu, 3), "load_avg_1m": load_average()[0],
            "cpus": os.cpu_count()}


def main(args) -> int:
    # One thread: the benchmark budgets one core per environment worker.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    rows = [measure(p.strip(), args.frames) for p in args.presets.split(",") if p.strip()]
    for r in rows:
        if r["preset"] == "quick":
            r["target_ms"] = TARGET_MS
            r["within_target"] = r["camera_cpu_ms"] <= TARGET_MS and r["lidar_bev_cpu_ms"] <= TARGET_MS
    if args.json:
        print(json.dumps({"bench": "sensors", "results": rows}, indent=2))
        return 0
    print("median ms per frame, one thread: CPU time (wall clock)")
    print(f"{'preset':<8}{'camera':>16}{'lidar+bev':>16}{'(points only)':>16}"
          "   image     bev      rays  points")
    for r in rows:
        cells = [f"{r[k + '_cpu_ms']:.2f} ({r[k + '_ms']:.2f})"
                 for k in ("camera", "lidar_bev", "lidar_points")]
        print(f"{r['preset']:<8}{cells[0]:>16}{cells[1]:>16}{cells[2]:>16}"
              f"   {r['camera_hw'][0]}x{r['camera_hw'][1]:<5} {r['bev_hw'][0]}x{r['bev_hw'][1]:<5}"
              f"{r['lidar_rays']:>7}{r['lidar_points']:>8}")
    for r in rows:
        if "target_ms" in r:
            ok = "within" if r["within_target"] else "OVER"
            print(f"quick target <= {TARGET_MS:.0f} ms CPU each: {ok} ({r['frames']} frames of a dense "
                  f"scene with {r['boxes']} boxes under 6 weather/daylight pairs; "
                  f"load average {r['load_avg_1m']} on {r['cpus']} cpus)")
    return 0
