"""Aggregation of sampled joint rollouts into a few weighted modes (NMS + k-means, SPEC §5)."""

from motionscale.aggregate.nms import AggregatedModes, aggregate_rollouts

__all__ = ["AggregatedModes", "aggregate_rollouts"]
