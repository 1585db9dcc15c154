"""Building blocks the fusion files share; fusion files import from here, never from each other.

- `clip_grid`, `Resample`: token grids and the pooling / upsampling between maps and tokens.
- `SumJoin`: the join every fusion here uses (TransFuser's 1x1 conv to 512, pool, sum).
- `Transformer` (`Block`, `SelfAttention`, `attention`): TransFuser's GPT without heads.
- `TokenStage`, `TokenFusion`: multi-scale token fusion (`transfuser`, `latent`, `spatial`).
- `LateJoinFusion`: no exchange, encodings on the last maps, `SumJoin` (`late` and the
  single-sensor controls).
- `record_attention`, `record_join_inputs`: forward hooks that record, while their context is
  open, the attention weights of every `TokenStage` and the maps every `SumJoin` joins (for
  `ablate explain`). They add nothing to a forward outside their context and change no output.

CPU notes: attention is `F.scaled_dot_product_attention` in fp32 and explicit matmuls in bf16
(see `attention`); dropout modules are skipped entirely when p = 0.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from fusions.encodings import Encoding, to_tokens
from fusions.registry import Fusion, StagedFusion


# --------------------------------------------------------------------------- maps <-> tokens
def clip_grid(tokens, shape) -> tuple[int, int]:
    """Token grid (h, w) no larger than the map it is pooled from."""
    return min(int(tokens[0]), shape[0]), min(int(tokens[1]), shape[1])


def _axis_matrix(n_in: int, n_out: int, kind: str) -> torch.Tensor:
    """[n_out, n_in] matrix of 1-D adaptive average pooling or bilinear (align_corners=False)
    resampling, read off by applying the torch op to the identity basis."""
    eye = torch.eye(n_in)[None, None]                          # [1,1,n_in,n_in]: row i = e_i
    if kind == "pool":
        m = F.adaptive_avg_pool2d(eye, (n_in, n_out))
    else:
        m = F.interpolate(eye, size=(n_in, n_out), mode="bilinear", align_corners=False)
    return m[0, 0].T.contiguous()


class Resample(nn.Module):
    """Separable resampling of an NHWC map as two small matmuls: exactly TransFuser's
    adaptive_avg_pool2d (pool) or F.interpolate(bilinear) (upsample), but on CPU much faster
    in backward than the native kernels at our sizes (bilinear backward was 15% of a fusion).

    pool:     [B, C, H, W] map  -> [B, gh*gw, C] tokens
    upsample: [B, gh*gw, C] tokens -> [B, C, H, W] map (channels_last strides)
    """

    def __init__(self, map_hw, grid, kind: str):
        super().__init__()
        self.map_hw, self.grid, self.kind = tuple(map_hw), tuple(grid), kind
        (h, w), (gh, gw) = self.map_hw, self.grid
        args = ((h, gh), (w, gw)) if kind == "pool" else ((gh, h), (gw, w))
        self.register_buffer("mh", _axis_matrix(*args[0], kind), persistent=False)
        self.register_buffer("mw", _axis_matrix(*args[1], kind), persistent=False)
        self.identity = self.map_hw == self.grid

    def forward(self, x):
        return self._pool(x) if self.kind == "pool" else self._upsample(x)

    def _pool(self, x):                                       # x: [B,C,H,W]
        x = x.permute(0, 2, 3, 1)                             # [B,H,W,C] (a view if channels_last)
        B, H, _, C = x.shape
        if not self.identity:
            x = self.mw.to(x.dtype) @ x                       # [B,H,gw,C]
            x = (self.mh.to(x.dtype) @ x.reshape(B, H, -1)).view(B, self.grid[0], self.grid[1], C)
        return x.reshape(B, -1, C)                            # [B,gh*gw,C]

    def _upsample(self, t):                                   # t: [B,gh*gw,C]
        B, _, C = t.shape
        (gh, gw), H = self.grid, self.map_hw[0]
        x = t.reshape(B, gh, gw, C)
        if not self.identity:
            x = (self.mh.to(x.dtype) @ x.reshape(B, gh, -1)).view(B, H, gw, C)   # [B,H,gw,C]
            x = self.mw.to(x.dtype) @ x                                         # [B,H,W,C]
        return x.permute(0, 3, 1, 2)                          # [B,C,H,W]


# --------------------------------------------------------------------------- the join
class SumJoin(nn.Module):
    """1x1 conv of each present branch to out_dim, global average pool, sum -> [B, out_dim].

    Pooling first and then a Linear is the same function as TransFuser's conv-then-pool, cheaper.
    A branch with 0 channels is absent (single-sensor controls).
    """

    def __init__(self, c_cam: int, c_lid: int, out_dim: int = 512):
        super().__init__()
        self.cam = nn.Linear(c_cam, out_dim) if c_cam else None
        self.lid = nn.Linear(c_lid, out_dim) if c_lid else None

    def forward(self, cam, lid, cam_tokens=None, lid_tokens=None):
        z = 0
        if self.cam is not None:                              # cam [B,C,H,W] -> [B,512]
            z = z + self.cam(cam.mean((2, 3)) if cam_tokens is None else cam_tokens.mean(1))
        if self.lid is not None:
            z = z + self.lid(lid.mean((2, 3)) if lid_tokens is None else lid_tokens.mean(1))
        return z


# --------------------------------------------------------------------------- transformer
def maybe_dropout(p: float) -> nn.Module:
    return nn.Dropout(p) if p > 0 else nn.Identity()


def attention(q, k, v, dropout_p: float = 0.0):
    """softmax(q k^T / sqrt(hs)) v. fp32: the fused F.scaled_dot_product_attention. bf16: explicit
    matmuls, because on CPU the fused bf16 kernel's backward is ~10x slower at our sizes
    (B=64, 4 heads, 32 tokens: 22 ms vs 1.7 ms per call, measured; see docs/models.md)."""
    if q.dtype == torch.float32:
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p)
    a = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5       # [B,nh,T,T]
    a = a.softmax(-1)
    if dropout_p > 0:
        a = F.dropout(a, dropout_p)
    return a @ v


class SelfAttention(nn.Module):
    def __init__(self, c: int, n_heads: int, dropout: float):
        super().__init__()
        if c % n_heads:
            raise ValueError(f"token width {c} is not divisible by n_heads={n_heads}")
        self.n_heads, self.dropout = n_heads, dropout
        self.qkv = nn.Linear(c, 3 * c)
        self.proj = nn.Linear(c, c)
        self.resid_drop = maybe_dropout(dropout)

    def forward(self, x):                                     # x: [B,T,C]
        B, T, C = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, C // self.n_heads).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0            # q,k,v: [B,nh,T,hs]
        y = attention(q, k, v, p)                             # [B,nh,T,hs]
        y = y.transpose(1, 2).reshape(B, T, C)                # [B,T,C]
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(ln(x)), x + mlp(ln(x))."""

    def __init__(self, c: int, n_heads: int, dropout: float, expansion: int = 4):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.attn = SelfAttention(c, n_heads, dropout)
        self.mlp = nn.Sequential(nn.Linear(c, expansion * c), nn.ReLU(inplace=True),
                                 nn.Linear(expansion * c, c), maybe_dropout(dropout))

    def forward(self, x):                                     # x: [B,T,C]
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """Embedding dropout, n_layers blocks, final LayerNorm (TransFuser's GPT without heads)."""

    def __init__(self, c: int, n_layers: int, n_heads: int, dropout: float):
        super().__init__()
        self.drop = maybe_dropout(dropout)
        self.blocks = nn.Sequential(*[Block(c, n_heads, dropout) for _ in range(n_layers)])
        self.ln_f = nn.LayerNorm(c)
        self.apply(self._init)

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02)
            nn.init.zeros_(m.bias)

    def forward(self, x):                                     # x: [B,T,C]
        return self.ln_f(self.blocks(self.drop(x)))


