"""Learning core: chunks, Diffusion Policy, the embodiment classifier, k* and every method.

Pure Python/PyTorch (no Dagster). See docs/learning.md. Typical use:

    chunks = build_chunks(unified_table)                       # or chunks_from_parquet(paths)
    clf = train_classifier(chunks, ClassifierConfig())          # c(k, A^k, s), split by demo
    ks = annotate_kstar(clf, chunks, KStarConfig())             # full curves + k* per human chunk
    run = train_policy(chunks, TrainConfig(method="xdiffusion"), kstar=ks.kstar_for(chunks),
                       checkpoint_path="policy.pt")
    policy = load_policy("policy.pt"); actions = policy.predict_action(obs_history)
"""

from pipeline.learning.classifier import ClassifierResult, EmbodimentClassifier, split_demos, train_classifier
from pipeline.learning.learning_config import (CLASSIFIER_VARIANTS, METHODS, ChunkConfig, ClassifierConfig, DiffusionConfig,
                                      EncoderConfig, KStarConfig, OptimConfig, TrainConfig, UNetConfig)
from pipeline.learning.data import ChunkSet, build_chunks, chunks_from_parquet, concat_chunks
from pipeline.learning.encoders import ENCODERS, IMAGE_ENCODERS, ObservationEncoder, build_encoder
from pipeline.learning.kstar import (KStarResult, annotate_kstar, ema_along_k, kstar_from_curves, per_k_accuracy,
                                     probability_curves, usable_fraction)
from pipeline.learning.noise import make_inference_scheduler, make_train_scheduler, noise_chunks
from pipeline.learning.normalizer import ChunkNormalizer, LimitsNormalizer
from pipeline.learning.plots import plot_accuracy_per_k, plot_loss_curves, plot_usable_fraction
from pipeline.learning.policy import DenoiserNet, DiffusionPolicy
from pipeline.learning.training import (TrainResult, load_checkpoint, load_policy, masked_denoising_loss,
                                        save_checkpoint, train_policy)

__all__ = [name for name in dir() if not name.startswith("_")]
