"""Headless visualisation: Rerun ``.rrd`` rollout logs and matplotlib (Agg) figures.

Names are loaded lazily (``from torchrl_park.viz import RolloutLogger`` imports rerun only
then), so importing the package for the figures does not pay for rerun, and vice versa.
"""

import importlib

_EXPORTS = {
    "RolloutLogger": "torchrl_park.viz.rerun_logger",
    "RolloutCallback": "torchrl_park.viz.rerun_logger",
    "plot_loss_curves": "torchrl_park.viz.figures",
    "plot_trajectories": "torchrl_park.viz.figures",
    "plot_success_vs_mismatch": "torchrl_park.viz.figures",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'torchrl_park.viz' has no attribute {name!r}")