# --------------------------------------------------------------------------- token fusion
def linear_or_identity(cin: int, cout: int, force: bool) -> nn.Module:
    return nn.Linear(cin, cout) if (force or cin != cout) else nn.Identity()


class TokenStage(nn.Module):
    """One stage: pool -> tokens (+ encodings) -> transformer over both sensors -> residual add."""

    def __init__(self, c_cam, c_lid, cam_hw, lid_hw, cam_grid, lid_grid, width, project, pos_enc,
                 sensor_enc, n_layers, n_heads, dropout):
        super().__init__()
        self.cam_pool, self.cam_up = Resample(cam_hw, cam_grid, "pool"), Resample(cam_hw, cam_grid, "up")
        self.lid_pool, self.lid_up = Resample(lid_hw, lid_grid, "pool"), Resample(lid_hw, lid_grid, "up")
        self.cam_in = linear_or_identity(c_cam, width, project)
        self.cam_out = linear_or_identity(width, c_cam, project)
        self.lid_in = linear_or_identity(c_lid, width, project)
        self.lid_out = linear_or_identity(width, c_lid, project)
        self.cam_enc = Encoding(width, cam_grid, pos_enc, sensor_enc)
        self.lid_enc = Encoding(width, lid_grid, pos_enc, sensor_enc)
        self.transformer = Transformer(width, n_layers, n_heads, dropout)
        self.n_cam = cam_grid[0] * cam_grid[1]

    def forward(self, cam, lid):                              # cam [B,Cc,H,W], lid [B,Cl,Hb,Wb]
        tc = self.cam_enc(self.cam_in(self.cam_pool(cam)))     # [B,Nc,c]
        tl = self.lid_enc(self.lid_in(self.lid_pool(lid)))     # [B,Nl,c]
        x = self.transformer(torch.cat([tc, tl], 1))          # [B,Nc+Nl,c]
        yc = self.cam_up(self.cam_out(x[:, :self.n_cam]))      # [B,Cc,H,W]
        yl = self.lid_up(self.lid_out(x[:, self.n_cam:]))      # [B,Cl,Hb,Wb]
        return cam + yc, lid + yl


