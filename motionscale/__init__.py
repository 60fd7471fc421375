"""motionscale: joint motion forecasting and planning models, and the study of how they scale.

The package is organised by stage: ``data`` (scenes and driving-log formats), and the later
stages (tokens, model, train, sample, metrics, scaling, closed loop) each in a subpackage.
"""

__version__ = "0.1.0"
