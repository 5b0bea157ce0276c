"""``nmpc``: receding-horizon nonlinear MPC on the nominal kinematic bicycle, IPOPT via CasADi.

The model is the simulator's free-space bicycle, referenced at the footprint centre (the
equations of ``torchrl_park.models.bicycle`` for ParkingEnv: speed, then position along
``heading + beta``, then heading, explicit Euler with the env's sub-steps and drag; those of
``torchrl_park.models.highway_vehicle`` for highway-env: position, heading, then speed, no
drag). States ``x, y, heading, v``; controls the normalised action ``[accel, steering]``.

Problem per decision (multiple shooting over ``horizon`` knots, each ``block`` env steps with
the control held):

- cost: pseudo-Huber distance to the target pose and ``1 - cos`` heading error at every knot
  and (weighted up) at the last, a small speed term, control effort and control changes;
- obstacles as constraints: the footprint covered by ``circles`` circles along its axis, each
  kept ``margin`` outside every nearby obstacle box through a smooth (log-sum-exp) maximum of
  the box's four face distances, shifted so the constraint is never looser than the exact
  maximum (i.e. sound: the circle is outside the box by at least ``margin``); only the
  ``max_obstacles`` boxes nearest the car, within what the horizon can reach, enter (padding
  rows lie far away). Where the car already sits closer than that to a box (a start next to
  a wall) the constraint is "no closer than now"; a circle centre inside a box (the footprint
  overlaps it) must get out, which no motion achieves within the horizon: the solver fails
  and the row falls back;
- bounds: actions in ``[-1, 1]``, their change per decision (the first knot against the
  action applied last), speed within ``[-reverse_speed, max_speed]``;
- warm start: the previous solution shifted by one decision's worth of knots; IPOPT with
  ``print_level 0`` and ``max_cpu_time`` per decision.

Staging poses (as in ``rs+tracker``): when the goal can be reached by a straight drive in from
poses ``staging_distance + staging_lead`` and ``staging_distance`` out of the slot along the
goal heading, the target is each of them in turn until the car is near it (and lined up),
then the goal; a plain goal-pose cost from the aisle stalls beside a
bay (the same local minimum the project's CEM needs a cost-to-go for).

Fallback: when IPOPT fails (infeasible, out of time without a feasible point, or a non-finite
solution) the row brakes with straight wheels and ``planner_fallback`` is set; its warm start
is dropped, except that a solve stopped by its time or iteration limit hands its last iterate
to the next decision, which goes on from it with the cold budget (``carry_iterate``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from torchrl_park.baselines.reeds_shepp import (
    VehicleSpec,
    _RowPolicyBase,
    path_collides,
    pose_and_speed,
)
from torchrl_park.envs.geometry import wrap_angle

__all__ = ["NMPCConfig", "NonlinearMPCPolicy", "require_casadi"]

FAR = 1.0e4
"""Centre coordinate of the padding obstacle rows (never near the car)."""


def require_casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError('nmpc needs CasADi: pip install "casadi>=3.6,<4"') from exc
    return casadi


@dataclass(frozen=True)
class NMPCConfig:
    """Settings of ``nmpc``."""

    horizon: int = 25
    """Knots (control intervals) of the horizon."""
    block: int | None = None
    """Env steps per knot (the control is held); None = as many as make a knot about 0.2 s."""
    max_cpu_time: float = 0.2
    """IPOPT's CPU-time limit per decision (s)."""
    cold_cpu_time: float = 1.0
    """IPOPT's CPU-time limit for a cold start (an episode's first decision, or after a
    failure), which needs many more iterations than a warm one (s)."""
    max_iter: int = 200
    """IPOPT iterations per decision at most."""
    carry_iterate: bool = True
    """A solve stopped by its CPU-time or iteration limit short of a usable point hands its last
    iterate on: the row brakes, and its next decision continues from that iterate with the cold
    budget instead of starting over from rest. False: 0.6's restart, under which the 1 s cold
    start ran out in 122 of 177 cold starts on 10 nominal perpendicular episodes (a slow machine
    then brakes decision after decision)."""
    circles: int = 4
    """Circles covering the footprint (their radius covers the car's half-width). Four, not
    three: three circles of ParkingEnv's car have a 1.23 m radius, which with the margin and
    the log-sum-exp allowance leaves ~5 cm of the 1.4 m between a bay neighbour's side and
    the car's axis; four (1.12 m) leave ~15 cm."""
    margin: float = 0.05
    """Clearance between every circle and every obstacle box (m)."""
    smooth: float = 20.0
    """Sharpness of the log-sum-exp maximum of the face distances (1/m)."""
    max_obstacles: int = 10
    """Obstacle boxes in the problem (the nearest ones in reach; the rest are ignored)."""
    max_speed: float = 1.5
    """Forward speed limit of the plan (m/s; also the car's)."""
    reverse_speed: float = 1.0
    """Reverse speed limit of the plan (m/s; also the car's)."""
    accel_rate: float = 1.0
    """Largest change of action[0] per decision."""
    steer_rate: float = 0.5
    """Largest change of action[1] per decision."""
    w_position: float = 1.0
    w_heading: float = 2.0
    w_speed: float = 0.05
    w_control: float = 0.05
    w_rate: float = 0.5
    terminal_weight: float = 10.0
    """Multiplier of the position / heading / speed weights at the last knot."""
    huber: float = 1.0
    """Pseudo-Huber width of the position cost (m)."""
    staging_distance: float | None = None
    """Staging pose distance (m) out of the slot; None = car length + 1.5 m, 0 = off."""
    staging_reached: float = 1.5
    """Distance (m) to the staging pose at which the target becomes the goal (with the heading
    within ``staging_heading_deg``)."""
    staging_heading_deg: float = 45.0
    """Heading tolerance of the far staging pose (half of it for the near one, deg)."""
    staging_lead: float = 4.0
    """A second staging pose this much farther out (m; 0 = one staging pose), so the car
    comes onto the slot's axis already lined up."""

    def __post_init__(self):
        if self.horizon < 2 or self.max_iter < 1 or self.circles < 1 or self.max_obstacles < 1:
            raise ValueError("NMPCConfig.horizon >= 2, max_iter, circles, max_obstacles >= 1 needed")
        if self.block is not None and self.block < 1:
            raise ValueError(f"NMPCConfig.block must be None or >= 1, got {self.block}")
        for name in ("max_cpu_time", "cold_cpu_time", "smooth", "max_speed", "reverse_speed", "accel_rate", "steer_rate",
                     "huber", "terminal_weight", "staging_reached"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"NMPCConfig.{name} must be finite and > 0, got {value!r}")
        if self.margin < 0:
            raise ValueError("NMPCConfig.margin must be >= 0")
        if not isinstance(self.carry_iterate, bool):
            raise TypeError(f"NMPCConfig.carry_iterate must be a bool, got {type(self.carry_iterate).__name__}")


