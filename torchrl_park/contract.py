"""The TensorDict key contract shared by every env, model, planner and logger.

Both environments speak this layout, so any world model or planner runs on either unchanged.
See docs/ARCHITECTURE.md for the table with shapes and units.
"""

OBSERVATION = "observation"  # [*B, 6] ego state x, y, vx, vy, cos h, sin h (m, m/s, world frame)
DESIRED_GOAL = "desired_goal"  # [*B, 6] same layout
ACHIEVED_GOAL = "achieved_goal"  # [*B, 6] same layout
OBSTACLES = "obstacles"  # [*B, M, 6] oriented boxes cx, cy, half_length, half_width, cos h, sin h
OBSTACLES_MASK = "obstacles_mask"  # [*B, M] bool, which rows are real
ACTION = "action"  # [*B, 2] acceleration, steering in [-1, 1]
RANGE = "range"  # [*B, N] optional range-sensor distances in metres
IS_SUCCESS = "is_success"  # [*B, 1] bool
CRASHED = "crashed"  # [*B, 1] bool
GOAL_SLOT = "goal_slot"  # [*B, 6] target slot as an oriented box (same layout as obstacles)
IS_SUCCESS_STRICT = "is_success_strict"  # [*B, 1] bool, HighwayParkingEnv: ParkingEnv's strict test
EPISODE = "episode"  # [N] int64 episode id of each transition in a dataset

STATE_DIM = 6
ACTION_DIM = 2
BOX_DIM = 6

# Planner outputs (optional keys; the Rerun logger draws them when present)
PLAN = "plan"  # [*B, H, 2] the chosen action sequence
PLAN_STATES = "plan_states"  # [*B, H, 6] states predicted along the chosen plan
CANDIDATE_STATES = "candidate_states"  # [*B, C, H, 6] a few candidates or worst-case members
HULL_LO = "hull_lo"  # [*B, H, 6] interval hull of reachable states, lower corner
HULL_HI = "hull_hi"  # [*B, H, 6] upper corner
PLANNING_MS = "planning_ms"  # [*B, 1] wall time of the decision
PLANNER_FALLBACK = "planner_fallback"  # [*B, 1] bool: no finite candidate, safe action used
PLANNER_NO_SAFE_PLAN = "planner_no_safe_plan"  # [*B, 1] bool: every candidate scored crashes (boxed in)
ROBUST_VALUE = "robust_value"  # [*B, 1] DROP: worst case over the set of the chosen path's plain return (no heuristic)

# Privileged (opt-in, ParkingConfig(expose_car=True)): the episode's true car, for oracles only
CAR_PARAMS = "car_params"  # [*B, 9] CarDynamics fields in envs.simulator.PARAM_NAMES order

# Robust-adaptive planner outputs (optional; the Rerun logger draws them when present)
SET_THETA = "set_theta"  # [*B, 7] the grey-box parameter estimate (models.greybox.PARAM_NAMES)
SET_THETA_LO = "set_theta_lo"  # [*B, 7] lower end of each parameter's interval at the set's delta
SET_THETA_HI = "set_theta_hi"  # [*B, 7] upper end


def observation_and_goal(tensordict):
    """``(observation, desired_goal)`` of a policy's input, each ``[*B, STATE_DIM]``; a missing
    key or a wrong last dim is a ValueError naming the key."""
    obs = tensordict.get(OBSERVATION, None)
    goal = tensordict.get(DESIRED_GOAL, None)
    for key, value in ((OBSERVATION, obs), (DESIRED_GOAL, goal)):
        if value is None:
            raise ValueError(f"policy input is missing {key!r}")
        if value.shape[-1] != STATE_DIM:
            raise ValueError(f"{key!r} must have last dim {STATE_DIM}, got {tuple(value.shape)}")
    return obs, goal
