"""Classical baselines in the same harness as the model-based planners.

- ``torchrl_park.baselines.reeds_shepp``: ``ReedsSheppTrackerPolicy`` (``rs+tracker``), an OMPL
  RRT* path over a Reeds-Shepp state space tracked by pure pursuit with a cusp-aware speed
  profile (needs ``ompl``).
- ``torchrl_park.baselines.nmpc``: ``NonlinearMPCPolicy`` (``nmpc``), receding-horizon
  nonlinear MPC on the kinematic bicycle with obstacle constraints, solved by IPOPT through
  CasADi (needs ``casadi``).

Both are TensorDict policies reading the contract keys and writing ``action``,
``planning_ms`` and ``planner_fallback``. Nothing heavy is imported here: the optional
packages load when a policy is built.
"""
