"""DrivingModel = camera RegNetY + LiDAR RegNetY + a registered fusion + the waypoint head.

One forward for every fusion (it never looks at a fusion's name, only at its declared inputs).
Feature maps are channels_last (NHWC) throughout: ~1.3x faster on CPU, and tokens flattened from
an NHWC map are contiguous without a copy.

    camera uint8 [B,3,H,W] -> /255, ImageNet mean/std   --stem--stage0..3--+
    lidar  float [B,2,Hb,Wb] (or the coordinate image) --stem--stage0..3--+-- exchange(s) after
                                                                             each stage s
    join(cam, lidar) -> [B,512] -> head(., target_point, speed) -> waypoints [B,T,2] (ego, m)
                              (-> path_head(., target_point) -> path [B,K,2], with model.path_points)
                              (-> light_head -> red-ahead logit [B], with model.aux_light)
                              (-> bev_head -> occupancy logits [B,3,Hb/2,Wb/2], with model.aux_bev)

`build_model(model_cfg, calibration, fusion_name)` reads an `ablate.config.ModelConfig`
(duck-typed; `fusions` never imports `ablate`) and takes image / BEV sizes from the Calibration.
"""

from __future__ import annotations

import torch
from torch import nn

from fusions.backbones import RegNet, create_backbone
from fusions.head import BevHead, WaypointHead
from fusions.registry import get_fusion

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def coordinate_image(hw) -> torch.Tensor:
    """[1, 2, H, W]: x (columns) and y (rows) in [-1, 1], Latent TransFuser's LiDAR input."""
    h, w = hw
    y, x = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    return torch.stack([x, y])[None]


class DrivingModel(nn.Module):
    def __init__(self, cam_backbone, lidar_backbone, fusion, head, image_hw, bev_hw, light_head=None,
                 path_head=None, bev_head=None):
        super().__init__()
        self.cam_backbone, self.lidar_backbone = cam_backbone, lidar_backbone
        self.fusion, self.head = fusion, head
        self.light_head = light_head            # [B,512] -> [B,1] red-ahead logit (model.aux_light), or None
        self.path_head = path_head              # a WaypointHead of K path points (model.path_points), or None
        self.bev_head = bev_head                # [B,512] -> [B,3,h,w] BEV logits (model.aux_bev), or None
        self.image_hw, self.bev_hw = tuple(image_hw), tuple(bev_hw)
        self.lidar_input = fusion.lidar_input
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN) * 255, persistent=False)   # [3]
        self.register_buffer("std", torch.tensor(IMAGENET_STD) * 255, persistent=False)     # [3]
        if self.lidar_input == "latent":
            self.register_buffer("coords", coordinate_image(bev_hw), persistent=False)

    # -- inputs ---------------------------------------------------------------------------
    def _camera(self, batch):
        if self.cam_backbone is None:
            return None
        cam = batch["camera"]                                    # uint8 [B,3,H,W]
        if tuple(cam.shape[-2:]) != self.image_hw:
            raise ValueError(f"camera is {tuple(cam.shape[-2:])}, the model was built for {self.image_hw}")
        # write the float image straight into a channels_last buffer and normalise its NHWC
        # view in place: ~8% faster training than converting layout after normalising
        out = torch.empty(cam.shape, memory_format=torch.channels_last, device=cam.device)
        hwc = out.permute(0, 2, 3, 1)                            # float [B,H,W,3], a view
        hwc.copy_(cam.permute(0, 2, 3, 1)).sub_(self.mean).div_(self.std)
        return out                                               # float [B,3,H,W] channels_last

    def _lidar(self, batch, n):
        if self.lidar_backbone is None:
            return None
        if self.lidar_input == "latent":
            return self.coords.expand(n, -1, -1, -1).contiguous(memory_format=torch.channels_last)
        lidar = batch["lidar"]                                   # float [B,2,Hb,Wb]
        if tuple(lidar.shape[-2:]) != self.bev_hw:
            raise ValueError(f"lidar is {tuple(lidar.shape[-2:])}, the model was built for {self.bev_hw}")
        return lidar.float().contiguous(memory_format=torch.channels_last)   # [B,2,Hb,Wb]

    # -- forward --------------------------------------------------------------------------
    @staticmethod
    def _run(module, x):
        return None if x is None else module(x)

    def features(self, batch) -> torch.Tensor:
        """The fused vector [B, 512]."""
        n = batch["target_point"].shape[0]
        cam, lid = self._camera(batch), self._lidar(batch, n)
        cam = self._run(self.cam_backbone.stem if cam is not None else None, cam)
        lid = self._run(self.lidar_backbone.stem if lid is not None else None, lid)
        for s in range(4):
            cam = self._run(self.cam_backbone.stages[s] if cam is not None else None, cam)
            lid = self._run(self.lidar_backbone.stages[s] if lid is not None else None, lid)
            cam, lid = self.fusion.exchange(s, cam, lid)
        return self.fusion.join(cam, lid)

    def forward(self, batch) -> torch.Tensor:
        """batch: camera, lidar, target_point [B,2], speed [B] -> waypoints [B,T,2] float32."""
        return self._waypoints(self.features(batch), batch)

    def outputs(self, batch) -> dict:
        """Every head's output from one pass: `waypoints` [B,T,2], and `path` [B,K,2] / `light`
        (red-ahead logit [B]) / `bev` (occupancy logits [B,3,h,w]) when the model has those heads.
        What the losses and the agent read."""
        fused = self.features(batch)                             # [B,512]
        out = {"waypoints": self._waypoints(fused, batch)}
        if self.path_head is not None:
            out["path"] = self.path_head(fused, batch["target_point"].float()).float()
        if self.light_head is not None:
            out["light"] = self.light_head(fused)[:, 0].float()
        if self.bev_head is not None:
            out["bev"] = self.bev_head(fused).float()
        return out

    def _waypoints(self, fused, batch) -> torch.Tensor:
        return self.head(fused, batch["target_point"].float(), batch.get("speed")).float()


