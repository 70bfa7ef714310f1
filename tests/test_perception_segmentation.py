"""Segmentation accuracy on rendered (mp4-compressed) simulator frames, occlusion, absence, noise."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import DataError
from pipeline.perception import ColorSegmenter, Segmentation, make_segmenter, segment
from pipeline.perception.segmentation import restore_chroma
from builders.synthetic_scenes import SceneRenderer
from pipeline.sim.motion import pose, top_down

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from chroma_restore import restore_chroma_per_plane  # noqa: E402  (bench/, the per-plane reference)

TASKS = ("push_plate", "pan_on_plate", "close_drawer")


@pytest.fixture(scope="module")
def scenes():
    out = {}
    for task in TASKS:
        renderer = SceneRenderer(task)
        state = renderer.truth.task.sample_state(np.random.default_rng(3), "narrow")
        out[task] = (renderer, state, renderer.render(state))
    yield out
    for renderer, _, _ in out.values():
        renderer.close()


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.mark.parametrize("task", TASKS)
def test_iou_on_rendered_frames_meets_target(scenes, task):
    _, _, scene = scenes[task]
    seg = ColorSegmenter.for_task(task)
    masks = segment(scene.frames, seg)
    checked = 0
    for cam, result in masks.items():
        for i, name in enumerate(seg.objects):
            truth = scene.labels[cam] == i + 1
            if truth.sum() < 100 or truth.sum() < 0.5 * (scene.unoccluded[cam] == i + 1).sum():
                continue
            assert _iou(result.masks[i], truth) >= 0.9, (task, cam, name)
            checked += 1
    assert checked >= 3


def test_masks_are_disjoint_and_label_map_round_trips(scenes):
    _, _, scene = scenes["push_plate"]
    result = ColorSegmenter.for_task("push_plate").segment(scene.frames["cam0"])
    assert result.masks.sum(axis=0).max() <= 1
    again = Segmentation.from_label_map(result.label_map(), result.objects)
    assert np.array_equal(again.masks, result.masks) and again.present.tolist() == result.present.tolist()


def test_hand_occluding_the_plate_is_not_labelled_plate(scenes):
    renderer, state, _ = scenes["push_plate"]
    xy = state["plate_xy"]
    hand = pose([xy[0], xy[1], 0.06], top_down(0.0))  # hand hovering over the plate centre
    scene = renderer.render(state, hand_pose=hand)
    seg = ColorSegmenter.for_task("push_plate")
    for cam in scene.frames:
        truth = scene.labels[cam] == 1
        covered = (scene.unoccluded[cam] == 1) & ~truth  # plate pixels hidden by the hand
        assert covered.sum() > 50, "the hand should occlude part of the plate"
        result = seg.segment(scene.frames[cam])
        assert _iou(result.masks[0], truth) >= 0.85
        assert result.masks[0][covered].mean() < 0.1


def test_absent_object_gives_empty_mask_and_flag(scenes):
    renderer, state, _ = scenes["push_plate"]
    scene = renderer.render(state, hide=("plate",))
    result = ColorSegmenter.for_task("push_plate").segment(scene.frames["cam0"])
    assert result.present.tolist() == [False, True, True]
    assert not result.masks[0].any()
    black = ColorSegmenter.for_task("push_plate").segment(np.zeros((48, 64, 3), np.uint8))
    assert not black.present.any() and black.masks.shape == (3, 48, 64)


def test_camera_noise_keeps_large_objects(scenes):
    _, _, scene = scenes["pan_on_plate"]
    rng = np.random.default_rng(0)
    noisy = np.clip(scene.frames["cam1"] + rng.normal(0, 6, scene.frames["cam1"].shape), 0, 255).astype(np.uint8)
    result = ColorSegmenter.for_task("pan_on_plate").segment(noisy)
    for i in range(2):
        assert _iou(result.masks[i], scene.labels["cam1"] == i + 1) >= 0.85


def test_segmenter_is_deterministic_and_rejects_bad_frames(scenes):
    _, _, scene = scenes["close_drawer"]
    seg = make_segmenter("close_drawer")
    a, b = seg.segment(scene.frames["cam0"]), seg.segment(scene.frames["cam0"].copy())
    assert np.array_equal(a.masks, b.masks)
    with pytest.raises(DataError):
        seg.segment(scene.frames["cam0"].astype(np.float32))
    with pytest.raises(ValueError):
        make_segmenter("close_drawer", "nope")


@pytest.mark.parametrize("radius, eps", [(1, 50.0), (2, 20.0)])
def test_restore_chroma_is_the_guided_filter_of_each_chroma_plane(scenes, radius, eps):
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), scenes["push_plate"][2].frames["cam0"]]
    smooth = np.zeros((48, 64, 3), np.uint8)
    smooth[:, 32:] = (200, 40, 30)  # a colour edge, chroma blurred as 4:2:0 would
    smooth = cv2.GaussianBlur(smooth, (5, 5), 0)
    frames.append(smooth)
    for rgb in frames:
        expected = restore_chroma_per_plane(rgb, radius, eps)
        out = restore_chroma(rgb, radius, eps)
        assert out.dtype == np.uint8 and out.shape == rgb.shape
        assert np.array_equal(out, expected)
    assert not np.array_equal(restore_chroma(smooth, radius, eps), smooth)  # the edge is re-sharpened
