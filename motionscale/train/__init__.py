"""Compute-budgeted training: config, schedule, loop, checkpoints, metrics."""
