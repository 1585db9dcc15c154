"""Positional and sensor encodings, eq. (1) of the paper: v = z + s_n + e(x, y).

- `sinusoidal`: fixed 2-D sine/cosine code (a buffer, never trained): a quarter of the channels
  each for sin(y), cos(y), sin(x), cos(x) at geometric frequencies (temperature 10000).
- `learned`: a trainable [C, h, w] table (TransFuser's `pos_emb`). Initialised with N(0, 0.02)
  rather than TransFuser's zeros, so that switching it on changes the function from step 0.
- `none`: adds nothing.
- sensor encoding: a trainable vector s_n per sensor (one module per sensor), N(0, 0.02).

All work on tokens [B, h*w, C] flattened row-major from a feature map [B, C, h, w] (`to_tokens`),
so the same module serves token fusions, late fusion and geometric fusion.
"""

from __future__ import annotations

import torch
from torch import nn

POS_ENCODINGS = ("sinusoidal", "learned", "none")


def check_pos_enc(pos_enc: str) -> str:
    if pos_enc not in POS_ENCODINGS:
        raise ValueError(f"unknown pos_enc '{pos_enc}' (known: {', '.join(POS_ENCODINGS)})")
    return pos_enc


def sinusoidal_2d(c: int, h: int, w: int, temperature: float = 10000.0) -> torch.Tensor:
    """[c, h, w] fixed code; channels beyond the largest multiple of 4 are zero."""
    q = c // 4
    freq = 1.0 / temperature ** (torch.arange(q, dtype=torch.float32) / max(q, 1))   # [q]
    y = torch.arange(h, dtype=torch.float32)[:, None] * freq                        # [h,q]
    x = torch.arange(w, dtype=torch.float32)[:, None] * freq                        # [w,q]
    pe = torch.zeros(c, h, w)
    pe[0 * q:1 * q] = torch.sin(y).T[:, :, None].expand(q, h, w)
    pe[1 * q:2 * q] = torch.cos(y).T[:, :, None].expand(q, h, w)
    pe[2 * q:3 * q] = torch.sin(x).T[:, None, :].expand(q, h, w)
    pe[3 * q:4 * q] = torch.cos(x).T[:, None, :].expand(q, h, w)
    return pe


class PositionalEncoding(nn.Module):
    """e(x, y) for the tokens [B, h*w, C] of an (h, w) grid, flattened row-major."""

    def __init__(self, c: int, hw, kind: str):
        super().__init__()
        self.kind = check_pos_enc(kind)
        h, w = hw
        if kind == "sinusoidal":
            pe = sinusoidal_2d(c, h, w).flatten(1).T[None]                 # [1,h*w,C]
            self.register_buffer("pe", pe.contiguous(), persistent=False)
        elif kind == "learned":
            self.pe = nn.Parameter(torch.randn(1, h * w, c) * 0.02)
        else:
            self.pe = None

    def forward(self, x):                                    # x: [B,N,C]
        return x if self.pe is None else x + self.pe.to(x.dtype)


class SensorEncoding(nn.Module):
    """s_n: a learnable vector of sensor n, added to every token of that sensor."""

    def __init__(self, c: int, enabled: bool = True):
        super().__init__()
        self.s = nn.Parameter(torch.randn(c) * 0.02) if enabled else None

    def forward(self, x):                                    # x: [B,N,C]
        return x if self.s is None else x + self.s.to(x.dtype)


class Encoding(nn.Module):
    """v = z + s_n + e(x, y) for one sensor's tokens on an (h, w) grid (eq. 1)."""

    def __init__(self, c: int, hw, pos_enc: str, sensor_enc: bool):
        super().__init__()
        self.pos = PositionalEncoding(c, hw, pos_enc)
        self.sen = SensorEncoding(c, sensor_enc)

    def forward(self, z):                                    # z: [B,N,C]
        return self.sen(self.pos(z))


def to_tokens(x):
    """[B, C, h, w] map -> [B, h*w, C] tokens (row-major)."""
    return x.flatten(2).transpose(1, 2)
