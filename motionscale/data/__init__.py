"""Driving scenes and the formats they come in.

:mod:`motionscale.data.scene` defines the scene model; the format adapters (WOMD Scenario
protobufs, WOMD tf.Example records, Argoverse 2) each turn their source into scenes and back.
"""

from motionscale.data.scene import (
    STATE_FIELDS,
    LaneState,
    LaneType,
    MapFeatures,
    MapFeatureType,
    ObjectType,
    RoadEdgeType,
    RoadLineType,
    Scene,
    TrafficLights,
    Tracks,
)

__all__ = [
    "STATE_FIELDS", "LaneState", "LaneType", "MapFeatures", "MapFeatureType", "ObjectType",
    "RoadEdgeType", "RoadLineType", "Scene", "TrafficLights", "Tracks",
]
