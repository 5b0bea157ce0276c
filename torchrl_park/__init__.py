"""torchrl_park: robust model-based control of a self-parking car, built on TorchRL.

Sub-packages are imported lazily by the user (``import torchrl_park.envs``) because
``import torchrl`` costs seconds; this top-level module stays cheap.
"""

__version__ = "0.26.0"
