"""Scaling-law analysis of tables of runs (report §4, §7, §8 and Appendix B; docs/scaling.md).

- :mod:`~motionscale.scaling.table`: reading and validating runs tables, the compute convention;
- :mod:`~motionscale.scaling.isoflop`: iso-FLOP parabolas, vertices with errors, flags;
- :mod:`~motionscale.scaling.powerlaw`: power laws with and without constant, error propagation;
- :mod:`~motionscale.scaling.parametric`: ``L(N, D) = E + A/N^alpha + B/D^beta`` (Chinchilla 3);
- :mod:`~motionscale.scaling.isoloss`: iso-loss between data sources, inference-compute crossovers;
- :mod:`~motionscale.scaling.plots`: the report's figures; :mod:`~motionscale.scaling.synthetic`:
  tables drawn from a known law; :mod:`~motionscale.scaling.commands`: ``motionscale fit``.
"""
