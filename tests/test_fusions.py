"""Fusions, generated from `list_fusions()`, at the tiny preset (fast)."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ablate import config
from fusions.calibration import Calibration
from fusions.encodings import POS_ENCODINGS
from fusions.geometric import HEIGHTS, GeometricFusion
from fusions.model import build_model
from fusions.registry import (
    ROLES,
    Fusion,
    RegistryError,
    create_fusion,
    fusion_by_label,
    fusion_defaults,
    fusion_label,
    fusion_role,
    get_fusion,
    list_fusions,
    paper_fusions,
    register,
    unregister,
)

CFG = config.preset("tiny")
CAL = Calibration.from_sensor_config(CFG.sensors)
FUSIONS = list_fusions()
B = 4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_batch(seed=0, n=B, cal=CAL):
    g = torch.Generator().manual_seed(seed)
    (h, w), (hb, wb) = cal.image_hw, cal.bev_hw
    return {"camera": torch.randint(0, 256, (n, 3, h, w), generator=g, dtype=torch.uint8),
            "lidar": torch.rand(n, 2, hb, wb, generator=g),
            "target_point": torch.randn(n, 2, generator=g) * 10,
            "speed": torch.rand(n, generator=g) * 10,
            "waypoints": torch.randn(n, CFG.model.n_waypoints, 2, generator=g) * 5}


def make_model(fusion, pos_enc="default", sensor_enc="default", seed=0, **model):
    torch.manual_seed(seed)
    sensor_enc = config.parse_on_off("model.sensor_enc", sensor_enc)
    mcfg = dataclasses.replace(CFG.model, pos_enc=pos_enc, sensor_enc=sensor_enc,
                               **model)
    return build_model(mcfg, CAL, fusion)


def check_builds_and_learns(fusion, pos_enc, sensor_enc):
    """Finite [B,T,2]; after one SGD step every parameter gets a non-zero gradient (the step
    lets gradients pass the zero-initialised last BN of each residual branch)."""
    model, batch = make_model(fusion, pos_enc, sensor_enc), make_batch()
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        out = model(batch)
        assert out.shape == (B, CFG.model.n_waypoints, 2) and out.dtype == torch.float32
        assert torch.isfinite(out).all()
        F.l1_loss(out, batch["waypoints"]).backward()
        opt.step()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"{fusion}: no gradient reaches {dead[:5]}"


@pytest.mark.parametrize("sensor_enc", ["on", "off"])
@pytest.mark.parametrize("pos_enc", POS_ENCODINGS)
@pytest.mark.parametrize("fusion", FUSIONS)
def test_builds_finite_and_every_parameter_learns(fusion, pos_enc, sensor_enc):
    check_builds_and_learns(fusion, pos_enc, sensor_enc)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_defaults_declared(fusion):
    d = fusion_defaults(fusion)
    assert d["pos_enc"] in POS_ENCODINGS and isinstance(d["sensor_enc"], bool)
    assert d["lidar_input"] in ("lidar", "latent", "none")


def test_paper_defaults():
    assert fusion_defaults("transfuser") == {"pos_enc": "learned", "sensor_enc": False,
                                             "lidar_input": "lidar", "camera_input": "camera"}
    assert fusion_defaults("spatial")["pos_enc"] == "sinusoidal" and fusion_defaults("spatial")["sensor_enc"]
    assert fusion_defaults("latent")["lidar_input"] == "latent"
    assert fusion_defaults("late")["pos_enc"] == "none"
    assert fusion_defaults("camera_only")["lidar_input"] == "none"
    assert fusion_defaults("lidar_only")["camera_input"] == "none"


@pytest.mark.parametrize("fusion", FUSIONS)
def test_paper_vocabulary_declared(fusion):
    cls = get_fusion(fusion)
    assert fusion_label(fusion) == cls.label and cls.label.strip()
    assert fusion_role(fusion) in ROLES
    assert fusion_by_label(cls.label) == fusion and fusion_by_label(f" {cls.label.upper()} ") == fusion
    assert fusion in list_fusions(fusion_role(fusion)) and fusion in list_fusions(table=True)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_fusion_files_import_no_other_fusion_file(fusion):
    """Shared pieces come from fusions/blocks.py, never from another fusion's module."""
    fusion_modules = {get_fusion(f).__module__ for f in FUSIONS}
    module = get_fusion(fusion).__module__
    tree = ast.parse(inspect.getsource(sys.modules[module]))
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not (imported & fusion_modules - {module}), (module, imported & fusion_modules)