@dataclass
class _RowState:
    u: np.ndarray | None = None
    x: np.ndarray | None = None
    last_action: np.ndarray | None = None
    waypoints: list | None = None
    """Staging poses of this episode (computed at its first decision)."""
    stage: int = 0
    """Index of the staging pose being approached; ``len(waypoints)``: the goal."""
    unfinished: bool = False
    """``u``/``x`` are an unfinished iterate (``carry_iterate``), not a solution: solve on from
    them, unshifted, with the cold budget."""


def box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance ``[P, M]`` from points ``[P, 2]`` to boxes ``[M, 6]`` (0 inside)."""
    dx = points[:, None, 0] - boxes[None, :, 0]
    dy = points[:, None, 1] - boxes[None, :, 1]
    c, s = boxes[None, :, 4], boxes[None, :, 5]
    u = np.abs(dx * c + dy * s) - boxes[None, :, 2]
    w = np.abs(-dx * s + dy * c) - boxes[None, :, 3]
    return np.hypot(np.maximum(u, 0.0), np.maximum(w, 0.0))


class NonlinearMPCPolicy(_RowPolicyBase):
    """``nmpc``: receding-horizon NMPC with obstacle constraints (IPOPT through CasADi).

    Args:
        dynamics: the nominal car, a ``CarDynamics`` (ParkingEnv) or ``HighwayVehicleParams``
            (highway-env parking-v0); None = ``CarDynamics()``.
        dt: seconds per decision (ParkingEnv's ``config.dt``); from the params for highway-env.
        config: horizon, weights, limits, solver budget.

    One CasADi solver (built once) serves every row; each row keeps its own warm start,
    last action and staging phase (following ``keep_rows``; dropped by ``reset()``).
    """

    def __init__(self, dynamics=None, dt: float | None = None, config: NMPCConfig | None = None):
        super().__init__()
        self.spec = VehicleSpec.from_car(dynamics, dt)
        self.config = config or NMPCConfig()
        cfg = self.config
        self.block = cfg.block or max(1, round(0.2 / self.spec.dt))
        self.max_speed = min(cfg.max_speed, self.spec.max_speed)
        self.reverse_speed = min(cfg.reverse_speed, self.spec.max_reverse_speed)
        n = cfg.circles
        spacing = self.spec.length / n
        self.circle_offsets = (np.arange(n) + 0.5) * spacing - 0.5 * self.spec.length
        self.circle_radius = math.hypot(0.5 * spacing, 0.5 * self.spec.width)
        self._build()

    # ---------------------------------------------------------------------------------------
    # the NLP

    def _step(self, ca, x, u):
        """One env decision of the nominal bicycle (symbolic)."""
        spec = self.spec
        px, py, h, v = x[0], x[1], x[2], x[3]
        accel = u[0] * spec.max_acceleration
        delta = u[1] * spec.max_steering
        tan_d = ca.tan(delta)
        beta = ca.atan(0.5 * tan_d)
        yaw_per_speed = ca.cos(beta) * tan_d / spec.wheelbase
        hstep = spec.dt / spec.substeps
        for _ in range(spec.substeps):
            if spec.highway_order:
                px = px + hstep * v * ca.cos(h + beta)
                py = py + hstep * v * ca.sin(h + beta)
                h = h + hstep * v * yaw_per_speed
                v = v + hstep * accel
            else:
                v = v + hstep * (accel - spec.drag * v)
                px = px + hstep * v * ca.cos(h + beta)
                py = py + hstep * v * ca.sin(h + beta)
                h = h + hstep * v * yaw_per_speed
        return ca.vertcat(px, py, h, v)

    def _clearance(self, ca, cx, cy, box):
        """Smooth (log-sum-exp) maximum of the four face distances of a point to a box: never
        below the exact maximum, at most log(4) / smooth above it."""
        ox, oy, hl, hw, oc, os_ = (box[i] for i in range(6))
        du = (cx - ox) * oc + (cy - oy) * os_
        dw = -(cx - ox) * os_ + (cy - oy) * oc
        faces = ca.vertcat(du - hl, -du - hl, dw - hw, -dw - hw)
        top = ca.mmax(faces)  # stabilised
        return top + ca.log(ca.sum1(ca.exp(self.config.smooth * (faces - top)))) / self.config.smooth

    def _build(self):
        ca = require_casadi()
        cfg = self.config
        n, m = cfg.horizon, cfg.max_obstacles
        xs = ca.SX.sym("x", 4)
        us = ca.SX.sym("u", 2)
        x_next = xs
        for _ in range(self.block):
            x_next = self._step(ca, x_next, us)
        f = ca.Function("f", [xs, us], [x_next])
        self._f = f

        X = ca.SX.sym("X", 4, n + 1)
        U = ca.SX.sym("U", 2, n)
        x0 = ca.SX.sym("x0", 4)
        target = ca.SX.sym("target", 3)
        u_prev = ca.SX.sym("u_prev", 2)
        obst = ca.SX.sym("obst", 6, m)
        need = ca.SX.sym("need", cfg.circles, m)  # required clearance per circle and box
        params = ca.vertcat(x0, target, u_prev, ca.reshape(obst, -1, 1), ca.reshape(need, -1, 1))

        def pose_cost(x, weight):
            d2 = (x[0] - target[0]) ** 2 + (x[1] - target[1]) ** 2
            pos = cfg.huber * (ca.sqrt(1.0 + d2 / cfg.huber ** 2) - 1.0)
            head = 1.0 - ca.cos(x[2] - target[2])
            return weight * (cfg.w_position * pos + cfg.w_heading * head + cfg.w_speed * x[3] ** 2)

        cost = 0
        g, lbg, ubg = [X[:, 0] - x0], [0.0] * 4, [0.0] * 4
        rate = np.array([cfg.accel_rate, cfg.steer_rate])
        knot_rate = np.minimum(rate * self.block, 2.0)
        # LSE <= max + log(4)/k, so demanding that much more keeps the exact test sound
        self._clearance_needed = self.circle_radius + cfg.margin + math.log(4.0) / cfg.smooth
        for k in range(n):
            g.append(X[:, k + 1] - f(X[:, k], U[:, k]))
            lbg += [0.0] * 4
            ubg += [0.0] * 4
            du = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
            g.append(du)
            bound = rate if k == 0 else knot_rate
            lbg += (-bound).tolist()
            ubg += bound.tolist()
            cost += pose_cost(X[:, k + 1], 1.0 if k + 1 < n else cfg.terminal_weight)
            cost += cfg.w_control * ca.sumsqr(U[:, k]) + cfg.w_rate * ca.sumsqr(du)
            xk = X[:, k + 1]
            ch, sh = ca.cos(xk[2]), ca.sin(xk[2])
            for ci, off in enumerate(self.circle_offsets):
                cx = xk[0] + off * ch
                cy = xk[1] + off * sh
                for j in range(m):
                    g.append(self._clearance(ca, cx, cy, obst[:, j]) - need[ci, j])
                    lbg.append(0.0)
                    ubg.append(ca.inf)
        z = ca.vertcat(ca.reshape(X, -1, 1), ca.reshape(U, -1, 1))
        nlp = {"x": z, "p": params, "f": cost, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_cpu_time": float(cfg.max_cpu_time), "ipopt.max_iter": int(cfg.max_iter),
                "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-2, "ipopt.acceptable_iter": 3,
                "error_on_fail": False}
        self._solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self._cold_solver = ca.nlpsol("nmpc_cold", "ipopt", nlp,
                                      {**opts, "ipopt.max_cpu_time": float(cfg.cold_cpu_time)})
        lbx = np.full((4, n + 1), -np.inf)
        ubx = np.full((4, n + 1), np.inf)
        lbx[3, 1:], ubx[3, 1:] = -self.reverse_speed, self.max_speed
        self._lbx = np.concatenate([lbx.ravel(order="F"), -np.ones(2 * n)])
        self._ubx = np.concatenate([ubx.ravel(order="F"), np.ones(2 * n)])
        self._lbg, self._ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self._nx = 4 * (n + 1)
        cx, cy = ca.SX.sym("cx"), ca.SX.sym("cy")
        box = ca.SX.sym("box", 6)
        self._clearance_fn = ca.Function("clearance", [cx, cy, box], [self._clearance(ca, cx, cy, box)])

    # ---------------------------------------------------------------------------------------
    # per decision

    def _new_row_state(self):
        return _RowState()

    def _waypoints(self, goal_pose, obstacles) -> list[tuple[float, float, float, float, float]]:
        """Staging poses ``(x, y, heading, reach_m, reach_rad)`` on the goal's axis, far first,
        each with a free straight drive from it into the goal (none for a parallel slot)."""
        cfg, spec = self.config, self.spec
        distance = cfg.staging_distance if cfg.staging_distance is not None else spec.length + 1.5
        if distance <= 0:
            return []
        gx, gy, gh = goal_pose
        c, s = math.cos(gh), math.sin(gh)
        out = []
        for d, reach, heading_deg in ((distance + cfg.staging_lead, cfg.staging_reached, cfg.staging_heading_deg),
                                      (distance, cfg.staging_reached, cfg.staging_heading_deg / 2)):
            if d <= distance and cfg.staging_lead <= 0 and out:
                continue
            t = np.linspace(-d, 0.0, int(d / 0.05) + 1)
            rear_x, rear_y = spec.rear_from_centre(gx + t * c, gy + t * s, np.full_like(t, gh))
            line = np.stack([rear_x, rear_y, np.full_like(t, gh)], -1)
            if not path_collides(spec, line, obstacles, cfg.margin).any():
                out.append((gx - d * c, gy - d * s, gh, reach, math.radians(heading_deg)))
        return out

    def _target(self, state: _RowState, pose, goal_pose, obstacles) -> tuple[float, float, float]:
        if state.waypoints is None:
            state.waypoints = self._waypoints(goal_pose, obstacles)
        gx, gy, gh = goal_pose
        c, s = math.cos(gh), math.sin(gh)
        along = (pose[0] - gx) * c + (pose[1] - gy) * s
        across = -(pose[0] - gx) * s + (pose[1] - gy) * c
        heading_error = abs(float(wrap_angle(pose[2] - gh)))
        while state.stage < len(state.waypoints):
            wx, wy, _, reach, reach_heading = state.waypoints[state.stage]
            d = math.hypot(wx - gx, wy - gy)
            # reached, or already past it in the straight corridor into the slot
            in_corridor = -d <= along <= 0 and abs(across) < 0.3 and heading_error < math.radians(10)
            near = math.hypot(pose[0] - wx, pose[1] - wy) <= reach and heading_error <= reach_heading
            if not (near or in_corridor):
                return wx, wy, gh
            state.stage += 1
        return goal_pose

    def _obstacle_rows(self, pose, obstacles) -> np.ndarray:
        cfg = self.config
        rows = np.tile(np.array([FAR, FAR, 0.5, 0.5, 1.0, 0.0]), (cfg.max_obstacles, 1))
        if obstacles.shape[0]:
            reach = max(self.max_speed, self.reverse_speed) * cfg.horizon * self.block * self.spec.dt
            reach += 0.5 * self.spec.length + self.circle_radius + cfg.margin
            dist = box_distance(np.array([[pose[0], pose[1]]]), obstacles)[0]
            order = np.argsort(dist)
            order = order[dist[order] <= reach][: cfg.max_obstacles]
            rows[: order.size] = obstacles[order]
        return rows

    def _needed(self, x0: np.ndarray, obst: np.ndarray) -> np.ndarray:
        """Clearance ``[circles, M]`` each circle must keep from each box over the horizon.

        The full clearance, except where the car is already closer (a start pose next to a
        wall, or a contact): there it must not get any closer. A circle centre inside a box (the
        footprint overlaps it) must get out (need 0): infeasible within the horizon, so the
        solver fails and the row falls back."""
        need = np.full((self.config.circles, obst.shape[0]), self._clearance_needed)
        c, s = math.cos(x0[2]), math.sin(x0[2])
        for ci, off in enumerate(self.circle_offsets):
            for j in range(obst.shape[0]):
                if obst[j, 0] >= 0.5 * FAR:
                    continue
                now = float(self._clearance_fn(x0[0] + off * c, x0[1] + off * s, obst[j]))
                need[ci, j] = min(need[ci, j], max(now - 1e-3, 0.0))
        return need

    def _decide(self, row, state: _RowState, obs, goal, slot, obstacles):
        cfg, spec = self.config, self.spec
        n = cfg.horizon
        x, y, heading, speed = pose_and_speed(obs)
        gh = math.atan2(float(goal[5]), float(goal[4]))
        target = np.array(self._target(state, (x, y, heading), (float(goal[0]), float(goal[1]), gh), obstacles))
        # the heading target is unwrapped next to the car's heading, so 1 - cos and the
        # continuous heading state agree
        target[2] = heading + float(wrap_angle(target[2] - heading))
        x0 = np.array([x, y, heading, speed])
        u_prev = state.last_action if state.last_action is not None else np.zeros(2)
        obst = self._obstacle_rows((x, y), obstacles)
        p = np.concatenate([x0, target, u_prev, obst.T.ravel(order="F"),
                            self._needed(x0, obst).ravel(order="F")])
        if state.u is None:  # cold start: hold still
            us = np.zeros((2, n))
            xs = np.tile(x0[:, None], (1, n + 1))
        else:  # warm start: the previous solution, shifted when a knot is one decision
            us, xs = state.u.copy(), state.x.copy()
            if self.block == 1 and not state.unfinished:  # an unfinished iterate was not acted on
                us = np.concatenate([us[:, 1:], us[:, -1:]], axis=1)
                xs = np.concatenate([xs[:, 1:], xs[:, -1:]], axis=1)
            ref = float(xs[2, 0])
            xs[2] += (heading - ref) - float(wrap_angle(heading - ref))  # same 2*pi branch
            xs[:, 0] = x0
        z0 = np.concatenate([xs.ravel(order="F"), us.ravel(order="F")])
        solver = self._cold_solver if state.u is None or state.unfinished else self._solver
        sol = solver(x0=z0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        stats = solver.stats()
        self.last_stats = stats
        z = np.asarray(sol["x"], dtype=float).ravel()
        gval = np.asarray(sol["g"], dtype=float).ravel()
        violation = float(max(np.max(self._lbg - gval, initial=0.0), np.max(gval - self._ubg, initial=0.0)))
        # Converged, or stopped by the time / iteration limit at a feasible iterate that IPOPT
        # did move (iteration 0 is only the warm start handed back).
        ok = bool(stats.get("success", False)) or (
            stats.get("return_status") in ("Solved_To_Acceptable_Level", "Maximum_CpuTime_Exceeded",
                                           "Maximum_Iterations_Exceeded")
            and violation <= 1e-3 and int(stats.get("iter_count", 0)) > 0)
        if not ok or not np.isfinite(z).all():
            limited = stats.get("return_status") in ("Maximum_CpuTime_Exceeded", "Maximum_Iterations_Exceeded")
            if cfg.carry_iterate and limited and np.isfinite(z).all() and int(stats.get("iter_count", 0)) > 0:
                state.x = z[: self._nx].reshape(4, n + 1, order="F")
                state.u = z[self._nx:].reshape(2, n, order="F")
                state.unfinished = True
            else:
                state.u = state.x = None
                state.unfinished = False
            action = spec.brake(speed)
            state.last_action = action
            return action, True
        state.x = z[: self._nx].reshape(4, n + 1, order="F")
        state.u = z[self._nx:].reshape(2, n, order="F")
        state.unfinished = False
        action = np.clip(state.u[:, 0], -1.0, 1.0)
        state.last_action = action
        return action, False
