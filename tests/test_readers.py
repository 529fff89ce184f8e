"""Annotation readers: real samples from ../shared, synthetic files, and every bad-input case."""

from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from bodymodels.layouts import get_layout
from fitting.readers import (
    PIXEL_INDEX_OFFSET,
    AnnotationError,
    ImageCheckError,
    Instance,
    detect_format,
    read_annotations,
    recognise_layout,
    rle_counts_from_string,
)
from tests.conftest import shared_path

SE_FILE = ("data", "stanford_extra_sample", "StanfordExtra_sample_dev.json")
COCO_FILE = ("data", "mmpose_samples", "coco", "test_coco.json")
MPII_FILE = ("data", "mmpose_samples", "mpii", "test_mpii.json")
AP_FILE = ("data", "mmpose_samples", "animalpose", "test_animalpose.json")


def _write(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def _expect_error(path: Path, where: str, fragment: str, **kw) -> AnnotationError:
    """Reading ``path`` raises an error naming the file, ``where`` and ``fragment``; collecting
    returns the same failure."""
    with pytest.raises(AnnotationError) as info:
        read_annotations(path, **kw)
    msg = str(info.value)
    assert path.name in msg and where in msg and fragment in msg, msg
    _, failures = read_annotations(path, errors="collect", **kw)
    assert any(where in str(f) and fragment in f.reason for f in failures), failures
    return info.value


# --------------------------------------------------------------------------------------------
# Real samples
# --------------------------------------------------------------------------------------------
def test_stanford_extra_sample():
    path = shared_path(*SE_FILE)
    raw = json.loads(path.read_text())
    insts = read_annotations(path)
    assert len(insts) == len(raw) == 12
    assert len({i.id for i in insts}) == 12
    first = insts[0]
    assert first.id == "n02087394_10591_0"
    assert (first.layout, first.body_class, first.family) == (
        "stanford_extra24",
        "quadruped",
        "dog",
    )
    assert first.meta["breed"] == "Rhodesian_ridgeback"
    # joint 0 is stored as (258.5, 277.0), visible; pixel indices -> image frame (+0.5)
    assert raw[0]["joints"][0] == [258.5, 277.0, 1.0]
    np.testing.assert_allclose(first.keypoints[0], [259.0, 277.5])
    assert first.confidence[0] == 1.0
    assert np.all(first.confidence[20:] == 0)  # Animal-Pose-only slots are unlabelled
    assert first.image_size == (296, 360)
    assert first.bbox == (7.0, 13.0, 349.0, 279.0)
    assert first.image_path.is_file()
    assert first.check_image() == (296, 360)
    mask = first.load_mask()
    assert mask.shape == (296, 360) and mask.dtype == bool
    x, y, w, h = (int(v) for v in first.bbox)
    assert 0.3 * w * h < mask.sum() < 0.95 * w * h  # 31787 px of a 97371 px box
    assert mask.sum() == first.mask.area()
    assert not mask[:y].any() and not mask[y + h :].any()
    assert not mask[:, :x].any() and not mask[:, x + w :].any()
    # record 1 has a joint flagged invisible with nonzero coordinates: unlabelled
    rec1 = np.array(raw[1]["joints"])
    hidden = np.flatnonzero((rec1[:, 2] == 0) & (np.abs(rec1[:, :2]).sum(1) > 0))
    assert hidden.size and np.all(insts[1].confidence[hidden] == 0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools on numpy 2
def test_stanford_extra_rle_counts_match_pycocotools():
    raw = json.loads(shared_path(*SE_FILE).read_text())
    for rec in raw:
        h, w = rec["img_height"], rec["img_width"]
        runs = rle_counts_from_string(rec["seg"])
        assert sum(runs) == h * w
        flat = np.repeat(np.arange(len(runs)) % 2, runs).astype(bool)
        ref = mask_utils.decode({"size": [h, w], "counts": rec["seg"].encode()})
        np.testing.assert_array_equal(flat.reshape(w, h).T, ref.astype(bool))


def test_coco_people_sample():
    path = shared_path(*COCO_FILE)
    raw = json.loads(path.read_text())
    insts = read_annotations(path)
    assert len(insts) == 14
    assert all(i.layout == "coco17" and i.num_keypoints == 17 for i in insts)
    assert all(i.body_class == "human" and i.family is None for i in insts)
    ann = raw["annotations"][0]
    first = insts[0]
    assert first.id == f"000000000785_{ann['id']}"
    kp = np.array(ann["keypoints"], float).reshape(17, 3)
    np.testing.assert_allclose(first.keypoints[kp[:, 2] > 0], kp[kp[:, 2] > 0, :2] + 0.5)
    assert first.mask.kind == "polygon"
    mask = first.load_mask()
    assert mask.shape == (425, 640)
    assert abs(mask.sum() - ann["area"]) < 0.02 * ann["area"]
    ys, xs = np.nonzero(mask)
    bx, by, bw, bh = first.bbox
    assert bx - 1 <= xs.min() and xs.max() <= bx + bw + 1
    assert by - 1 <= ys.min() and ys.max() <= by + bh + 1
    # visibility 1 (labelled, occluded) is labelled and flagged occluded; 0 is unlabelled
    for inst, a in zip(insts, raw["annotations"], strict=True):
        v = np.array(a["keypoints"][2::3])
        np.testing.assert_array_equal(inst.confidence, (v > 0).astype(float))
        np.testing.assert_array_equal(inst.occluded, v == 1)
    assert any(i.occluded.any() for i in insts)


def test_mpii_sample():
    path = shared_path(*MPII_FILE)
    raw = json.loads(path.read_text())
    insts = read_annotations(path)
    assert detect_format(raw) == "mpii"
    assert len(insts) == 5 and all(i.layout == "mpii16" for i in insts)
    first = insts[0]
    assert first.id == "005808361_0" and first.image_path.is_file()
    # MATLAB 1-based pixel indices: (804, 711) -> image frame (803.5, 710.5)
    np.testing.assert_allclose(first.keypoints[0], [803.5, 710.5])
    third = insts[2]  # joints 0 and 5 unlabelled ([-1, -1], joints_vis 0)
    assert third.confidence[0] == 0 and third.confidence[5] == 0
    assert third.num_labelled == 14
    assert third.image_size is None and third.meta["bbox_source"] == "keypoints"
    h, w = first.check_image()
    sized = first.with_image_size((h, w))
    assert sized.image_size == (h, w) and sized.num_labelled == first.num_labelled


def test_animal_pose_sample_families():
    insts = read_annotations(shared_path(*AP_FILE))
    assert [i.family for i in insts] == ["cat", "horse"]
    assert all(i.layout == "animal_pose20" and i.body_class == "quadruped" for i in insts)
    assert insts[1].meta["category"] == "cat"  # mmpose's sample labels the horse 'cat'
    assert insts[1].meta["class_source"] == "image path"


# --------------------------------------------------------------------------------------------
# Synthetic files
# --------------------------------------------------------------------------------------------
def _body25_flat(rng, n_detected=25):
    xyc = np.zeros((25, 3))
    xyc[:n_detected, 0] = rng.uniform(10, 90, n_detected)
    xyc[:n_detected, 1] = rng.uniform(5, 60, n_detected)
    xyc[:n_detected, 2] = rng.uniform(0.2, 0.99, n_detected)
    return xyc


def test_openpose_synthetic(tmp_path):
    rng = np.random.default_rng(0)
    a, b = _body25_flat(rng), _body25_flat(rng, n_detected=20)
    a[3, 2] = 1.02  # OpenPose scores can exceed 1 slightly
    path = _write(
        tmp_path / "clip_000001_keypoints.json",
        {"version": 1.3, "people": [
            {"person_id": [-1], "pose_keypoints_2d": a.ravel().tolist()},
            {"person_id": [-1], "pose_keypoints_2d": b.ravel().tolist()},
        ]},
    )  # fmt: skip
    cv2.imwrite(str(tmp_path / "clip_000001.png"), np.zeros((64, 96, 3), np.uint8))
    insts = read_annotations(path)
    assert [i.id for i in insts] == ["clip_000001_0", "clip_000001_1"]
    assert insts[0].image_path == tmp_path / "clip_000001.png"
    assert insts[0].layout == "body25" and insts[0].body_class == "human"
    np.testing.assert_allclose(insts[0].keypoints, a[:, :2] + PIXEL_INDEX_OFFSET)
    assert insts[0].confidence[3] == 1.0
    np.testing.assert_allclose(np.delete(insts[0].confidence, 3), np.delete(a[:, 2], 3))
    assert insts[1].num_labelled == 20 and np.all(insts[1].keypoints[20:] == 0)
    x, y, w, h = insts[1].bbox
    pts = b[:20, :2] + 0.5
    np.testing.assert_allclose([x, y, x + w, y + h], [*pts.min(0), *pts.max(0)])
    assert insts[0].check_image() == (64, 96)
    # a folder of OpenPose files with one broken file: collect keeps the others
    _write(tmp_path / "clip_000002_keypoints.json", {"people": [{"pose_keypoints_2d": []}]})
    (tmp_path / "clip_000003_keypoints.json").write_text("{not json")
    insts, failures = read_annotations(tmp_path, errors="collect")
    assert len(insts) == 2
    reasons = {f.source.file.name: f.reason for f in failures}
    assert "invalid JSON" in reasons["clip_000003_keypoints.json"]
    assert "empty" in reasons["clip_000002_keypoints.json"]


def test_simple_json_synthetic(tmp_path, caplog):
    h, w = 40, 60
    truth = np.zeros((h, w), bool)
    truth[10:30, 15:45] = True
    rle = mask_utils.encode(np.asfortranarray(truth.astype(np.uint8)))
    cv2.imwrite(str(tmp_path / "m.png"), truth.astype(np.uint8) * 255)
    lay = get_layout("stanford_extra24")
    kps = [[20.0 + k, 15.0, 1.0] for k in range(lay.num_keypoints)]
    kps[5] = [70.0, 15.0, 1.0]  # outside the 60 px wide image
    kps[6] = [None, None, 0.0]  # unlabelled
    kps[7] = [21.0, 16.0, 0.5]
    data = {
        "format": "demr-annotations/1", "image": "a.jpg", "width": w, "height": h,
        "layout": "stanford_extra24",
        "instances": [
            {"id": "mine", "class": "zebra", "keypoints": kps,
             "mask": {"size": [h, w], "counts": rle["counts"].decode()}},
            {"class": "Canidae", "keypoints": kps, "mask": "m.png", "bbox": [15, 10, 30, 20]},
            {"class": "giraffe", "keypoints": kps,
             "mask": [[15, 10, 45, 10, 45, 30, 15, 30]]},
            {"layout": "coco17", "class": "person", "keypoints": [[5, 5]] * 17},
        ],
    }  # fmt: skip
    path = _write(tmp_path / "a.json", data)
    with caplog.at_level(logging.WARNING, logger="fitting.readers"):
        insts = read_annotations(path)
    assert detect_format(data) == "simple"
    assert [i.id for i in insts] == ["mine", "a_1", "a_2", "a_3"]
    assert [i.family for i in insts] == ["horse", "dog", "dog", None]
    assert "giraffe" in caplog.text and "default family" in caplog.text
    first = insts[0]
    assert first.confidence[5] == 0 and any("keypoint 5" in n for n in first.notes)
    assert first.confidence[6] == 0 and first.confidence[7] == 0.5
    np.testing.assert_allclose(first.keypoints[7], [21.5, 16.5])
    for inst in insts[:3]:
        np.testing.assert_array_equal(inst.load_mask(), truth)
    assert insts[0].bbox == (15.0, 10.0, 30.0, 20.0)  # from the RLE
    assert insts[3].layout == "coco17" and np.all(insts[3].confidence == 1)
    # the caller maps the unknown species, or forbids the fallback
    mapped = read_annotations(path, family_map={"giraffe": "horse"})
    assert mapped[2].family == "horse"
    _expect_error(path, "instances[2]", "giraffe", default_family=None)
    # a list of image objects in one file; "image_frame" coordinates are not shifted
    data2 = [dict(data, coordinates="image_frame", instances=data["instances"][3:])]
    insts2 = read_annotations(_write(tmp_path / "list.json", data2))
    np.testing.assert_allclose(insts2[0].keypoints, 5.0)


def test_coco_layout_recognition_and_families(tmp_path):
    names_ap10k = list(get_layout("ap10k17").aliases[0])
    names_h36m = list(get_layout("h36m17").aliases[0])
    assert recognise_layout([n.upper() for n in names_ap10k]).name == "ap10k17"
    assert recognise_layout(names_h36m).name == "h36m17"
    assert recognise_layout(list(get_layout("coco17").names)).name == "coco17"
    assert recognise_layout(["a", "b"]) is None
    kp17 = [10.0, 10.0, 2.0] * 17
    cats = [
        {"id": 1, "name": "antelope", "supercategory": "Bovidae", "keypoints": names_ap10k},
        {"id": 2, "name": "arctic fox", "supercategory": "Canidae", "keypoints": names_ap10k},
        {"id": 3, "name": "zebra", "supercategory": "Equidae", "keypoints": names_ap10k},
        {"id": 4, "name": "sheep", "supercategory": "animal", "keypoints": names_ap10k},
        {"id": 5, "name": "snow leopard", "supercategory": "Felidae", "keypoints": names_ap10k},
        {"id": 6, "name": "human", "supercategory": "person", "keypoints": names_h36m},
        {"id": 7, "name": "thing", "keypoints": [f"p{k}" for k in range(17)]},
    ]
    anns = [{"id": 100 + c, "image_id": 1, "category_id": c, "keypoints": kp17,
             "bbox": [0, 0, 50, 50]} for c in range(1, 7)]  # fmt: skip
    data = {"images": [{"id": 1, "file_name": "x.jpg", "height": 60, "width": 80}],
            "annotations": anns, "categories": cats}  # fmt: skip
    insts = read_annotations(_write(tmp_path / "ap.json", data))
    assert [i.layout for i in insts] == ["ap10k17"] * 5 + ["h36m17"]
    assert [i.family for i in insts] == ["cow", "dog", "horse", "cow", "cat", None]
    # names matching no layout: an explicit layout applies, else an error listing layouts
    data["annotations"] = [{"id": 7, "image_id": 1, "category_id": 7, "keypoints": kp17}]
    path = _write(tmp_path / "unknown.json", data)
    err = _expect_error(path, "annotations[0]", "match no known layout")
    assert "coco17" in str(err) and "stanford_extra24" in str(err)
    got = read_annotations(path, layout="coco17")
    assert got[0].layout == "coco17" and got[0].bbox == (10.5, 10.5, 0.0, 0.0)
    # a layout= that contradicts recognised names is refused
    data["annotations"] = anns[:1]
    path = _write(tmp_path / "clash.json", data)
    _expect_error(path, "annotations[0]", "but layout='h36m17'", layout="h36m17")


def test_class_override(tmp_path):
    path = shared_path(*SE_FILE)
    assert {i.family for i in read_annotations(path, class_override="Equidae")} == {"horse"}
    _expect_error(path, "record 0", "does not match the keypoint layout", class_override="human")
    with pytest.raises(ValueError, match="not a known class"):
        read_annotations(path, class_override="spaceship")


def test_instance_record_behaviour(tmp_path):
    path = _write(
        tmp_path / "b.json",
        {"image": "missing.jpg", "layout": "coco17",
         "instances": [{"keypoints": [[5, 5, 1]] * 16 + [[500, 5, 1]]}]},
    )  # fmt: skip
    (inst,) = read_annotations(path)
    assert isinstance(inst, Instance)
    with pytest.raises(ValueError):
        inst.keypoints[0, 0] = 1.0  # read-only
    with pytest.raises(ImageCheckError, match=r"missing\.jpg.*not found") as info:
        inst.check_image()
    assert "b.json" in str(info.value) and "instances[0]" in str(info.value)
    marked = inst.with_image_size((20, 30))  # keypoint 16 at x=500.5 is outside
    assert inst.confidence[16] == 1 and marked.confidence[16] == 0
    assert marked.notes and "keypoint 16 (right_ankle)" in marked.notes[0]
    np.testing.assert_allclose(marked.keypoints_xyc()[0], [5.5, 5.5, 1.0])
    # wrong image size is reported by check_image
    cv2.imwrite(str(tmp_path / "missing.jpg"), np.zeros((8, 9, 3), np.uint8))
    with pytest.raises(ImageCheckError, match="8x9"):
        marked.check_image()
    # masks travel to worker processes
    data = {"image": "c.jpg", "width": 4, "height": 3, "layout": "coco17",
            "instances": [{"keypoints": [[1, 1, 1]] * 17,
                           "mask": {"size": [3, 4], "counts": [2, 3, 7]}}]}  # fmt: skip
    (inst,) = read_annotations(_write(tmp_path / "c.json", data))
    clone = pickle.loads(pickle.dumps(inst))
    np.testing.assert_array_equal(clone.load_mask(), inst.load_mask())
    assert inst.load_mask().sum() == 3


def test_rle_string_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(5):
        m = rng.random((23, 31)) < rng.uniform(0.05, 0.95)
        rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        runs = rle_counts_from_string(rle["counts"])
        flat = np.repeat(np.arange(len(runs)) % 2, runs).astype(bool)
        np.testing.assert_array_equal(flat.reshape(31, 23).T, m)


# --------------------------------------------------------------------------------------------
# Bad input: every case names the file and the record
# --------------------------------------------------------------------------------------------
def _se_record(**changes):
    joints = [[10.0 + k, 20.0, 1.0] for k in range(20)] + [[0.0, 0.0, 0.0]] * 4
    rec = {"img_path": "n1-breed/n1_1.jpg", "img_width": 100, "img_height": 80,
           "joints": joints, "img_bbox": [1, 2, 50, 40]}  # fmt: skip
    rec.update(changes)
    return rec


def _coco(ann_changes, seg=None, drop=()):
    ann = {"id": 5, "image_id": 1, "category_id": 1, "keypoints": [10.0, 10.0, 2.0] * 17,
           "bbox": [0, 0, 20, 20]}  # fmt: skip
    good = dict(ann, id=4)
    if seg is not None:
        ann["segmentation"] = seg
    ann.update(ann_changes)
    for key in drop:
        del ann[key]
    return {"images": [{"id": 1, "file_name": "p.jpg", "height": 30, "width": 40}],
            "categories": [{"id": 1, "name": "person",
                            "keypoints": list(get_layout("coco17").names)}],
            "annotations": [good, ann]}  # fmt: skip


def _simple(instance):
    good = {"keypoints": [[1, 1, 1]] * 17}
    return {"image": "s.jpg", "width": 40, "height": 30, "layout": "coco17",
            "instances": [good, good, instance]}  # fmt: skip


BAD_CASES = {
    # name: (file content, where, message fragment)
    "se_wrong_count": (
        [_se_record(), _se_record(joints=[[1.0, 1.0, 1.0]] * 20)],
        "record 1", "has 20 keypoints but layout 'stanford_extra24' has 24",
    ),
    "se_non_numeric": (
        [_se_record(), _se_record(joints=[["abc", 1.0, 1.0]] + _se_record()["joints"][1:])],
        "record 1", "non-numeric value 'abc'",
    ),
    "se_missing_field": ([_se_record(), {"img_path": "x.jpg"}], "record 1",
                         "missing required field 'joints'"),
    "se_corrupt_rle": ([_se_record(), _se_record(seg="h\\28n87J3M3M")], "record 1", "corrupt RLE"),
    "se_bad_rle_char": ([_se_record(), _se_record(seg="ab{c")], "record 1", "corrupt RLE"),
    "coco_wrong_count": (_coco({"keypoints": [1.0, 1.0, 2.0] * 16}), "annotations[1]",
                         "has 16 keypoints but layout 'coco17' has 17"),
    "coco_nan": (_coco({"keypoints": [float("nan"), 1.0, 2.0] + [1.0, 1.0, 2.0] * 16}),
                 "annotations[1]", "NaN"),
    "coco_bad_visibility": (_coco({"keypoints": [1.0, 1.0, 3.0] * 17}), "annotations[1]",
                            "visibility 3 is"),
    "coco_missing_image_id": (_coco({"image_id": 99}), "annotations[1]", "image_id 99"),
    "coco_missing_keypoints": (_coco({}, drop=("keypoints",)), "annotations[1]",
                               "missing required field 'keypoints'"),
    "coco_odd_polygon": (_coco({}, seg=[[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]]), "annotations[1]",
                         "corrupt polygon 0"),
    "coco_short_polygon": (_coco({}, seg=[[1.0, 2.0, 3.0, 4.0]]), "annotations[1]",
                           "corrupt polygon 0"),
    "coco_polygon_text": (_coco({}, seg=[[1.0, 2.0, "x", 4.0, 5.0, 6.0]]), "annotations[1]",
                          "corrupt polygon 0"),
    "coco_rle_total": (_coco({}, seg={"size": [30, 40], "counts": [5, 5]}), "annotations[1]",
                       "add up to 10 pixels"),
    "coco_rle_size": (_coco({}, seg={"size": [31, 40], "counts": [1240]}), "annotations[1]",
                      "differs from the image size"),
    "simple_unknown_layout": (_simple({"layout": "coco18", "keypoints": [[1, 1]] * 18}),
                              "instances[2]", "unknown keypoint layout 'coco18'"),
    "simple_wrong_count": (_simple({"keypoints": [[1, 1, 1]] * 16}), "instances[2]",
                           "has 16 keypoints"),
    "simple_nan": (_simple({"keypoints": [[float("nan"), 1, 1]] + [[1, 1, 1]] * 16}),
                   "instances[2]", "NaN"),
    "simple_bad_confidence": (_simple({"keypoints": [[1, 1, 2]] * 17}), "instances[2]",
                              "not in [0, 1]"),
    "simple_missing_keypoints": (_simple({"bbox": [1, 1, 2, 2]}), "instances[2]",
                                 "missing required field 'keypoints'"),
    "simple_bad_bbox": (_simple({"keypoints": [[1, 1, 1]] * 17, "bbox": [1, 2, -3, 4]}),
                        "instances[2]", "w, h >= 0"),
    "simple_bad_mask": (_simple({"keypoints": [[1, 1, 1]] * 17, "mask": {"counts": "abc"}}),
                        "instances[2]", "'size' and 'counts'"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_names_file_and_record(tmp_path, case):
    content, where, fragment = BAD_CASES[case]
    path = _write(tmp_path / f"{case}.json", content)
    _expect_error(path, where, fragment)
    # the good records survive in collect mode
    insts, failures = read_annotations(path, errors="collect")
    assert len(failures) == 1 and failures[0].source.file == path
    assert len(insts) >= 1
    source, reason = failures[0]  # (source, reason) pairs
    assert fragment in reason


def test_bad_files(tmp_path):
    path = _write(tmp_path / "odd.json", {"hello": 1})
    with pytest.raises(AnnotationError, match=r"odd\.json.*unrecognised annotation format"):
        read_annotations(path)
    with pytest.raises(AnnotationError, match="not found"):
        read_annotations(tmp_path / "nope.json")
    with pytest.raises(AnnotationError, match="known layouts: .*coco17"):
        read_annotations(path, layout="nolayout")
    # duplicate ids (the same image twice in a StanfordExtra list)
    dup = _write(tmp_path / "dup.json", [_se_record(), _se_record()])
    assert [i.id for i in read_annotations(dup)] == ["n1_1_0", "n1_1_1"]
    dup = _write(
        tmp_path / "dup2.json",
        _simple({"id": "x", "keypoints": [[1, 1, 1]] * 17})
        | {"instances": [{"id": "x", "keypoints": [[1, 1, 1]] * 17}] * 2},
    )
    _expect_error(dup, "instances[1]", "duplicate instance id 'x'")
