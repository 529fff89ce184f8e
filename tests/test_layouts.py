"""Keypoint layouts, official maps, sub-keypoints, and the left/right convention."""

import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.layouts import LAYOUTS, get_layout, layout_names
from bodymodels.official_maps import SMAL_MAPS, SMPL_MAPS
from bodymodels.resolve import resolve_model_path
from bodymodels.subkeypoints import subkeypoint_names, subkeypoint_pairs


def test_layout_sizes_match_datasets():
    sizes = {
        "coco17": 17,
        "mpii16": 16,
        "lsp14": 14,
        "h36m17": 17,
        "body25": 25,
        "stanford_extra24": 24,
        "animal_pose20": 20,
        "ap10k17": 17,
    }
    assert {n: lay.num_keypoints for n, lay in LAYOUTS.items()} == sizes
    assert set(layout_names("human")) == {"coco17", "mpii16", "lsp14", "h36m17", "body25"}


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_flip_pairs_are_left_right_partners(name):
    lay = get_layout(name)
    perm = lay.flip_permutation()
    assert sorted(perm) == list(range(lay.num_keypoints))
    for a, b in lay.flip_pairs:
        na, nb = lay.names[a], lay.names[b]
        assert "left" in na.lower() or na.startswith("L_"), na
        assert na.replace("left", "right") == nb
    # every left keypoint has a partner
    lefts = [n for n in lay.names if n.startswith("left")]
    assert len(lefts) == len(lay.flip_pairs)
    for a, b in lay.skeleton:
        assert 0 <= a < lay.num_keypoints and 0 <= b < lay.num_keypoints


def test_stanford_extra_order_matches_definitions_csv():
    from tests.conftest import shared_path

    csv = shared_path("data", "stanford_extra_sample", "keypoint_definitions.csv").read_text()
    rows = [r.split(",") for r in csv.strip().splitlines()[1:]]
    lay = get_layout("stanford_extra24")
    for (idx, label, *_), name in zip(rows, lay.names, strict=True):
        side = (
            "left"
            if label.lower().startswith("left")
            else "right"
            if label.lower().startswith("right")
            else None
        )
        if side:
            assert name.startswith(side), (idx, label, name)
        for word, key in (
            ("paw", "paw"),
            ("middle", "knee"),
            ("top", "top"),
            ("tip", "tip"),
            ("Nose", "nose"),
            ("Chin", "chin"),
            ("Withers", "withers"),
        ):
            if word in label:
                assert key in name, (label, name)


def test_animal_pose_alias_matches_mmpose_names():
    import json

    from tests.conftest import shared_path

    cat = json.loads(
        shared_path("data", "mmpose_samples", "animalpose", "test_animalpose.json").read_text()
    )
    assert tuple(cat["categories"][0]["keypoints"]) in get_layout("animal_pose20").aliases


def test_official_maps_cover_every_keypoint():
    for lay, m in {**SMPL_MAPS, **SMAL_MAPS}.items():
        assert set(m) == set(get_layout(lay).names)


def test_subkeypoint_settings_sizes_and_semantics():
    assert [len(subkeypoint_names(s)) for s in (0, 6, 10, 15)] == [0, 6, 10, 15]
    p = subkeypoint_pairs(10, "stanford_extra24", "coco17")
    se, coco = get_layout("stanford_extra24"), get_layout("coco17")
    pairs = {
        se.names[s]: coco.names[t] for s, t in zip(p.source_index, p.target_index, strict=True)
    }
    assert pairs["left_front_paw"] == "left_wrist"
    assert pairs["right_rear_top"] == "right_hip"
    assert pairs["left_eye"] == "left_eye"
    back = subkeypoint_pairs(15, "coco17", "animal_pose20")
    assert len(back) == 15
    assert len(subkeypoint_pairs(10, "mpii16", "ap10k17")) == 8  # MPII has no eyes
    with pytest.raises(ValueError):
        subkeypoint_names(7)


BUILTINS = ["builtin_human", "builtin_quadruped"]


@pytest.mark.parametrize("spec", BUILTINS)
def test_left_keypoints_lie_on_the_left_in_rest_pose(spec):
    """The pinned convention: subject's left = +X in the rest pose, for every layout."""
    if not resolve_model_path(spec).is_file():
        pytest.skip(f"{spec} model file not built yet")
    model = BodyModel(load_model(spec), dtype=torch.float64)
    out = model(batch_size=1)
    for layout in model.layouts:
        lay = get_layout(layout)
        kp = out.keypoints(layout)[0]
        defined = model.keypoint_defined(layout)
        for a, b in lay.flip_pairs:
            if defined[a] and defined[b]:
                assert kp[a, 0] > kp[b, 0], (spec, layout, lay.names[a])