def test_paper_labels_roles_and_orders():
    assert {f: fusion_label(f) for f in FUSIONS} == {
        "late": "Late Fusion", "geometric": "Geometric Fusion", "transfuser": "TransFuser",
        "latent": "Latent TransFuser", "spatial": "Ours", "camera_only": "Camera only",
        "lidar_only": "LiDAR only"}
    assert FUSIONS == ["late", "geometric", "transfuser", "latent", "spatial", "camera_only", "lidar_only"]
    assert list_fusions("baseline", table=True) == ["latent", "late", "geometric", "transfuser"]
    assert list_fusions("ours") == ["spatial"]
    assert list_fusions(("control",)) == ["camera_only", "lidar_only"]
    assert paper_fusions() == ("latent", "late", "geometric", "transfuser", "spatial")
    assert fusion_by_label("TransFuser") == "transfuser" and fusion_by_label("nope") is None
    with pytest.raises(RegistryError, match="unknown role.*'proposed'"):
        list_fusions("proposed")


def _declared(**attrs):
    base = {"label": "Probe", "role": "ours", **attrs}
    return type("Probe", (Fusion,), {k: v for k, v in base.items() if v is not ...})


@pytest.mark.parametrize("attrs,match", [
    ({"role": "proposed"}, "role must be one of"),
    ({"role": ...}, "role must be one of .* got None"),
    ({"label": ""}, "label must be a non-empty string"),
    ({"label": ...}, "label must be a non-empty string"),
    ({"label": 3}, "label must be a non-empty string"),
    ({"label": "transfuser"}, "label 'transfuser' is already used by fusion 'transfuser'"),
    ({"label": "Late"}, "already used by fusion 'late'"),
    ({"order": "1"}, "order must be an int"),
    ({"order": True}, "order must be an int"),
    ({"table_order": 1.5}, "table_order must be an int"),
])
def test_register_refuses_bad_vocabulary(attrs, match):
    with pytest.raises(RegistryError, match=match):
        register("probe")(_declared(**attrs))
    assert "probe" not in list_fusions()


def test_register_refuses_a_name_that_is_another_label():
    with pytest.raises(RegistryError, match="another fusion's label"):
        register("ours")(_declared())


PROBE = '''"""A fusion declared the way a new built-in is: one file, one decorator."""

from fusions.blocks import LateJoinFusion
from fusions.registry import register


@register("probe")
class ProbeFusion(LateJoinFusion):
    label = "Probe Fusion"
    role = "ours"
'''


@pytest.fixture
def probe_file(tmp_path, monkeypatch):
    """fusions/probe.py, as if added to the package: the registry must find it by itself."""
    import fusions
    from fusions import registry
    (tmp_path / "probe.py").write_text(PROBE)
    monkeypatch.setattr(fusions, "__path__", [*fusions.__path__, str(tmp_path)])
    monkeypatch.setattr(registry, "_loaded", False)
    importlib.invalidate_caches()
    yield "probe"
    if "probe" in registry._REGISTRY:
        unregister("probe")
    sys.modules.pop("fusions.probe", None)


def test_a_new_fusion_file_is_listed_labelled_and_tested(probe_file):
    from ablate import results as R
    assert list_fusions()[-1] == probe_file and probe_file in paper_fusions()
    assert fusion_label(probe_file) == "Probe Fusion" and fusion_role(probe_file) == "ours"
    assert R.canonical_method("probe fusion") == probe_file
    assert R.method_label(f"{probe_file},sensor_enc=on") == "Probe Fusion w/ sensor enc."
    assert R.default_order([probe_file, "lidar_only", "spatial", "late"]) == ["late", "spatial", probe_file,
                                                                               "lidar_only"]
    for pos_enc in POS_ENCODINGS:
        for sensor_enc in ("on", "off"):
            check_builds_and_learns(probe_file, pos_enc, sensor_enc)
    for toggle in TOGGLES:
        test_toggling_an_encoding_changes_the_output(probe_file, toggle)


def test_sinusoidal_is_fixed_and_learned_trains():
    sin, lea = make_model("spatial", "sinusoidal"), make_model("spatial", "learned")
    assert not any(n.endswith(".pe") for n, _ in sin.named_parameters())
    pe_sin = {n: b.clone() for n, b in sin.named_buffers() if n.endswith(".pe")}
    pe_lea = {n: p.detach().clone() for n, p in lea.named_parameters() if n.endswith(".pe")}
    assert pe_sin and pe_lea
    for model in (sin, lea):
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        for seed in range(2):
            batch = make_batch(seed)
            opt.zero_grad()
            F.l1_loss(model(batch), batch["waypoints"]).backward()
            opt.step()
    assert all(torch.equal(b, pe_sin[n]) for n, b in sin.named_buffers() if n in pe_sin)
    assert all(not torch.equal(p, pe_lea[n]) for n, p in lea.named_parameters() if n in pe_lea)


TOGGLES = [("none", "off", "sinusoidal", "off"), ("none", "off", "learned", "off"),
           ("none", "off", "none", "on"), ("sinusoidal", "off", "learned", "off")]


