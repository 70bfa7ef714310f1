"""The GroupNorm image encoder plugged into the learning core, image chunks, and the CLI."""

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner

from pipeline.learning.encoders import IMAGE_ENCODERS, build_encoder
from pipeline.learning.image_chunks import build_image_chunks
from pipeline.learning.learning_config import ChunkConfig, EncoderConfig, TrainConfig, UNetConfig
from pipeline.learning.training import train_policy
from pipeline.schema import Q_COLUMNS


def _trajectory(demos=(("r-0", "robot"), ("h-0", "human")), length=12):
    rows = []
    for demo, kind in demos:
        for f in range(length):
            row = {"demo": demo, "embodiment": kind, "task": "push_plate", "frame": f}
            row.update({c: 0.01 * f + 0.1 * i for i, c in enumerate(Q_COLUMNS)})
            rows.append(row)
    return pd.DataFrame(rows)


def test_image_encoders_are_in_the_table_and_use_groupnorm():
    assert {"masked_image_cnn", "masked_image_proprio_cnn"} <= IMAGE_ENCODERS
    enc = build_encoder((3, 32, 32), 2, EncoderConfig(name="masked_image_cnn", output_dim=16))
    modules = list(enc.modules())
    assert any(isinstance(m, torch.nn.GroupNorm) for m in modules)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in modules)
    x = torch.rand(5, 2, 3, 32, 32)
    out = enc(x)
    assert out.shape == (5, enc.output_dim) == (5, 32)
    # Features depend on the image: a changed object blob changes them.
    y = x.clone()
    y[:, :, :, 8:16, 8:16] = 1.0
    assert not torch.allclose(enc(y), out)


def test_image_chunks_align_with_lowdim_chunks_and_carry_proprio():
    traj = _trajectory()
    rng = np.random.default_rng(0)
    images = {d: rng.integers(0, 255, (12, 24, 24, 3), dtype=np.uint8) for d in ("r-0", "h-0")}
    cfg = ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4)
    chunks = build_image_chunks(traj, images, cfg)
    assert chunks.obs_shape == (3, 24, 24)
    first = int(np.nonzero((chunks.demo == "r-0") & (chunks.frame == 5))[0][0])
    assert torch.allclose(chunks.obs[first, 1], torch.from_numpy(images["r-0"][5].transpose(2, 0, 1) / 255.0).float())
    assert torch.allclose(chunks.obs[first, 0], torch.from_numpy(images["r-0"][4].transpose(2, 0, 1) / 255.0).float())
    with_q = build_image_chunks(traj, images, cfg, proprio=True)
    assert with_q.obs_shape == (4, 24, 24)
    q = with_q.obs[first, 1, 3].flatten()[:7]
    assert torch.allclose(q, torch.tensor(traj[(traj.demo == "r-0") & (traj.frame == 5)][Q_COLUMNS].to_numpy()[0],
                                          dtype=torch.float32))
    from pipeline.errors import DataError
    with pytest.raises(DataError, match="h-0"):
        build_image_chunks(traj, {"r-0": images["r-0"]}, cfg)


@pytest.mark.parametrize("method,encoder,proprio", [("motiontracks", "masked_image_cnn", False),
                                                    ("naive", "masked_image_proprio_cnn", True)])
def test_policy_trains_on_image_chunks(method, encoder, proprio):
    traj = _trajectory()
    rng = np.random.default_rng(1)
    images = {d: rng.integers(0, 255, (12, 16, 16, 3), dtype=np.uint8) for d in ("r-0", "h-0")}
    cfg = ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4)
    chunks = build_image_chunks(traj, images, cfg, proprio=proprio)
    train_cfg = TrainConfig(method=method, num_steps=2, batch_size=8, progress=False, chunk=cfg,
                            unet=UNetConfig(down_dims=[16, 32], diffusion_step_embed_dim=16),
                            encoder=EncoderConfig(name=encoder, output_dim=8, kwargs={"widths": [8, 16]}))
    result = train_policy(chunks, train_cfg)
    action = result.policy.predict_action(chunks.obs[0].numpy())
    assert np.isfinite(action).all()


def test_eval_segmentation_command_prints_verdict_last(tmp_path):
    from pipeline.cli import main
    from builders.synthetic_scenes import write_mini_dataset

    write_mini_dataset(tmp_path, "push_plate", num_frames=2)
    result = CliRunner().invoke(main, ["eval", "segmentation", "--raw", str(tmp_path / "raw"),
                                       "--truth", str(tmp_path / "truth"), "--stride", "1"])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[-1] in ("segmentation_ok=true", "segmentation_ok=false")
    assert any(line.startswith("push_plate") and "fork" in line for line in lines)
    assert lines[-1] == "segmentation_ok=true"


def test_state_conditioned_classifier_trains_on_image_chunks():
    from pipeline.learning.classifier import train_classifier
    from pipeline.learning.learning_config import ClassifierConfig

    traj = _trajectory(demos=(("r-0", "robot"), ("r-1", "robot"), ("h-0", "human"), ("h-1", "human")))
    rng = np.random.default_rng(2)
    images = {d: rng.integers(0, 255, (12, 16, 16, 3), dtype=np.uint8) for d in ("r-0", "r-1", "h-0", "h-1")}
    chunks = build_image_chunks(traj, images, ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4), proprio=True)
    cfg = ClassifierConfig(variant="state_conditioned", num_steps=2, batch_size=8, hidden_dims=[16], progress=False,
                           val_fraction=0.5,
                           encoder=EncoderConfig(name="masked_image_proprio_cnn", output_dim=8,
                                                 kwargs={"widths": [8, 16]}))
    result = train_classifier(chunks, cfg, evaluate=False)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in result.model.modules())
