"""`ablate list [--preset P] [--json]`: every registered fusion, in registry order, with its
default encodings, LiDAR input mode and parameter count at the chosen preset (and with --json
its paper label and role)."""

from __future__ import annotations

import json

from ablate import config


def add_arguments(p):
    config.add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print the table as JSON")


def rows(cfg) -> list[dict]:
    """One dict per fusion: name, default and resolved encodings, inputs, params, label, role."""
    import torch

    from fusions.calibration import Calibration
    from fusions.model import build_model, count_parameters, resolve_encodings
    from fusions.registry import fusion_defaults, fusion_label, fusion_role, get_fusion, list_fusions

    calib = Calibration.from_sensor_config(cfg.sensors)
    out = []
    for name in list_fusions():
        with torch.device("meta"):                # counts parameters without allocating them
            model = build_model(cfg.model, calib, name)
        pos, sen = resolve_encodings(cfg.model, get_fusion(name))
        d = fusion_defaults(name)
        out.append({"fusion": name, "default_pos_enc": d["pos_enc"], "default_sensor_enc": d["sensor_enc"],
                    "pos_enc": pos, "sensor_enc": sen, "lidar_input": d["lidar_input"],
                    "camera_input": d["camera_input"], "params": count_parameters(model),
                    "label": fusion_label(name), "role": fusion_role(name)})
    return out


def main(args) -> int:
    cfg = config.from_args(args)
    try:
        table = rows(cfg)
    except ValueError as e:                       # bad model values -> exit 2 with the message
        raise config.ConfigError(str(e)) from e
    if args.json:
        print(json.dumps({"preset": cfg.preset, "fusions": table}, indent=2))
        return 0
    print(f"fusions at preset '{cfg.preset}' (camera {cfg.model.camera_backbone}, "
          f"LiDAR {cfg.model.lidar_backbone}, width x{cfg.model.width_mult})")
    print(f"{'fusion':<12} {'pos_enc':<11} {'sensor_enc':<10} {'lidar input':<11} {'params':>12}")
    for r in table:
        sensor_enc = "on" if r["default_sensor_enc"] else "off"
        print(f"{r['fusion']:<12} {r['default_pos_enc']:<11} {sensor_enc:<10} "
              f"{r['lidar_input']:<11} {r['params']:>12,}")
    return 0