@pytest.mark.parametrize("toggle", TOGGLES, ids=lambda t: f"{t[0]}.{t[1]}->{t[2]}.{t[3]}")
@pytest.mark.parametrize("fusion", FUSIONS)
def test_toggling_an_encoding_changes_the_output(fusion, toggle):
    a = make_model(fusion, toggle[0], toggle[1]).eval()
    b = make_model(fusion, toggle[2], toggle[3]).eval()
    missing, unexpected = b.load_state_dict(a.state_dict(), strict=False)   # same weights elsewhere
    assert all(k.endswith((".pe", ".s")) for k in missing + unexpected), (missing, unexpected)
    batch = make_batch()
    with torch.no_grad():
        assert not torch.allclose(a(batch), b(batch), atol=1e-6)


@pytest.mark.parametrize("fusion", [f for f in FUSIONS if fusion_defaults(f)["lidar_input"] == "latent"])
def test_latent_ignores_the_lidar(fusion):
    model = make_model(fusion).eval()
    b1, b2 = make_batch(0), make_batch(0)
    b2["lidar"] = torch.rand_like(b2["lidar"]) * 7
    with torch.no_grad():
        assert torch.equal(model(b1), model(b2))


def _join_inputs(model, batch):
    """The (cam, lidar) maps that reach `join`."""
    seen, orig = {}, model.fusion.join

    def spy(cam, lidar):
        seen["cam"], seen["lidar"] = cam, lidar
        return orig(cam, lidar)
    model.fusion.join = spy
    try:
        with torch.no_grad():
            model(batch)
    finally:
        del model.fusion.join
    return seen


@pytest.mark.parametrize("fusion", [f for f in FUSIONS if get_fusion(f).exchange is Fusion.exchange])
def test_identity_exchange_means_no_interaction_before_join(fusion):
    model = make_model(fusion).eval()
    base = make_batch(0)
    cam_changed, lid_changed = make_batch(0), make_batch(0)
    cam_changed["camera"] = torch.randint(0, 256, base["camera"].shape, dtype=torch.uint8)
    lid_changed["lidar"] = torch.rand_like(base["lidar"])
    ref, c, li = (_join_inputs(model, b) for b in (base, cam_changed, lid_changed))
    if ref["lidar"] is not None:
        assert torch.equal(ref["lidar"], c["lidar"])        # the camera never reaches the LiDAR branch
        assert not torch.equal(ref["lidar"], li["lidar"])
    if ref["cam"] is not None:
        assert torch.equal(ref["cam"], li["cam"])            # and vice versa
        assert not torch.equal(ref["cam"], c["cam"])


def test_late_is_identity_exchange():
    assert get_fusion("late").exchange is Fusion.exchange


# -- geometric index tables -----------------------------------------------------------------
QUICK = config.preset("quick")
QCAL = Calibration.from_sensor_config(QUICK.sensors)


def _geometric(cal=QCAL, cfg=QUICK):
    from fusions.backbones import RegNet
    return GeometricFusion(cam_channels=(8, 16, 32, 64), lidar_channels=(8, 16, 32, 64),
                           cam_shapes=RegNet.feature_shapes(cal.image_hw),
                           lidar_shapes=RegNet.feature_shapes(cal.bev_hw), calibration=cal,
                           camera_tokens=cfg.model.camera_tokens, lidar_tokens=cfg.model.lidar_tokens)


def _image_cell(cal, grid, pt):
    uv, depth = cal.project(np.array([pt], dtype=float))
    u, v = uv[0]
    h, w = cal.image_hw
    if depth[0] <= 0 or not (0 <= u < w and 0 <= v < h):
        return None
    return int(v / h * grid[0]) * grid[1] + int(u / w * grid[1])


def test_geometric_bev_cells_read_the_image_cells_they_project_to():
    fusion = _geometric()
    for stage in fusion.stages:
        proj, bev_grid, img_grid = stage.to_lid, stage.lid_grid, stage.cam_grid
        table = proj.table.view(-1, proj.k)
        n_img = img_grid[0] * img_grid[1]
        coarse = dataclasses.replace(QCAL, bev_hw=bev_grid)
        centres = coarse.bev_cell_centres().reshape(-1, 2)
        hits = 0
        for cell, (x, y) in enumerate(centres):
            for z in (HEIGHTS[0], HEIGHTS[-1]):
                want = _image_cell(QCAL, img_grid, (x, y, z))
                if want is not None:
                    hits += 1
                    assert want in table[cell].tolist(), (bev_grid, cell, (x, y, z), want)
            if x < 0:                                       # behind the camera: reads nothing
                assert (table[cell] == n_img).all()
        assert hits > 0


