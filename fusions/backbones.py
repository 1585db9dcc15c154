"""RegNetY backbones, written from the published design-space generator.

Radosavovic et al., "Designing Network Design Spaces" (CVPR 2020). A RegNet is fixed by six
numbers: initial width w0, slope wa, multiplier wm, depth d, group width g and bottleneck ratio b
(1.0 for all named models here). Block j gets the continuous width u_j = w0 + wa * j, which is
snapped to w0 * wm ** round(log(u_j / w0) / log(wm)) and quantised to a multiple of 8; runs of
equal widths form the stages. The Y variant adds squeeze-excitation (ratio 0.25 of the block's
*input* width) after the grouped 3x3 conv. Stem: 3x3 conv, stride 2, 32 channels, BN, ReLU.

`stem="patch4"` swaps that stem for a 4x4 conv with stride 4 and keeps the first stage at its
input resolution. The stage outputs keep their strides (4, 8, 16, 32). Nothing then runs at
stride 2, where the narrow CPU kernels are slowest (docs/models.md). The quick and tiny
presets use it; "regnet" is the published stem.

`create_backbone(name, in_channels)` returns a module whose forward gives the four stage outputs
(strides 4, 8, 16, 32); `model.py` also drives `stem` and `stages` one by one to interleave the
fusion. Without the classifier the parameter counts equal timm / pycls (see tests/test_backbones.py).
Hand-written because timm needs torchvision (a multi-GB CUDA install on these machines).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class RegNetParams:
    w0: int          # initial width
    wa: float        # width slope
    wm: float        # width multiplier (log-step between stages)
    depth: int       # number of blocks
    group_w: int     # group width of the 3x3 conv
    se_ratio: float = 0.25
    bottleneck: float = 1.0
    stem_w: int = 32


# The published RegNetY configurations (pycls model zoo / timm `model_cfgs`).
REGNETY = {
    "regnety_002": RegNetParams(w0=24, wa=36.44, wm=2.49, depth=13, group_w=8),
    "regnety_004": RegNetParams(w0=48, wa=27.89, wm=2.09, depth=16, group_w=8),
    "regnety_006": RegNetParams(w0=48, wa=32.54, wm=2.32, depth=15, group_w=16),
    "regnety_008": RegNetParams(w0=56, wa=38.84, wm=2.40, depth=14, group_w=16),
    "regnety_016": RegNetParams(w0=48, wa=20.71, wm=2.65, depth=27, group_w=24),
    "regnety_032": RegNetParams(w0=80, wa=42.63, wm=2.66, depth=21, group_w=24),
}

# Parameter counts of the reference models *with* their 1000-class classifier (timm / pycls).
REFERENCE_PARAMS = {
    "regnety_002": 3_162_996,
    "regnety_004": 4_344_144,
    "regnety_006": 6_055_160,
    "regnety_008": 6_263_168,
    "regnety_016": 11_202_430,
    "regnety_032": 19_436_338,
}


def _quantize(x: float, q: int) -> int:
    return int(round(x / q) * q)


def stage_specs(p: RegNetParams, width_mult: float = 1.0) -> list[tuple[int, int, int]]:
    """[(width, depth, group_width)] per stage from the generator (width_mult 1.0 = published)."""
    u = [p.w0 + p.wa * j for j in range(p.depth)]                       # continuous widths
    e = [round(math.log(x / p.w0) / math.log(p.wm)) for x in u]          # snapped exponents
    widths = [_quantize(p.w0 * p.wm ** k, 8) for k in e]                 # quantised to 8
    stages: list[list[int]] = []
    for w in widths:                                                     # runs -> stages
        if stages and stages[-1][0] == w:
            stages[-1][1] += 1
        else:
            stages.append([w, 1])
    out = []
    for w, d in stages:
        w = w * width_mult
        g = min(p.group_w, max(8, _quantize(w, 8)))                      # group width <= width
        wb = max(g, _quantize(w * p.bottleneck, g))                      # width divisible by g
        out.append((int(wb / p.bottleneck), d, g))
    return out


class SqueezeExcite(nn.Module):
    """Channel gate from the global mean. The two 1x1 convs act on a [B, C] vector, so they are
    nn.Linear (same parameters; ~50x cheaper on CPU than oneDNN 1x1 convs on 1x1 maps)."""

    def __init__(self, width: int, rd: int):
        super().__init__()
        self.fc1 = nn.Linear(width, rd)
        self.fc2 = nn.Linear(rd, width)

    def forward(self, x):                                     # x: [B,C,H,W]
        s = x.mean((2, 3))                                    # [B,C]
        s = torch.sigmoid(self.fc2(F.relu(self.fc1(s))))
        return x * s[:, :, None, None]


class Conv2d(nn.Conv2d):
    """nn.Conv2d that runs a 1x1, stride-1 conv on a small channels_last map as a matmul on its
    NHWC view (no copies): on CPU ~2x faster than oneDNN's conv backward at <= 64 pixels."""

    SMALL = 64

    def forward(self, x):
        if self.kernel_size == (1, 1) and self.stride == (1, 1) and x.shape[-2] * x.shape[-1] <= self.SMALL \
                and x.is_contiguous(memory_format=torch.channels_last) and self.groups == 1:
            y = F.linear(x.permute(0, 2, 3, 1), self.weight.flatten(1), self.bias)   # [B,H,W,Cout]
            return y.permute(0, 3, 1, 2)                                            # [B,Cout,H,W]
        return super().forward(x)