class TokenFusion(StagedFusion):
    """Multi-scale token fusion: one `TokenStage` per backbone stage, then `SumJoin`.
    Subclasses pick the encodings and whether tokens are always projected (`always_project`;
    otherwise only when `token_width` differs from the stage width)."""

    always_project = False

    def __init__(self, **kw):
        super().__init__(**kw)
        self.stages = nn.ModuleList(self._stage(s) for s in range(4))
        self.joiner = SumJoin(self.cam_channels[-1], self.lidar_channels[-1], self.out_dim)

    def _stage(self, s: int) -> TokenStage:
        c_cam, c_lid = self.cam_channels[s], self.lidar_channels[s]
        cam_grid = clip_grid(self.camera_tokens, self.cam_shapes[s])
        lid_grid = clip_grid(self.lidar_tokens, self.lidar_shapes[s])
        return TokenStage(c_cam, c_lid, self.cam_shapes[s], self.lidar_shapes[s], cam_grid, lid_grid,
                          self.token_width or c_cam, self.always_project, self.pos_enc, self.sensor_enc,
                          self.n_layers, self.n_heads, self.dropout)


# --------------------------------------------------------------------------- late join
class LateJoinFusion(Fusion):
    """No exchange; encodings (when on) on each present branch's last map, as tokens; SumJoin."""

    def __init__(self, **kw):
        super().__init__(**kw)
        c_cam = self.cam_channels[-1] if self.camera_input != "none" else 0
        c_lid = self.lidar_channels[-1] if self.lidar_input != "none" else 0
        self.cam_enc = self._encoding(c_cam, self.cam_shapes[-1])
        self.lid_enc = self._encoding(c_lid, self.lidar_shapes[-1])
        self.joiner = SumJoin(c_cam, c_lid, self.out_dim)

    def _encoding(self, c, hw):
        active = c and (self.pos_enc != "none" or self.sensor_enc)
        return Encoding(c, hw, self.pos_enc, self.sensor_enc) if active else None

    def join(self, cam, lidar):                               # -> [B,512]
        tc = self.cam_enc(to_tokens(cam)) if self.cam_enc is not None else None   # [B,N,C]
        tl = self.lid_enc(to_tokens(lidar)) if self.lid_enc is not None else None
        return self.joiner(cam, lidar, tc, tl)