def test_geometric_table_orientation():
    """A BEV cell ahead-left reads the image's left half; ahead-right the right half."""
    fusion = _geometric()
    stage = fusion.stages[0]
    grid = stage.cam_grid
    table = stage.to_lid.table.view(-1, stage.to_lid.k)
    coarse = dataclasses.replace(QCAL, bev_hw=stage.lid_grid)
    for y, left in ((6.0, True), (-6.0, False)):
        (row, col), = coarse.ego_to_bev(np.array([[12.0, y]]))
        cells = [c for c in table[row * stage.lid_grid[1] + col].tolist() if c < grid[0] * grid[1]]
        assert cells and all(((c % grid[1]) < grid[1] / 2) == left for c in cells)


def test_unproject_inverts_project():
    pts = np.array([[10.0, 2.0, 0.0], [25.0, -6.0, 1.5], [4.0, 1.0, 0.3]])
    uv, depth = QCAL.project(pts)
    assert np.allclose(QCAL.unproject(uv, depth), pts)


def test_geometric_image_cells_read_bev_cells_on_their_ray():
    """Every BEV cell an image cell reads is crossed by the ray through that image cell's centre."""
    fusion = _geometric()
    h, w = QCAL.image_hw
    for stage in fusion.stages:
        proj, img_grid, bev_grid = stage.to_cam, stage.cam_grid, stage.lid_grid
        table = proj.table.view(-1, proj.k)
        n_bev = bev_grid[0] * bev_grid[1]
        coarse = dataclasses.replace(QCAL, bev_hw=bev_grid)
        centres = coarse.bev_cell_centres().reshape(-1, 2)
        half_diag = 0.5 * float(np.hypot(*coarse.bev_res))
        assert (table < n_bev).any()
        for cell, row in enumerate(table.tolist()):
            r, c = divmod(cell, img_grid[1])
            uv = np.array([[(c + 0.5) * w / img_grid[1], (r + 0.5) * h / img_grid[0]]] * 2)
            a, b = QCAL.unproject(uv, np.array([1.0, 100.0]))[:, :2]    # the ray, on the ground plane
            d = (b - a) / np.linalg.norm(b - a)
            for cell_b in (x for x in row if x < n_bev):
                off = centres[cell_b] - a
                assert abs(off[0] * d[1] - off[1] * d[0]) <= half_diag + 1e-6     # distance to the ray
                assert off @ d > -half_diag                                       # and in front


# -- overfitting and errors -----------------------------------------------------------------
def test_tiny_model_overfits_one_batch():
    """One fixed batch of plausible labels (waypoints on the way to the target point)."""
    model, batch = make_model("spatial"), make_batch(0, n=8)
    frac = torch.arange(1, CFG.model.n_waypoints + 1).float()[None, :, None] / CFG.model.n_waypoints
    batch["waypoints"] = batch["target_point"][:, None, :] * frac              # [8,T,2]
    steps = 100
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        loss = F.l1_loss(model(batch), batch["waypoints"])
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    assert losses[-1] <= 0.1 * losses[0], (losses[0], losses[-1])


def test_unknown_fusion_lists_known_ones():
    with pytest.raises(RegistryError, match="unknown fusion 'nope'.*late.*spatial"):
        create_fusion("nope")
    with pytest.raises(RegistryError, match="known: "):
        make_model("Spatial")


def test_duplicate_registration_fails():
    with pytest.raises(RegistryError, match="already registered"):
        @register("late")
        class Again(Fusion):
            pass


def test_register_needs_a_fusion_subclass():
    with pytest.raises(RegistryError, match="subclass"):
        register("not_a_fusion")(object)


@pytest.mark.parametrize("field,value,match", [
    ("pos_enc", "fourier", "pos_enc.*sinusoidal"),
    ("sensor_enc", "yes", "sensor_enc.*on | off"),
    ("camera_backbone", "resnet50", "unknown backbone 'resnet50'.*regnety_002"),
    ("width_mult", -1.0, "width_mult"),
    ("n_heads", 5, "divisible by n_heads"),
])
def test_bad_model_values_give_clear_errors(field, value, match):
    with pytest.raises(ValueError, match=match):
        make_model("spatial", **{field: value})


def test_wrong_sensor_size_is_reported():
    model = make_model("late")
    batch = make_batch()
    batch["camera"] = batch["camera"][..., :-8]
    with pytest.raises(ValueError, match="camera is"):
        model(batch)


def test_bad_config_type_names_the_key():
    with pytest.raises(config.ConfigError, match="model.n_layers"):
        config.preset("tiny", {"model": {"n_layers": "two"}})
    with pytest.raises(config.ConfigError, match="model.nope"):
        config.preset("tiny", {"model": {"nope": 1}})


def test_camera_is_normalised_into_channels_last():
    from fusions.model import IMAGENET_MEAN, IMAGENET_STD
    model = make_model("late")
    cam = make_batch()["camera"]
    x = model._camera({"camera": cam})
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255
    assert x.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(x, (cam.float() - mean) / std)
