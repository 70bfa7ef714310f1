"""The classifier-variant study of docs/learning.md ("Comparison") on synthetic two-strategy data: train each
classifier variant, annotate k* (paper and monotone rules), report AUROC(B vs A-like), the validation accuracy per
k and the usable fraction, as JSON and two plots. Was `xdiff learning compare-variants`.

    python bench/compare_variants.py --steps 3000 --out /tmp/variants
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

from builders.strategy_studies import kstar_study, make_study_data  # noqa: E402
from builders.synthetic_strategies import SyntheticSpec  # noqa: E402
from pipeline.io import atomic  # noqa: E402
from pipeline.learning import ClassifierConfig, KStarConfig, plot_accuracy_per_k, plot_usable_fraction  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="classifier training steps")
    ap.add_argument("--human-halfwidth", type=float, default=0.15,
                    help="half-width (m) of the human start region; the robot's is 0.05")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("data/outputs/learning/variants"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    steps, seed, out = args.steps, args.seed, args.out
    chunks, strategy_of = make_study_data(SyntheticSpec(human_start_halfwidth=args.human_halfwidth), seed=seed)
    rows, accuracy, usable = [], {}, {}
    for variant, reference in [("action_only", "pure_noise"), ("state_conditioned", "pure_noise"),
                               ("state_prior_removed", "pure_noise"), ("state_prior_removed", "state_only")]:
        label = variant if variant != "state_prior_removed" else f"{variant}/{reference}"
        cfg = ClassifierConfig(variant=variant, prior_reference=reference, num_steps=steps, seed=seed, progress=False)
        for rule in ("paper", "monotone"):
            study = kstar_study(chunks, strategy_of, cfg, KStarConfig(rule=rule, seed=seed))
            row = {"variant": label, "rule": rule, **{k: v for k, v in study.items() if k not in ("classifier", "kstar")}}
            acc = study["classifier"].val_accuracy
            row.update(val_acc_k0=float(acc["balanced"][0]), val_acc_k50=float(acc["balanced"][50]),
                       val_acc_k99=float(acc["balanced"][99]))
            rows.append(row)
            print("  ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
            if rule == "paper":
                accuracy[label], usable[label] = acc, study["kstar"].usable_fraction
    atomic.write_json(out / "variants.json", {"steps": steps, "human_halfwidth": args.human_halfwidth, "seed": seed,
                                              "rows": rows})
    plot_accuracy_per_k(accuracy, out / "accuracy_per_k.png")
    plot_usable_fraction(usable, out / "usable_fraction.png")
    print(f"wrote {out}/variants.json, accuracy_per_k.png, usable_fraction.png")


if __name__ == "__main__":
    main()
