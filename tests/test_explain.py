"""Explain: the recording hooks capture every token fusion's attention on its token grids and
change no output, Grad-CAM reaches every branch of every fusion, and `ablate explain` draws a
frame of a tiny trained checkpoint in closed loop."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from ablate import config as C
from ablate import dataset, explain, train
from fusions.blocks import TokenFusion, clip_grid, record_attention, record_join_inputs, token_stages
from fusions.calibration import Calibration
from fusions.model import build_model
from fusions.registry import get_fusion, list_fusions

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CFG = C.preset("tiny")
CAL = Calibration.from_sensor_config(CFG.sensors)
#: tiny sensors, but the quick token grids and two layers, so grids and layers are not trivial
MODEL = C.from_dict(C.ModelConfig, dict(C.to_dict(CFG.model), camera_tokens=[2, 6], lidar_tokens=[4, 4],
                                        n_layers=2))
TOKEN_FUSIONS = [f for f in list_fusions() if issubclass(get_fusion(f), TokenFusion)]


def batch(seed=0, n=2):
    g = torch.Generator().manual_seed(seed)
    (h, w), (hb, wb) = CAL.image_hw, CAL.bev_hw
    return {"camera": torch.randint(0, 256, (n, 3, h, w), generator=g, dtype=torch.uint8),
            "lidar": torch.rand(n, 2, hb, wb, generator=g),
            "target_point": torch.randn(n, 2, generator=g) * 10, "speed": torch.rand(n, generator=g) * 10}


def model(fusion, seed=0):
    torch.manual_seed(seed)
    return build_model(MODEL, CAL, fusion).eval()


def test_the_token_fusions_are_found_by_class():
    assert len(TOKEN_FUSIONS) >= 3
    others = [f for f in list_fusions() if f not in TOKEN_FUSIONS]
    with record_attention(model(others[0])) as att:
        model(others[0])(batch())
    assert att == []


@pytest.mark.parametrize("fusion", TOKEN_FUSIONS)
def test_hooks_capture_attention_on_the_token_grids_and_change_nothing(fusion):
    m, b = model(fusion), batch()
    with torch.no_grad():
        before = m(b)
        with record_attention(m) as stages:
            during = m(b)
        after = m(b)
    assert torch.equal(before, during) and torch.equal(before, after)        # bit-identical outputs
    assert not any(s.attn._forward_hooks for s in token_stages(m) for s in s.transformer.blocks)
    fz = m.fusion
    assert [s.stage for s in stages] == [0, 1, 2, 3]
    for s in stages:
        cam = clip_grid(MODEL.camera_tokens, fz.cam_shapes[s.stage])
        lid = clip_grid(MODEL.lidar_tokens, fz.lidar_shapes[s.stage])
        assert (s.cam_grid, s.lid_grid) == (cam, lid)
        t = cam[0] * cam[1] + lid[0] * lid[1]
        assert len(s.layers) == MODEL.n_layers
        for a in s.layers:
            assert a.shape == (2, MODEL.n_heads, t, t)
            assert torch.allclose(a.sum(-1), torch.ones(2, MODEL.n_heads, t), atol=1e-5)


def test_recorded_weights_are_the_ones_the_block_applies():
    """softmax(q k^T) v from the recorded weights equals the block's own attention output."""
    m, b = model(TOKEN_FUSIONS[0]), batch()
    block = token_stages(m)[0].transformer.blocks[0]
    seen = {}
    hook = block.attn.register_forward_hook(lambda mod, i, o: seen.update(x=i[0], y=o))
    with torch.no_grad(), record_attention(m) as stages:
        m(b)
    hook.remove()
    x, attn = seen["x"], block.attn
    B, T, C = x.shape
    v = attn.qkv(x).view(B, T, 3, attn.n_heads, C // attn.n_heads).permute(2, 0, 3, 1, 4)[2]
    y = attn.proj((stages[0].layers[0] @ v).transpose(1, 2).reshape(B, T, C))
    assert torch.allclose(y, seen["y"], atol=1e-5)


@pytest.mark.parametrize("fusion", list_fusions())
def test_grad_cam_is_non_zero_for_every_branch(fusion):
    m = model(fusion)
    b = {k: v[:1] for k, v in batch(3).items()}
    ex = explain.explain_batch(m, b)
    cls = get_fusion(fusion)
    branches = {k for k, on in (("camera", cls.camera_input != "none"), ("lidar", cls.lidar_input != "none"))
                if on}
    assert set(ex.gradcam) == branches
    with record_join_inputs(m) as joined, torch.no_grad():
        m(b)
    for k, cam in ex.gradcam.items():
        assert cam.shape == getattr(joined, k).shape[-2:]
        assert torch.isfinite(cam).all() and cam.abs().sum() > 0, f"{fusion}: Grad-CAM of {k} is zero"
    lateral = explain.explain_batch(m, b, "lateral")
    assert not all(torch.equal(lateral.gradcam[k], ex.gradcam[k]) for k in branches)
    assert np.allclose(ex.waypoints, m(b)[0].detach().numpy(), atol=1e-6)


def test_attention_maps_both_ways_and_rollout():
    m, b = model(TOKEN_FUSIONS[0]), {k: v[:1] for k, v in batch().items()}
    ex = explain.explain_batch(m, b)
    s = ex.attention[0]
    w = explain.stage_weights(s, -1)
    assert explain.camera_to_bev(w, s, 0).shape == (MODEL.n_heads, *s.lid_grid)
    assert explain.bev_to_camera(w, s, 0).shape == (MODEL.n_heads, *s.cam_grid)
    roll = explain.stage_weights(s, rollout=True)
    assert roll.shape[0] == 1 and torch.allclose(roll.sum(-1), torch.ones(roll.shape[1]), atol=1e-5)
    assert explain.stage_weights(s, None).shape == w.shape
    cam, bev = explain.most_attended(w, s)
    assert 0 <= cam < s.n_cam and 0 <= bev < s.lid_grid[0] * s.lid_grid[1]
    assert explain.parse_cell("1,2", (2, 6)) == 8
    with pytest.raises(ValueError, match="outside"):
        explain.parse_cell("2,0", (2, 6))


def test_lead_cell_is_the_occupied_cell_ahead_in_the_lane():
    bev = np.zeros((2, *CAL.bev_hw), np.float32)
    assert explain.lead_cell(bev, CAL, (4, 4)) is None
    r, c = CAL.ego_to_bev(np.array([[12.0, 0.5]]))[0]
    bev[1, r, c] = 1.0
    cell = explain.lead_cell(bev, CAL, (4, 4))
    assert cell == (r * 4 // CAL.bev_hw[0]) * 4 + c * 4 // CAL.bev_hw[1]


# --------------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A transfuser run trained for one epoch on a synthetic dataset at the tiny preset."""
    root = tmp_path_factory.mktemp("explain")
    cfg = C.preset("tiny", {"fusion": "transfuser", "train": {"epochs": 1, "batch_size": 8, "threads": 1},
                            "data": {"data_dir": str(root / "data")}})
    ds = dataset.synthetic_dataset(cfg, root / "ds", routes=2, frames=16)
    run = root / "transfuser-tiny"
    train.train(cfg, ds, run, progress=False)
    (run / "config.json").write_text(json.dumps(C.to_dict(cfg)))
    return run


def parse(argv):
    p = argparse.ArgumentParser()
    explain.add_arguments(p)
    return p.parse_args(argv)


def test_explain_writes_a_png_of_a_closed_loop_frame(tiny_run, tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert explain.main(parse(["--run", str(tiny_run), "--suite", "longest6", "--route", "0", "--t", "1.0",
                               "--out", str(out)])) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image
    w, h = Image.open(out).size
    assert w > 400 and h > 400


def test_explain_writes_a_gif_under_a_corruption_and_refuses_bad_flags(tiny_run, tmp_path, capsys):
    out = tmp_path / "stretch.gif"
    argv = ["--run", str(tiny_run), "--route", "1", "--every", "2", "--stop", "1.0", "--rollout",
            "--no-expert", "--corrupt", "camera_drop:p=1", "--out", str(out)]
    assert explain.main(parse(argv)) == 0
    from PIL import Image
    assert Image.open(out).n_frames >= 2
    assert explain.main(parse(["--run", str(tiny_run), "--route", "99", "--out", str(out)])) == 2
    assert "routes 0.." in capsys.readouterr().err
    assert explain.main(parse(["--run", str(tiny_run), "--corrupt", "fog", "--out", str(out)])) == 2
    assert "unknown corruption 'fog'" in capsys.readouterr().err
