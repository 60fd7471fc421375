"""Closed-loop planning evaluation (the report §5.2): a 10 Hz simulator of an ego policy among log,
SUMO or learned agents, consensus plan selection, per-scenario outcomes, eta and alpha calibration.

- :mod:`~motionscale.closedloop.settings`: :class:`SimSettings`, the settings every simulation shares;
- :mod:`~motionscale.closedloop.route`: the ego's route and progress along it;
- :mod:`~motionscale.closedloop.selection`: :func:`select_plan` (consensus minus progress bonus);
- :mod:`~motionscale.closedloop.simulator`: the world, the planner and agents protocols, the baseline
  planners, log agents, :func:`run_scenario`;
- :mod:`~motionscale.closedloop.sumo`: reactive SUMO traffic in the loop;
- :mod:`~motionscale.closedloop.learned`: learned sim agents from a multi-agent model;
- :mod:`~motionscale.closedloop.outcomes`: collision, progress, off-road, kinematics, comfort, eta;
- :mod:`~motionscale.closedloop.evaluation`: many scenarios, the CSV, :func:`simulate` (``sim run``);
- :mod:`~motionscale.closedloop.calibration`: :func:`calibrate_alpha` (``sim calibrate``);
- :mod:`~motionscale.closedloop.render`: the GIF and the key-frame strip.
"""
