"""The image encoder the image-state methods use: the perception stage's masked-image CNN."""

from __future__ import annotations

from pipeline.learning.encoders import IMAGE_ENCODERS

IMAGE_ENCODER = "masked_image_cnn"


def image_encoder_name() -> str:
    import pipeline.perception  # noqa: F401  (registers its encoders with the learning core on import)

    if IMAGE_ENCODER not in IMAGE_ENCODERS:
        raise RuntimeError(f"pipeline.perception did not register {IMAGE_ENCODER!r}")
    return IMAGE_ENCODER
