"""`xdiff learning ...`: the synthetic classifier-variant study behind docs/learning.md."""

from __future__ import annotations

from pathlib import Path

import click
import torch
from pipeline.io import atomic
from pipeline.learning import ClassifierConfig, KStarConfig, plot_accuracy_per_k, plot_usable_fraction
from pipeline.learning.experiments import kstar_study, make_study_data
from pipeline.learning.synthetic_strategies import SyntheticSpec


def register(main: click.Group) -> None:
    @main.group("learning")
    def learning_group() -> None:
        """Learning core studies on synthetic two-strategy data."""

    @learning_group.command("compare-variants")
    @click.option("--steps", default=3000, show_default=True, help="classifier training steps")
    @click.option("--human-halfwidth", default=0.15, show_default=True,
                  help="half-width (m) of the human start region; the robot's is 0.05")
    @click.option("--seed", default=0, show_default=True)
    @click.option("--threads", default=1, show_default=True)
    @click.option("--out", type=click.Path(path_type=Path), default=Path("data/outputs/learning/variants"),
                  show_default=True)
    def compare_variants(steps: int, human_halfwidth: float, seed: int, threads: int, out: Path) -> None:
        """Train each classifier variant, annotate k*, report AUROC(B vs A-like) and plots."""
        torch.set_num_threads(threads)
        chunks, strategy_of = make_study_data(SyntheticSpec(human_start_halfwidth=human_halfwidth), seed=seed)
        rows, accuracy, usable = [], {}, {}
        for variant, reference in [("action_only", "pure_noise"), ("state_conditioned", "pure_noise"),
                                   ("state_prior_removed", "pure_noise"), ("state_prior_removed", "state_only")]:
            label = variant if variant != "state_prior_removed" else f"{variant}/{reference}"
            cfg = ClassifierConfig(variant=variant, prior_reference=reference, num_steps=steps, seed=seed,
                                   progress=False)
            for rule in ("paper", "monotone"):
                study = kstar_study(chunks, strategy_of, cfg, KStarConfig(rule=rule, seed=seed))
                row = {"variant": label, "rule": rule,
                       **{k: v for k, v in study.items() if k not in ("classifier", "kstar")}}
                acc = study["classifier"].val_accuracy
                row.update(val_acc_k0=float(acc["balanced"][0]), val_acc_k50=float(acc["balanced"][50]),
                           val_acc_k99=float(acc["balanced"][99]))
                rows.append(row)
                click.echo("  ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
                if rule == "paper":
                    accuracy[label], usable[label] = acc, study["kstar"].usable_fraction
        atomic.write_json(out / "variants.json", {"steps": steps, "human_halfwidth": human_halfwidth,
                                                  "seed": seed, "rows": rows})
        plot_accuracy_per_k(accuracy, out / "accuracy_per_k.png")
        plot_usable_fraction(usable, out / "usable_fraction.png")
        click.echo(f"wrote {out}/variants.json, accuracy_per_k.png, usable_fraction.png")
