"""The SUMO data engine: simulated driving logs as WOMD Scenario TFRecords.

Per simulation run (:mod:`~motionscale.synth.presets` draws its parameters from a seed):
:mod:`~motionscale.synth.build` generates a road network with ``netgenerate`` (for the default
``urban`` preset reshaped by :mod:`~motionscale.synth.network` and built by ``netconvert``) and
demand with ``randomTrips`` (plus parking areas and parked cars, :mod:`~motionscale.synth.demand`);
:mod:`~motionscale.synth.simulate` runs SUMO in-process (``libsumo``), warms the network up and
records every agent at 10 Hz; :mod:`~motionscale.synth.roadmap` reads the map;
:mod:`~motionscale.synth.scenes` cuts the recording into scenes around chosen AVs;
:mod:`~motionscale.synth.engine` shards, seeds, retries and writes; :mod:`~motionscale.synth.stats`
summarises and compares any datasets. The CLI is ``motionscale data synth`` / ``motionscale data stats``.
"""
