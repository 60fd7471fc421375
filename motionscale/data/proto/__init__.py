"""WOMD protobuf schemas (``.proto`` sources and the generated ``*_pb2`` modules shipped with them).

``scenario_pb2`` / ``map_pb2`` hold the published WOMD ``Scenario`` schema (package
``waymo.open_dataset``, the fields motionscale models); ``example_pb2`` a minimal ``tf.Example``;
``womd_wire_pb2`` a wire-compatible view of ``Scenario`` used for fast bulk conversion; ``wire``
the numpy codec for the flat sub-messages that view leaves as raw bytes. Regenerate the modules
with ``regenerate.sh`` after editing a ``.proto``.
"""