STEMS = ("regnet", "patch4")


def check_stem(stem: str, hw=None) -> None:
    if stem not in STEMS:
        raise ValueError(f"unknown stem '{stem}' (known: {', '.join(STEMS)})")
    if stem == "patch4" and hw is not None and (hw[0] % 4 or hw[1] % 4):
        raise ValueError(f"the patch4 stem needs input sizes divisible by 4, got {hw[0]}x{hw[1]} "
                         "(or use stem regnet)")


def conv_bn(cin: int, cout: int, k: int = 1, stride: int = 1, groups: int = 1, pad: int | None = None):
    pad = k // 2 if pad is None else pad
    return nn.Sequential(Conv2d(cin, cout, k, stride, pad, groups=groups, bias=False),
                         nn.BatchNorm2d(cout))


class YBlock(nn.Module):
    """1x1 -> grouped 3x3 (stride) -> SE -> 1x1, residual, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int, group_w: int, se_ratio: float, b: float):
        super().__init__()
        wb = round(cout * b)
        self.conv1 = conv_bn(cin, wb, 1)
        self.conv2 = conv_bn(wb, wb, 3, stride, groups=wb // group_w)
        self.se = SqueezeExcite(wb, round(cin * se_ratio))
        self.conv3 = conv_bn(wb, cout, 1)
        nn.init.zeros_(self.conv3[1].weight)                 # residual branch starts at zero
        self.shortcut = conv_bn(cin, cout, 1, stride) if (cin != cout or stride != 1) else nn.Identity()

    def forward(self, x):                                     # x: [B,cin,H,W]
        y = F.relu(self.conv1(x))
        y = F.relu(self.conv2(y))                             # [B,wb,H/s,W/s]
        y = self.conv3(self.se(y))                            # [B,cout,H/s,W/s]
        return F.relu(y + self.shortcut(x))


class RegNet(nn.Module):
    """stem + 4 stages. regnet: 3x3/2 stem, every stage starts with a stride-2 block.
    patch4: 4x4/4 stem, the first stage keeps its resolution."""

    def __init__(self, p: RegNetParams, in_channels: int = 3, width_mult: float = 1.0, stem: str = "regnet"):
        super().__init__()
        self.params = p
        specs = stage_specs(p, width_mult)
        assert len(specs) == 4, f"expected 4 stages, got {specs}"
        stem_w = max(8, _quantize(p.stem_w * width_mult, 8))
        patch4 = stem == "patch4"
        if patch4:
            stem_conv = conv_bn(in_channels, stem_w, 4, 4, pad=0)
        else:
            stem_conv = conv_bn(in_channels, stem_w, 3, 2)
        self.stem = nn.Sequential(stem_conv, nn.ReLU(inplace=True))
        self.widths = tuple(w for w, _, _ in specs)
        stages, cin = [], stem_w
        for s, (w, d, g) in enumerate(specs):
            first_stride = 1 if (s == 0 and patch4) else 2
            blocks = [YBlock(cin if i == 0 else w, w, first_stride if i == 0 else 1, g, p.se_ratio,
                             p.bottleneck) for i in range(d)]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.ModuleList(stages)
        self._init()

    def _init(self):
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():
            if isinstance(m, SqueezeExcite):
                # small weights and a positive bias keep every SE unit alive at the start (with
                # kaiming init a 2-unit SE of a narrow model is often dead for a whole batch)
                nn.init.normal_(m.fc1.weight, 0.0, 0.01)
                nn.init.constant_(m.fc1.bias, 0.1)
                nn.init.normal_(m.fc2.weight, 0.0, 0.01)
                nn.init.zeros_(m.fc2.bias)

    @staticmethod
    def feature_shapes(hw, stem: str = "regnet") -> list[tuple[int, int]]:
        """Spatial sizes of the 4 stage outputs for an input of size hw (3x3/2 conv: ceil(x/2);
        4x4/4 conv: x/4, so patch4 needs sizes divisible by 4 or it would drop the last pixels)."""
        check_stem(stem, hw)
        if stem == "patch4":
            h, w = hw[0] // 4, hw[1] // 4
            shapes = [(h, w)]
        else:
            h, w = (math.ceil(hw[0] / 2), math.ceil(hw[1] / 2))
            shapes = []
        while len(shapes) < 4:
            h, w = math.ceil(h / 2), math.ceil(w / 2)
            shapes.append((h, w))
        return shapes

    def forward(self, x) -> list[torch.Tensor]:               # x: [B,in,H,W]
        x = self.stem(x)                                      # [B,stem,H/2,W/2] (patch4: H/4,W/4)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)                                   # strides 4, 8, 16, 32
        return feats


def list_backbones() -> list[str]:
    return list(REGNETY)


def create_backbone(name: str, in_channels: int = 3, width_mult: float = 1.0, stem: str = "regnet") -> RegNet:
    """A RegNetY by name ('regnety_002' ... 'regnety_032') with `in_channels` input channels."""
    if name not in REGNETY:
        raise ValueError(f"unknown backbone '{name}' (known: {', '.join(REGNETY)})")
    check_stem(stem)
    if not (isinstance(width_mult, (int, float)) and width_mult > 0):
        raise ValueError(f"width_mult must be a positive number, got {width_mult!r}")
    return RegNet(REGNETY[name], in_channels, float(width_mult), stem)
