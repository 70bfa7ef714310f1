"""Optional Grounded SAM 2 segmenter. Never imported by the default path or the tests.

Enable: install `sam2` (github.com/facebookresearch/sam2) and `transformers`, download a SAM 2
checkpoint and its config and a Grounding DINO model (e.g. IDEA-Research/grounding-dino-tiny) to
local paths, then

    make_segmenter(task, "grounded_sam2", sam2_checkpoint=..., sam2_config=..., grounding_model=...)

Each task object is prompted by a text phrase (default: its name). Grounding DINO proposes a box per
phrase, SAM 2 turns the best box into a mask. Objects with no box above `box_threshold` get an empty
mask and present=False.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from pipeline.perception.segmentation import Segmentation


class GroundedSam2Segmenter:
    def __init__(self, objects: Sequence[str], *, sam2_checkpoint: str, sam2_config: str, grounding_model: str,
                 prompts: Optional[dict[str, str]] = None, box_threshold: float = 0.3, device: str = "cpu") -> None:
        try:
            import torch
            from sam2.build_sam import build_sam2
            from sam2.sam2_image_predictor import SAM2ImagePredictor
            from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor
        except ImportError as exc:
            raise ImportError("the grounded_sam2 segmenter needs the `sam2` and `transformers` packages and "
                              "local weights; see docs/perception.md") from exc
        self.objects = tuple(objects)
        self.prompts = {o: (prompts or {}).get(o, o.replace("_", " ")) for o in self.objects}
        self.box_threshold, self.device, self._torch = box_threshold, device, torch
        self.predictor = SAM2ImagePredictor(build_sam2(sam2_config, sam2_checkpoint, device=device))
        self.processor = AutoProcessor.from_pretrained(grounding_model, local_files_only=True)
        self.detector = AutoModelForZeroShotObjectDetection.from_pretrained(grounding_model,
                                                                           local_files_only=True).to(device)

    @classmethod
    def for_task(cls, task: str, **kwargs) -> "GroundedSam2Segmenter":
        from pipeline.sim.tasks import get_task
        return cls(get_task(task).objects, **kwargs)

    def segment(self, rgb: np.ndarray) -> Segmentation:
        from PIL import Image

        torch = self._torch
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
