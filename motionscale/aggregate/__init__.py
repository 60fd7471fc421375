"""Aggregation of sampled rollouts into a few weighted modes, per agent (marginal, the default)
or per joint future (NMS + k-means, SPEC §5)."""

from motionscale.aggregate.nms import (
    AGGREGATIONS, AgentModes, AggregatedModes, aggregate, aggregate_marginal, aggregate_rollouts, per_agent,
)

__all__ = ["AGGREGATIONS", "AgentModes", "AggregatedModes", "aggregate", "aggregate_marginal", "aggregate_rollouts",
           "per_agent"]
