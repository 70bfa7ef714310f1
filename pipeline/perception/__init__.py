"""Perception: object segmentation and embodiment-agnostic observations (docs/perception.md).

    seg = make_segmenter("push_plate")                      # ColorSegmenter, no weights
    masks = segment({"cam0": rgb0, "cam1": rgb1}, seg)      # {camera: Segmentation}
    state = object_state(masks, rig)                        # triangulated object keypoints
    img = masked_image(masks["cam0"], (ee_pos, ee_quat), gripper_width, rig, "cam0")
"""

from pipeline.perception.observations import (IMAGE_SIZE, ObjectState, ee_keypoints, mask_centroids, masked_image,
                                              object_state)
from pipeline.perception.segmentation import (ColorSegmenter, ColorSegmenterConfig, Segmentation, Segmenter,
                                              make_segmenter, segment)
from pipeline.sim.palette import TaskPalette, task_palette

__all__ = ["IMAGE_SIZE", "ObjectState", "ee_keypoints", "mask_centroids", "masked_image", "object_state",
           "TaskPalette", "task_palette", "ColorSegmenter", "ColorSegmenterConfig", "Segmentation", "Segmenter",
           "make_segmenter", "segment"]
