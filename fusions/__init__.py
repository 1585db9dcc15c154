"""Driving models: backbones, the fusion registry and the waypoint head. No simulator imports.

Public API:
    fusions.model.build_model(model_cfg, calibration, fusion_name) -> DrivingModel
    DrivingModel(batch) -> waypoints [B, T, 2] (ego frame, metres)
    fusions.registry: register, create_fusion, list_fusions, fusion_defaults, Fusion
    fusions.backbones.create_backbone(name, in_channels, width_mult=1.0)
    fusions.calibration.Calibration
"""
