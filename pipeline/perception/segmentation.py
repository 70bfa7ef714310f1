"""Object segmentation: frames in, one mask per task object out.

The default `ColorSegmenter` needs no weights. Each pixel is given to the colour class whose albedo
line (all shades `s * albedo`, s >= 0, so diffuse shading and the white lights keep it on the line)
passes closest to it in RGB (a 64^3 lookup table over colour bins answers
most pixels; bins that straddle a class boundary are computed exactly). Before that, the chroma planes are restored with a guided filter that
uses the full-resolution luma as its guide: MP4 (4:2:0) keeps chroma at half resolution, which
smears object colour one pixel into the table; the filter re-aligns chroma edges with luma edges
(fork IoU 0.85 -> 0.93 on cam0 in the simulator's videos). Classes are the task objects' geom colours plus the scene's background
surfaces (table, white robot, grey fingers, floor, skin), so the arm and the hand compete for their own
pixels instead of leaking into an object. Then, per object: dark pixels (unlit or black background)
are dropped, a 3x3 closing fills specular pinholes and compression speckle, and connected components
smaller than `min_area` are removed. Masks are disjoint. An object with no surviving pixels gets an
empty mask and `present=False`. Objects with a coloured part (palette.PART_GEOMS: the pan's and the
mug's handle, the bottle's cap) also get the part's pixels inside their mask (`Segmentation.parts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Protocol, Sequence, runtime_checkable

import cv2
import numpy as np
import torch
from PIL import Image

from pipeline.errors import DataError
from pipeline.sim.palette import TaskPalette, task_palette
from pipeline.sim.tasks import get_task


AMBIGUOUS = 255  # lookup-table entry: classify the pixel exactly
PART_LABEL = 100  # class id PART_LABEL + i: a pixel of object i's coloured part (palette.ObjectInfo.part)


@dataclass
class Segmentation:
    """Masks of one frame: `masks[i]` is task object `objects[i]`."""
    objects: tuple[str, ...]
    masks: np.ndarray  # (n_objects, H, W) bool, disjoint
    present: np.ndarray  # (n_objects,) bool: False = empty mask (absent or fully occluded)
    task: str | None = None  # lets object_state look up per-object geometry (palette)
    # (n_objects, H, W) bool: the pixels of each object's coloured part (palette.ObjectInfo.part), a
    # subset of its mask; all False for objects without one. None: the segmenter finds no parts.
    parts: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.masks.shape[1:])

    def label_map(self) -> np.ndarray:
        """(H, W) uint8: 0 background, i for objects[i-1] (the truth masks' convention)."""
        out = np.zeros(self.shape, dtype=np.uint8)
        for i, m in enumerate(self.masks, start=1):
            out[m] = i
        return out

    def mask(self, name: str) -> np.ndarray:
        return self.masks[self.objects.index(name)]

    @classmethod
    def from_label_map(cls, labels: np.ndarray, objects: Sequence[str]) -> "Segmentation":
        masks = np.stack([labels == i for i in range(1, len(objects) + 1)]) if objects else \
            np.zeros((0, *labels.shape), dtype=bool)
        return cls(tuple(objects), masks, masks.reshape(len(objects), -1).any(axis=1))


@runtime_checkable
class Segmenter(Protocol):
    objects: tuple[str, ...]

    def segment(self, rgb: np.ndarray) -> Segmentation:
        """(H, W, 3) uint8 RGB -> masks for `objects`."""


@dataclass(frozen=True)
class ColorSegmenterConfig:
    min_brightness: float = 45.0  # R+G+B below this is background (unlit, black sky)
    min_area_fraction: float = 4e-5  # components smaller than this share of the image are dropped
    close_kernel: int = 3  # 0 disables the closing
    chroma_radius: int = 1  # guided-filter radius for the chroma restoration; 0 disables it
    chroma_eps: float = 50.0  # guided-filter regulariser (luma units squared)


class ColorSegmenter:
    """Classical colour segmenter fitted from the task configuration (no weights, CPU only)."""

    def __init__(self, palette: TaskPalette, config: ColorSegmenterConfig = ColorSegmenterConfig()) -> None:
        self.palette, self.config = palette, config
        self.objects = palette.names
        albedos, owner = [], []
        for i, obj in enumerate(palette.objects, start=1):
            for rgb in obj.albedos:
                albedos.append(rgb)
                owner.append(PART_LABEL + i if rgb in obj.part_albedos else i)
        for rgb in palette.background.values():
            albedos.append(rgb)
            owner.append(0)
        a = np.asarray(albedos, dtype=np.float32)
        self._unit = a / np.linalg.norm(a, axis=1, keepdims=True)  # (C, 3)
        self._owner = np.asarray(owner, dtype=np.uint8)
        self._lut: np.ndarray | None = None  # class of every 24-bit colour, built on first use

    def _classify_colors(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) float32 RGB -> (N,) class ids."""
        proj = p @ self._unit.T  # length along each albedo line
        residual = (p * p).sum(axis=1, keepdims=True) - np.square(np.maximum(proj, 0.0))
        labels = self._owner[np.argmin(residual, axis=1)]
        labels[p.sum(axis=1) < self.config.min_brightness] = 0
        return labels

    def _table(self) -> np.ndarray:
        """64^3 lookup table over 4-level colour bins: the bin's class where all 8 bin corners agree,
        AMBIGUOUS where they do not (those pixels are classified exactly)."""
        if self._lut is None:
            axis = np.minimum(np.arange(0, 257, 4), 255).astype(np.float32)
            grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
            corners = self._classify_colors(grid).reshape(65, 65, 65)
            lut = corners[:-1, :-1, :-1].copy()
            pure = np.ones(lut.shape, dtype=bool)
            for dr in (0, 1):
                for dg in (0, 1):
                    for db in (0, 1):
                        pure &= corners[dr:dr + 64, dg:dg + 64, db:db + 64] == lut
            lut[~pure] = AMBIGUOUS
            self._lut = lut.reshape(-1)
        return self._lut

    @classmethod
    def for_task(cls, task: str, config: ColorSegmenterConfig = ColorSegmenterConfig()) -> "ColorSegmenter":
        return cls(task_palette(task), config)

    def classify(self, rgb: np.ndarray) -> np.ndarray:
        """Per-pixel class before clean-up: (H, W) uint8, 0 background, i for object i (1-based),
        PART_LABEL + i for object i's coloured part."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise DataError(f"expected an (H, W, 3) uint8 RGB frame, got {rgb.shape} {rgb.dtype}", field="frame")
        if self.config.chroma_radius > 0:
            rgb = restore_chroma(rgb, self.config.chroma_radius, self.config.chroma_eps)
        c = rgb.astype(np.int32) >> 2
        labels = self._table()[(c[..., 0] << 12) | (c[..., 1] << 6) | c[..., 2]]
        unsure = labels == AMBIGUOUS
        if unsure.any():
            labels[unsure] = self._classify_colors(rgb[unsure].astype(np.float32))
        return labels

    def segment(self, rgb: np.ndarray) -> Segmentation:
        labels = self.classify(rgb)
        h, w = labels.shape
        min_area = max(1, int(round(self.config.min_area_fraction * h * w)))
        kernel = np.ones((self.config.close_kernel,) * 2, np.uint8) if self.config.close_kernel > 1 else None
        masks = np.zeros((len(self.objects), h, w), dtype=bool)
        parts = np.zeros((len(self.objects), h, w), dtype=bool)
        taken = np.zeros((h, w), dtype=bool)
        for i in range(len(self.objects)):
            own = (labels == i + 1) | (labels == PART_LABEL + i + 1)
            m = own.astype(np.uint8)
            x, y, bw, bh = cv2.boundingRect(m)
            if bw == 0:
                continue
            pad = self.config.close_kernel
            x0, y0, x1, y1 = max(x - pad, 0), max(y - pad, 0), min(x + bw + pad, w), min(y + bh + pad, h)
            crop, crop_own = m[y0:y1, x0:x1], own[y0:y1, x0:x1]
            if kernel is not None:
                # Closing may only claim pixels no other object owns.
                crop = cv2.morphologyEx(crop, cv2.MORPH_CLOSE, kernel) & ((labels[y0:y1, x0:x1] == 0) | crop_own)
            masks[i, y0:y1, x0:x1] = _drop_small_components(crop, min_area) & ~taken[y0:y1, x0:x1]
            taken |= masks[i]
            if self.palette.objects[i].part is not None:
                part = masks[i, y0:y1, x0:x1] & (labels[y0:y1, x0:x1] == PART_LABEL + i + 1)
                parts[i, y0:y1, x0:x1] = _drop_small_components(part, min_area)
        return Segmentation(self.objects, masks, masks.reshape(len(self.objects), -1).any(axis=1),
                            self.palette.task, parts)


def restore_chroma(rgb: np.ndarray, radius: int = 1, eps: float = 50.0) -> np.ndarray:
    """Re-sharpen chroma along luma edges (undoes 4:2:0 colour bleeding); uint8 RGB in and out. Each chroma plane
    goes through He et al.'s guided filter (box filters) with the full-resolution luma as its guide; the guide's
    box mean and variance are computed once for both planes."""
    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb).astype(np.float32)
    luma = np.ascontiguousarray(ycc[..., 0])
    k = (2 * radius + 1, 2 * radius + 1)
    mean_i = cv2.boxFilter(luma, -1, k)
    var = cv2.boxFilter(luma * luma, -1, k) - mean_i * mean_i
    for c in (1, 2):
        src = np.ascontiguousarray(ycc[..., c])
        mean_p = cv2.boxFilter(src, -1, k)
        a = (cv2.boxFilter(luma * src, -1, k) - mean_i * mean_p) / (var + eps)
        b = mean_p - a * mean_i
        ycc[..., c] = cv2.boxFilter(a, -1, k) * luma + cv2.boxFilter(b, -1, k)
    return cv2.cvtColor(np.clip(ycc + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_YCrCb2RGB)


def _drop_small_components(mask: np.ndarray, min_area: int) -> np.ndarray:
    count, comp, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(count, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[comp]


def segment(frames_by_camera: Mapping[str, np.ndarray], segmenter: Segmenter) -> dict[str, Segmentation]:
    """One frame per camera (H, W, 3) uint8 RGB -> {camera: Segmentation}. For rollouts, per step."""
    return {cam: segmenter.segment(frame) for cam, frame in frames_by_camera.items()}


# Optional Grounded SAM 2 segmenter, used only when asked for (`make_segmenter(task, "grounded_sam2", ...)`).
# Install `sam2` (github.com/facebookresearch/sam2) and `transformers`, download a SAM 2 checkpoint and its config
# and a Grounding DINO model (e.g. IDEA-Research/grounding-dino-tiny) to local paths. Each task object is prompted
# by a text phrase (default: its name); Grounding DINO proposes a box per phrase, SAM 2 turns the best box into a
# mask. Objects with no box above `box_threshold` get an empty mask and present=False.
class GroundedSam2Segmenter:
    def __init__(self, objects: Sequence[str], *, sam2_checkpoint: str, sam2_config: str, grounding_model: str,
                 prompts: Optional[dict[str, str]] = None, box_threshold: float = 0.3, device: str = "cpu") -> None:
        try:  # sam2 and transformers: heavy optional dependencies, not in pyproject.toml
            from sam2.build_sam import build_sam2
            from sam2.sam2_image_predictor import SAM2ImagePredictor
            from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor
        except ImportError as exc:
            raise ImportError("the grounded_sam2 segmenter needs the `sam2` and `transformers` packages and "
                              "local weights; see docs/perception.md") from exc
        self.objects = tuple(objects)
        self.prompts = {o: (prompts or {}).get(o, o.replace("_", " ")) for o in self.objects}
        self.box_threshold, self.device = box_threshold, device
        self.predictor = SAM2ImagePredictor(build_sam2(sam2_config, sam2_checkpoint, device=device))
        self.processor = AutoProcessor.from_pretrained(grounding_model, local_files_only=True)
        self.detector = AutoModelForZeroShotObjectDetection.from_pretrained(grounding_model,
                                                                           local_files_only=True).to(device)

    @classmethod
    def for_task(cls, task: str, **kwargs) -> "GroundedSam2Segmenter":
        return cls(get_task(task).objects, **kwargs)

    def segment(self, rgb: np.ndarray) -> Segmentation:
        h, w = rgb.shape[:2]
        masks = np.zeros((len(self.objects), h, w), dtype=bool)
        text = ". ".join(self.prompts[o] for o in self.objects) + "."
        inputs = self.processor(images=Image.fromarray(rgb), text=text, return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.detector(**inputs)
        det = self.processor.post_process_grounded_object_detection(
            out, inputs.input_ids, threshold=self.box_threshold, target_sizes=[(h, w)])[0]
        self.predictor.set_image(rgb)
        for i, obj in enumerate(self.objects):
            hits = [k for k, label in enumerate(det["labels"]) if self.prompts[obj] in str(label)]
            if not hits:
                continue
            best = max(hits, key=lambda k: float(det["scores"][k]))
            m, _, _ = self.predictor.predict(box=det["boxes"][best].cpu().numpy(), multimask_output=False)
            masks[i] = m[0] > 0
        for i in range(len(masks)):  # keep masks disjoint: earlier objects win
            masks[i] &= ~masks[:i].any(axis=0)
        return Segmentation(self.objects, masks, masks.reshape(len(masks), -1).any(axis=1))


def make_segmenter(task: str, kind: str = "color", **kwargs) -> Segmenter:
    """`color` (default, no weights) or `grounded_sam2` (needs the user's weights, see docs/perception.md)."""
    if kind == "color":
        return ColorSegmenter.for_task(task, **kwargs)
    if kind == "grounded_sam2":
        return GroundedSam2Segmenter.for_task(task, **kwargs)
    raise ValueError(f"unknown segmenter {kind!r}; expected 'color' or 'grounded_sam2'")
