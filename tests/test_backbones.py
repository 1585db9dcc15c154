"""RegNetY: the generator reproduces the published models."""

import pytest
import torch

from fusions.backbones import REFERENCE_PARAMS, REGNETY, STEMS, RegNet, create_backbone, stage_specs

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("name", ["regnety_002", "regnety_004", "regnety_008", "regnety_016", "regnety_032"])
def test_parameter_count_matches_reference_without_classifier(name):
    net = create_backbone(name, 3)
    classifier = net.widths[-1] * 1000 + 1000            # the 1000-class head timm / pycls count
    assert sum(p.numel() for p in net.parameters()) == REFERENCE_PARAMS[name] - classifier


def test_published_widths_and_depths():
    assert stage_specs(REGNETY["regnety_002"]) == [(24, 1, 8), (56, 1, 8), (152, 4, 8), (368, 7, 8)]
    assert stage_specs(REGNETY["regnety_032"]) == [(72, 2, 24), (216, 5, 24), (576, 13, 24), (1512, 1, 24)]


@pytest.mark.parametrize("stem", STEMS)
def test_four_stage_outputs_and_shapes(stem):
    net = create_backbone("regnety_002", 2, width_mult=0.5, stem=stem)
    feats = net(torch.rand(2, 2, 64, 96))
    assert [f.shape[1] for f in feats] == list(net.widths)
    assert [tuple(f.shape[-2:]) for f in feats] == net.feature_shapes((64, 96), stem)
    assert [tuple(f.shape[-2:]) for f in feats] == [(16, 24), (8, 12), (4, 6), (2, 3)]


@pytest.mark.parametrize(("stem", "hw"), [("regnet", (50, 70)), ("regnet", (33, 129)), ("patch4", (48, 192)),
                                          ("patch4", (36, 100))])
def test_feature_shapes_match_forward(stem, hw):
    net = create_backbone("regnety_002", 3, width_mult=0.25, stem=stem).eval()
    feats = net(torch.rand(1, 3, *hw))
    assert [tuple(f.shape[-2:]) for f in feats] == net.feature_shapes(hw, stem)


def test_patch4_refuses_sizes_it_would_crop():
    with pytest.raises(ValueError, match="divisible by 4, got 50x70"):
        RegNet.feature_shapes((50, 70), "patch4")


def test_patch4_stem_has_nothing_at_stride_2():
    net = create_backbone("regnety_002", 3, width_mult=0.375, stem="patch4")
    sizes = []
    net.stem.register_forward_hook(lambda m, i, o: sizes.append(o.shape[-2:]))
    net(torch.rand(1, 3, 48, 192))
    assert tuple(sizes[0]) == (12, 48)                   # stride 4 straight from the stem


def test_unknown_stem_lists_known():
    with pytest.raises(ValueError, match="unknown stem 'conv7'.*regnet.*patch4"):
        create_backbone("regnety_002", stem="conv7")


def test_width_mult_keeps_group_widths_valid():
    for name in REGNETY:
        for wm in (0.25, 0.5, 0.75):
            for w, _, g in stage_specs(REGNETY[name], wm):
                assert w % g == 0 and w >= g


def test_unknown_backbone_lists_known():
    with pytest.raises(ValueError, match="unknown backbone 'regnety_999'.*regnety_002"):
        create_backbone("regnety_999")