# --------------------------------------------------------------------------- recording (explain)
def attention_weights(attn: SelfAttention, x: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(hs)) of `attn` on its input x [B,T,C] -> [B,nh,T,T] float32.
    Recomputed from the input, so the recorded forward runs its own kernel unchanged."""
    B, T, C = x.shape
    q, k, _ = attn.qkv(x).view(B, T, 3, attn.n_heads, C // attn.n_heads).permute(2, 0, 3, 1, 4)
    q, k = q.float(), k.float()                               # [B,nh,T,hs]
    return ((q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5).softmax(-1)


@dataclass
class StageAttention:
    """The attention of one TokenStage: tokens are [camera (cam_grid, row-major) | LiDAR
    (lid_grid, row-major)]; `layers[l]` is [B,nh,T,T] (query, key), T = Nc + Nl."""

    stage: int
    cam_grid: tuple
    lid_grid: tuple
    layers: list = field(default_factory=list)

    @property
    def n_cam(self) -> int:
        return self.cam_grid[0] * self.cam_grid[1]


def token_stages(model: nn.Module) -> list:
    """The TokenStage modules of a model in forward order (found by class, never by name)."""
    return [m for m in model.modules() if isinstance(m, TokenStage)]


@contextlib.contextmanager
def record_attention(model: nn.Module):
    """Within the context, every forward of `model` fills a list of StageAttention, one per
    TokenStage in forward order (empty for a fusion without token stages). The weights of the
    last forward are kept (each forward overwrites them). Hooks are removed on exit."""
    stages = [StageAttention(s, tuple(m.cam_pool.grid), tuple(m.lid_pool.grid))
              for s, m in enumerate(token_stages(model))]
    handles = []
    for rec, stage in zip(stages, token_stages(model), strict=True):
        blocks = [b for b in stage.transformer.blocks if isinstance(b, Block)]
        rec.layers = [None] * len(blocks)
        for layer, block in enumerate(blocks):
            handles.append(block.attn.register_forward_hook(_attention_hook(rec, layer)))
    try:
        yield stages
    finally:
        for h in handles:
            h.remove()


def _attention_hook(rec: StageAttention, layer: int):
    def hook(module, inputs, output):
        with torch.no_grad():
            rec.layers[layer] = attention_weights(module, inputs[0].detach())
    return hook


@dataclass
class JoinInputs:
    """The last camera and LiDAR maps a `SumJoin` received ([B,C,H,W], None for an absent branch)."""

    camera: torch.Tensor | None = None
    lidar: torch.Tensor | None = None


@contextlib.contextmanager
def record_join_inputs(model: nn.Module):
    """Within the context, each forward of `model` stores the maps its SumJoin joins (each
    branch's last feature map, after the last exchange) in the yielded JoinInputs; the tensors
    stay in the graph, so a gradient can be taken with respect to them (Grad-CAM)."""
    joins = [m for m in model.modules() if isinstance(m, SumJoin)]
    if len(joins) != 1:
        raise ValueError(f"expected one SumJoin in the model, found {len(joins)}")
    out = JoinInputs()

    def hook(module, args):
        out.camera, out.lidar = args[0], args[1]
    handle = joins[0].register_forward_pre_hook(hook)
    try:
        yield out
    finally:
        handle.remove()