def resolve_encodings(model_cfg, fusion_cls) -> tuple[str, bool]:
    """ModelConfig.pos_enc ('default' = the fusion's own) and sensor_enc (None = the fusion's
    own) -> (pos_enc, sensor_enc)."""
    from fusions.encodings import POS_ENCODINGS
    pos = fusion_cls.default_pos_enc if model_cfg.pos_enc == "default" else model_cfg.pos_enc
    sen = fusion_cls.default_sensor_enc if model_cfg.sensor_enc is None else model_cfg.sensor_enc
    if pos not in POS_ENCODINGS:
        raise ValueError(f"config key 'model.pos_enc': expected {' | '.join(POS_ENCODINGS)} | default, "
                         f"got {model_cfg.pos_enc!r}")
    if not isinstance(sen, bool):
        raise ValueError(f"config key 'model.sensor_enc': expected True, False or None, got {sen!r}")
    return pos, sen


def build_model(model_cfg, calibration, fusion_name: str) -> DrivingModel:
    """The driving model of `fusion_name` with the backbones and sizes of `model_cfg` / `calibration`."""
    cls = get_fusion(fusion_name)
    pos_enc, sensor_enc = resolve_encodings(model_cfg, cls)
    wm, stem = model_cfg.width_mult, model_cfg.stem
    cam_bb = create_backbone(model_cfg.camera_backbone, 3, wm, stem) if cls.camera_input != "none" else None
    lid_bb = create_backbone(model_cfg.lidar_backbone, 2, wm, stem) if cls.lidar_input != "none" else None
    fusion = cls(
        cam_channels=cam_bb.widths if cam_bb else (0,) * 4,
        lidar_channels=lid_bb.widths if lid_bb else (0,) * 4,
        cam_shapes=RegNet.feature_shapes(calibration.image_hw, stem),
        lidar_shapes=RegNet.feature_shapes(calibration.bev_hw, stem),
        calibration=calibration, pos_enc=pos_enc, sensor_enc=sensor_enc,
        n_layers=model_cfg.n_layers, n_heads=model_cfg.n_heads, token_width=model_cfg.token_width,
        camera_tokens=tuple(model_cfg.camera_tokens), lidar_tokens=tuple(model_cfg.lidar_tokens),
        dropout=model_cfg.dropout, out_dim=512)
    head = WaypointHead(512, model_cfg.n_waypoints, model_cfg.use_speed)
    light_head = nn.Linear(512, 1) if getattr(model_cfg, "aux_light", 0.0) > 0 else None
    k = int(getattr(model_cfg, "path_points", 0))
    path_head = WaypointHead(512, k) if k else None
    hb, wb = calibration.bev_hw
    bev_head = BevHead(512, (hb // 2, wb // 2)) if getattr(model_cfg, "aux_bev", 0.0) > 0 else None
    model = DrivingModel(cam_bb, lid_bb, fusion, head, calibration.image_hw, calibration.bev_hw, light_head,
                         path_head, bev_head)
    return model.to(memory_format=torch.channels_last)     # oneDNN convs and BN are fastest NHWC


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
