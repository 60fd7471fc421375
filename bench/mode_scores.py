"""Mode-score calibration: how well a trained run's mode probabilities predict which modes hit,
and the mAP each mode-score option earns, all options scored on the *same* sampled rollouts.
One JSON object.

    python bench/mode_scores.py --checkpoint RUN --data SHARDS_OR_SCENARIOS... [--rollouts 32]
        [--seed 0] [--options shares,shares@2,likelihood@8] [--threads 1] [--max-examples N]

An option is ``SCORES[@T]`` (``--mode-scores SCORES --score-temperature T`` of ``motionscale
evaluate``). For each option: mAP at 8 s per type, minADE (K = 12, unchanged by the
scores), and a reliability table at 8 s over every scored WOMD mode (K = 6): per probability bin,
the modes' mean probability, the share of them that hit (within the WOMD miss thresholds) and the
share that are their agent's first hit in score order (the true positives mAP counts; later hits
count against it), with the expected calibration error (ECE, the bin-weighted |hit rate - mean
probability|). Rollouts are sampled once (first option) and replayed for the others.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from motionscale.evaluate.evaluator import run_evaluation, summarize
from motionscale.evaluate.sources import open_eval_data
from motionscale.metrics.trajectory_types import NUM_TRAJECTORY_TYPES
from motionscale.predict.aggregate import AggregationConfig
from motionscale.predict.predictors import ModelPredictor
from motionscale.train.checkpoint import load_trained_model

BINS = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0 + 1e-9])


class ReplayPredictor(ModelPredictor):
    """A :class:`ModelPredictor` that samples each batch once and replays those rollouts (and
    their log-likelihoods) on later passes over the same examples in the same order."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.cache: list = []
        self.calls = 0

    def sample_tokens(self, arrays, rollouts=None, log_likelihood=False):
        if self.calls == len(self.cache):
            self.cache.append(super().sample_tokens(arrays, rollouts, log_likelihood=True))
        tokens, total = self.cache[self.calls]
        self.calls += 1
        return (tokens, total) if log_likelihood else tokens


def reliability(accumulator, horizon: int = -1) -> dict:
    """Reliability table of the scored trajectories at step configuration ``horizon`` (default
    the last, 8 s), from the WOMD accumulator's mAP samples (bucket, score, hit kind)."""
    from motionscale.metrics.womd import _FALSE_POSITIVE, _TRUE_POSITIVE  # noqa: PLC2701 - the kinds mAP uses

    steps = len(accumulator.config.step_configurations)
    buckets, scores, kinds = (np.concatenate(parts) for parts in zip(*accumulator._samples))
    step = (buckets.astype(np.int64) // NUM_TRAJECTORY_TYPES) % steps
    keep = step == (horizon % steps)
    score, hit, first = scores[keep].astype(np.float64), kinds[keep] != _FALSE_POSITIVE, kinds[keep] == _TRUE_POSITIVE
    which = np.clip(np.digitize(score, BINS) - 1, 0, len(BINS) - 2)
    rows, ece = [], 0.0
    for b in range(len(BINS) - 1):
        member = which == b
        n = int(member.sum())
        if n:
            mean_p, rate = float(score[member].mean()), float(hit[member].mean())
            ece += n / score.size * abs(rate - mean_p)
            rows.append({"bin": [float(BINS[b]), float(min(BINS[b + 1], 1.0))], "modes": n,
                         "mean_probability": mean_p, "hit_rate": rate, "first_hit_rate": float(first[member].mean())})
    return {"modes": int(score.size), "hit_rate": float(hit.mean()), "first_hit_rate": float(first.mean()),
            "mean_probability": float(score.mean()), "ece": ece, "bins": rows}


def parse_option(text: str) -> AggregationConfig:
    """``shares`` -> shares at T = 1; ``likelihood@8`` -> likelihood scores at T = 8."""
    scores, _, temperature = text.partition("@")
    return AggregationConfig(mode_scores=scores, score_temperature=float(temperature or 1.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--rollouts", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--max-examples", type=int, default=None)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--options", default="shares,shares@0.5,shares@2,shares@4,likelihood,likelihood@8,likelihood@32")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    model, config = load_trained_model(args.checkpoint)
    data = open_eval_data(args.data, config)
    items = list(data.items())
    predictor = ReplayPredictor(model, config, rollouts=args.rollouts, seed=args.seed)
    out = {"checkpoint": args.checkpoint, "data": args.data, "rollouts": args.rollouts, "seed": args.seed,
           "examples": None, "options": {}}
    for option in args.options.split(","):
        predictor.aggregation = parse_option(option)
        predictor.calls = 0
        start = time.perf_counter()
        result = run_evaluation(items, predictor, config=config, batch_size=args.batch, max_examples=args.max_examples)
        metrics = summarize(result, wall_s=time.perf_counter() - start)
        out["examples"] = result.examples
        out["options"][option] = {
            "map_8s": {kind: metrics.womd[kind]["8s"].mean_average_precision for kind in metrics.womd},
            "min_ade": metrics.displacement["all"].min_ade,
            "reliability_8s": reliability(result.womd),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
