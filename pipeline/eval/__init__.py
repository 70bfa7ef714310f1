"""Evaluation bench: closed-loop rollouts and the paper comparison (docs/evaluation.md). No Dagster.

    from pipeline.eval import BenchConfig, run_paper_bench, write_report
    results = run_paper_bench(BenchConfig(tasks=["push_plate"], seeds=1, rollouts=20))
    write_report(results, "docs")
"""

from pipeline.eval.bench import BENCH_SEED, BenchConfig, evaluate_policy, run_paper_bench
from pipeline.eval.report import summarize, target_check, wilson, write_report
from pipeline.eval.starts import initial_state
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import RolloutResult, run_rollout

__all__ = ["BENCH_SEED", "BenchConfig", "evaluate_policy", "run_paper_bench", "summarize", "target_check", "wilson",
           "write_report", "RolloutConfig", "RolloutResult", "initial_state", "run_rollout"]
