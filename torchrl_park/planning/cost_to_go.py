"""Obstacle-aware, non-holonomic cost-to-go: a value table over an (x, y, heading) lattice.

Why: a sampling MPC that only sees the distance-to-goal reward is myopic in a cluttered lot
(it reverses into the bay nose-out, stalls behind parked cars, stops beside the slot). The
table ``V`` tells it how many metres of driving (forward and reverse arcs of the car's own
turning radius, plus a penalty per change of direction) are still needed from any pose,
around the obstacles, so the planner can score the end of its horizon by ``-w V``.

The lattice lives in the *goal frame* (goal at the origin, goal heading 0), so the goal is a
cell centre and the goal heading a lattice heading for every episode, and the motion
primitives' cell shifts are the same for every env-batch element. ``V`` is computed by
batched value iteration (Jacobi sweeps over whole tensors; the Python loops run over headings
and primitives, never over cells). Destinations are interpolated bilinearly over the
*feasible* corners only, so a tight bay next to infeasible cells is still reachable.

``V [B, 2, H, n, n]``: gear (0 = last motion forward, 1 = reverse; switching costs
``switch_penalty``), heading, y row, x column.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.planning.compiled import compile_backend, compiled_function
from torchrl_park.planning.geometry import boxes_overlap


@dataclass(frozen=True)
class CostToGoConfig:
    """Lattice and motion-primitive settings of the cost-to-go table."""

    cell_size: float = 0.5
    """Lattice spacing in x and y (m)."""
    headings: int = 16
    """Lattice headings over a full turn; one turning primitive changes the heading by one step."""
    extent: float = 20.0
    """Half-size (m) of the square domain around the goal (goal frame); poses outside are
    clamped to its border plus their distance to it."""
    reverse_factor: float = 1.5
    """Cost per metre of reverse driving, relative to forward."""
    switch_penalty: float = 3.0
    """Cost (m) of a change of direction (forward <-> reverse)."""
    margin: float = -0.2
    """Extra metres around the car footprint when marking lattice poses as infeasible (negative
    shrinks it: the lattice is coarse, the planner's own collision test stays exact)."""
    length_margin: float | None = None
    """Margin on the footprint's half-length instead of ``margin`` (None = same as ``margin``)."""
    small_obstacle: float = 1.0
    """Obstacles whose larger half-extent is below this (m; pillars, posts) are tested against
    the full footprint (margin ``max(margin, 0)``): shrinking the lattice car would let coarse
    paths cut past them, whereas the slack is needed next to long obstacles (parked cars)."""
    bilinear: bool = False
    """Interpolate destinations bilinearly over feasible corners (True) or take the nearest cell
    (False, default: ~4x cheaper per sweep, converges in ~30 sweeps instead of >100, and the
    bilinear scheme's numerical diffusion inflates long paths)."""
    goal_tolerance: tuple[float, float] = (0.3, 0.3)
    """Half-size (along, across the goal heading) of the goal region when no slot box is given;
    with a slot, the region is the poses whose footprint lies in the slot."""
    goal_min_across: float = 0.25
    """The goal region spans at least this far across the goal heading (m): a lateral offset
    the lattice's full-lock arcs can only fix by a back-and-forth, while the real car (and the
    running goal reward) fixes it with a gentle S-curve."""
    creep: bool = True
    """Add one-cell straight forward / reverse primitives at the headings where a cell step is
    exact (along the lattice axes, so the goal heading included): a fine final approach
    without the sideways slides that rounding would create at diagonal headings."""
    min_support: float = 0.3
    """Smallest interpolation weight on feasible corners for a destination to count as free."""
    max_iterations: int = 150
    """Cap on value-iteration sweeps (each sweep extends paths by one primitive)."""
    tolerance: float = 1e-3
    """Sweeps stop when no value changes by more than this (checked every few sweeps)."""
    unreachable: float = 200.0
    """Value of infeasible / unreachable poses (m); lookups are capped at it."""
    wheelbase: float = field(default_factory=lambda: CarDynamics().wheelbase)
    """Wheelbase (m) of the primitives' bicycle."""
    max_steering: float = field(default_factory=lambda: CarDynamics().max_steering)
    """Steering angle (rad) of the turning primitives."""

    def __post_init__(self):
        if not (math.isfinite(self.cell_size) and self.cell_size > 0):
            raise ValueError(f"CostToGoConfig.cell_size must be > 0, got {self.cell_size}")
        if int(self.headings) < 4:
            raise ValueError(f"CostToGoConfig.headings must be >= 4, got {self.headings}")
        if not self.extent > 2 * self.cell_size:
            raise ValueError(f"CostToGoConfig.extent must be > 2 * cell_size, got {self.extent}")
        if self.reverse_factor < 1 or self.switch_penalty < 0 or not self.margin > -0.5:
            raise ValueError("CostToGoConfig.reverse_factor must be >= 1, switch_penalty >= 0 and margin > -0.5")
        if len(self.goal_tolerance) != 2 or min(self.goal_tolerance) < 0:
            raise ValueError(f"CostToGoConfig.goal_tolerance must be two values >= 0, got {self.goal_tolerance}")
        if not 0 < self.min_support <= 1:
            raise ValueError(f"CostToGoConfig.min_support must be in (0, 1], got {self.min_support}")
        if self.length_margin is not None and not self.length_margin > -0.5:
            raise ValueError(f"CostToGoConfig.length_margin must be > -0.5 or None, got {self.length_margin}")
        if int(self.max_iterations) < 1 or not self.unreachable > 0:
            raise ValueError("CostToGoConfig.max_iterations must be >= 1 and unreachable > 0")
        if not (0 < self.max_steering < math.pi / 2 and self.wheelbase > 0):
            raise ValueError("CostToGoConfig.max_steering must be in (0, pi/2) and wheelbase > 0")

    @property
    def size(self) -> int:
        """Cells per axis (odd, the goal is the centre cell)."""
        return 2 * int(math.ceil(self.extent / self.cell_size)) + 1


def motion_primitives(config: CostToGoConfig) -> list[tuple[int, int, float, float, float]]:
    """``(direction, heading_step, dx, dy, length)`` per primitive, from heading 0.

    Forward / reverse arcs at full left, straight and full right steering; an arc turns the
    heading by exactly one lattice step (the kinematic bicycle with slip angle
    ``atan(tan(delta) / 2)`` about the footprint centre, integrated numerically), the straight
    one has the same length; plus a one-cell straight creep each way (without it, rounding to
    the lattice would only reach the goal from every third cell along a straight approach).
    """
    delta = 2 * math.pi / config.headings
    tan_d = math.tan(config.max_steering)
    beta = math.atan(0.5 * tan_d)
    curvature = math.cos(beta) * tan_d / config.wheelbase  # heading change per metre
    length = delta / curvature
    out = []
    steps = 400
    ds = length / steps
    for direction in (1, -1):
        for turn in (1, 0, -1):
            x = y = th = 0.0
            b = turn * beta
            for _ in range(steps):  # midpoint rule, 400 tiny steps, once per config
                mid = th + 0.5 * direction * ds * turn * curvature
                x += direction * ds * math.cos(mid + b)
                y += direction * ds * math.sin(mid + b)
                th += direction * ds * turn * curvature
            out.append((direction, direction * turn, x, y, length))
    for direction in ((1, -1) if config.creep else ()):  # one-cell creep, so straight approaches are not aliased by rounding
        out.append((direction, 0, direction * config.cell_size, 0.0, config.cell_size))
    return out


def to_goal_frame(states: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``(x, y, heading)`` of ``states [B, Q, >=6]`` relative to ``goal [B, 6]`` (x, y, ., ., cos, sin)."""
    gx, gy, gc, gs = goal[:, None, 0], goal[:, None, 1], goal[:, None, 4], goal[:, None, 5]
    norm = torch.sqrt(gc * gc + gs * gs).clamp_min(1e-9)
    gc, gs = gc / norm, gs / norm
    dx, dy = states[..., 0] - gx, states[..., 1] - gy
    x = dx * gc + dy * gs
    y = -dx * gs + dy * gc
    c, s = states[..., 4], states[..., 5]
    heading = torch.atan2(s * gc - c * gs, c * gc + s * gs)
    return torch.stack([x, y, heading], dim=-1)


def boxes_to_goal_frame(boxes: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Oriented boxes ``[B, M, 6]`` expressed in the goal frame of ``goal [B, 6]``."""
    pose = to_goal_frame(boxes, goal)
    return torch.stack([pose[..., 0], pose[..., 1], boxes[..., 2], boxes[..., 3],
                        torch.cos(pose[..., 2]), torch.sin(pose[..., 2])], dim=-1)


class CostToGo:
    """Per-episode cost-to-go tables for a batch of envs, cached on (goal, obstacles, slot).

    ``update(goal, obstacles, mask, slot)`` recomputes only the batch elements whose inputs
    changed (a new episode); ``lookup(states, speed)`` is the cheap interpolated read the
    planners call on predicted states.
    """

    def __init__(self, config: CostToGoConfig | None = None, car_length: float | None = None,
                 car_width: float | None = None, device="cpu", dtype=torch.float32, compile=False):
        self.config = config or CostToGoConfig()
        backend = compile_backend(compile)
        # The lookup's arithmetic, eager or compiled with the planner's ``compile`` backend.
        self._interpolate = interpolate_values if backend is None else compiled_function(interpolate_values, backend)
        dyn = CarDynamics()
        self.car_length = dyn.length if car_length is None else float(car_length)
        self.car_width = dyn.width if car_width is None else float(car_width)
        self.device = torch.device(device)
        self.dtype = dtype
        self.values: torch.Tensor | None = None  # [B, 2, H, n, n]
        self.feasible: torch.Tensor | None = None  # [B, H, n, n] bool
        self._key: torch.Tensor | None = None
        self._goal: torch.Tensor | None = None
        self.wheelbase: torch.Tensor | None = None  # [B] float64: the lattice car each row's table was built for
        self.margin_growth: torch.Tensor | None = None  # [B] float64: metres added to the footprint margins
        self.recomputed = 0  # batch elements computed so far (diagnostics / tests)
        self.last_iterations = 0
        self._primitives = motion_primitives(self.config)

    # ---------------------------------------------------------------- cache

    @staticmethod
    def _cache_key(goal, obstacles, mask, slot) -> torch.Tensor:
        parts = [goal.reshape(goal.shape[0], -1)]
        if obstacles is not None:
            obs = obstacles
            if mask is not None:
                obs = obs * mask[..., None].to(obs.dtype)
            parts.append(obs.reshape(goal.shape[0], -1))
        if slot is not None:
            parts.append(slot.reshape(goal.shape[0], -1))
        return torch.cat(parts, dim=-1).to(torch.float64)

    def keep_rows(self, index: torch.Tensor) -> None:
        """Keep the tables of batch rows ``index`` only (their new order), so a caller that
        stops planning for finished episodes does not trigger a recomputation."""
        for name in ("values", "feasible", "_key", "_goal", "wheelbase", "margin_growth"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value[index.to(value.device)])

    def update(self, goal: torch.Tensor, obstacles: torch.Tensor | None = None,
               obstacles_mask: torch.Tensor | None = None, slot: torch.Tensor | None = None,
               wheelbase: torch.Tensor | None = None, margin_growth: torch.Tensor | None = None) -> torch.Tensor:
        """Make the tables match ``goal [B, 6]``, ``obstacles [B, M, 6]``, ``slot [B, 6]`` and
        the lattice car: ``wheelbase [B]`` per row (None: the config's), so a planner that
        learns the car's turning circle can have each row's arcs follow it, and
        ``margin_growth [B]`` (m, >= 0; None: 0) added to the config's footprint margins, so a
        planner whose collision margin grows can have the lattice plan for that footprint.

        Returns the ``[B]`` bool of the elements that were recomputed.
        """
        if goal.dim() != 2 or goal.shape[-1] != 6:
            raise ValueError(f"goal must be [B, 6], got {tuple(goal.shape)}")
        b = goal.shape[0]
        key = self._cache_key(goal, obstacles, obstacles_mask, slot)
        wheelbase = self._check_wheelbase(wheelbase, b)
        growth = self._check_growth(margin_growth, b)
        if self._key is None or self._key.shape != key.shape or self.values is None:
            stale = torch.ones(b, dtype=torch.bool)
        else:
            stale = ((self._key - key).abs().amax(-1) > 1e-6).cpu() | ((self.wheelbase - wheelbase).abs() > 1e-6) \
                | ((self.margin_growth - growth).abs() > 1e-9)
        if bool(stale.any()):
            if self.values is None or self.values.shape[0] != b:
                self.values = torch.empty(b, 2, self.config.headings, self.config.size, self.config.size,
                                          device=self.device, dtype=self.dtype)
                self.feasible = torch.empty(b, self.config.headings, self.config.size, self.config.size,
                                            device=self.device, dtype=torch.bool)
            elif self.values.is_inference() and not torch.is_inference_mode_enabled():
                # tables built under a planner's inference_mode, updated outside it: a normal copy
                self.values, self.feasible = self.values.clone(), self.feasible.clone()
            # Rows of one lattice car and footprint share their primitives: one batched solve each.
            for car, grow in torch.unique(torch.stack([wheelbase, growth], -1)[stale], dim=0).tolist():
                idx = (stale & (wheelbase == car) & (growth == grow)).nonzero().squeeze(-1).to(goal.device)
                sub = lambda t, idx=idx: None if t is None else t.index_select(0, idx)  # noqa: E731
                primitives = self._primitives if abs(car - self.config.wheelbase) <= 1e-6 else motion_primitives(
                    dataclasses.replace(self.config, wheelbase=car))
                values, feasible = self.compute(sub(goal), sub(obstacles), sub(obstacles_mask), sub(slot),
                                                primitives=primitives, margin_growth=grow)
                self.values[idx.to(self.device)] = values
                self.feasible[idx.to(self.device)] = feasible
            self.recomputed += int(stale.sum())
        self._key = key
        self.wheelbase = wheelbase
        self.margin_growth = growth
        self._goal = goal.to(self.device, self.dtype).clone()
        return stale

    def _check_wheelbase(self, wheelbase, b: int) -> torch.Tensor:
        if wheelbase is None:
            return torch.full((b,), float(self.config.wheelbase), dtype=torch.float64)
        if not torch.is_tensor(wheelbase) or wheelbase.shape != (b,):
            raise ValueError(f"wheelbase must be a tensor [{b}] (one lattice car per row) or None, got "
                             f"{type(wheelbase).__name__} {tuple(getattr(wheelbase, 'shape', ()))}")
        wheelbase = wheelbase.detach().to("cpu", torch.float64)
        if not (torch.isfinite(wheelbase).all() and (wheelbase > 0).all()):
            raise ValueError(f"wheelbase must be finite and > 0, got {wheelbase.tolist()}")
        return wheelbase

    @staticmethod
    def _check_growth(growth, b: int) -> torch.Tensor:
        if growth is None:
            return torch.zeros(b, dtype=torch.float64)
        if not torch.is_tensor(growth) or growth.shape != (b,):
            raise ValueError(f"margin_growth must be a tensor [{b}] (metres per row) or None, got "
                             f"{type(growth).__name__} {tuple(getattr(growth, 'shape', ()))}")
        growth = growth.detach().to("cpu", torch.float64)
        if not (torch.isfinite(growth).all() and (growth >= 0).all()):
            raise ValueError(f"margin_growth must be finite and >= 0, got {growth.tolist()}")
        return growth

    # ---------------------------------------------------------------- table

    def lattice_poses(self) -> torch.Tensor:
        """``[H, n, n, 3]`` goal-frame (x, y, heading) of every lattice cell centre."""
        cfg = self.config
        n = cfg.size
        coords = (torch.arange(n, device=self.device, dtype=self.dtype) - n // 2) * cfg.cell_size
        headings = torch.arange(cfg.headings, device=self.device, dtype=self.dtype) * (2 * math.pi / cfg.headings)
        hh, yy, xx = torch.meshgrid(headings, coords, coords, indexing="ij")
        return torch.stack([xx, yy, hh], dim=-1)

    def _feasibility(self, obstacles, mask, margin_growth: float = 0.0) -> torch.Tensor:
        """``[B, H, n, n]``: the margin-grown footprint at the cell pose touches no obstacle
        (the config's margins plus ``margin_growth``)."""
        cfg = self.config
        poses = self.lattice_poses()  # [H, n, n, 3]
        b = obstacles.shape[0] if obstacles is not None else 1
        n = cfg.size
        free = torch.ones(b, cfg.headings, n, n, dtype=torch.bool, device=self.device)
        if obstacles is None or obstacles.shape[1] == 0:
            return free
        margin = cfg.margin + margin_growth
        length_margin = (cfg.margin if cfg.length_margin is None else cfg.length_margin) + margin_growth
        real = torch.ones(obstacles.shape[:2], dtype=torch.bool, device=self.device) if mask is None else mask
        small = obstacles[..., 2:4].amax(-1) < cfg.small_obstacle
        groups = [(real & ~small, length_margin, margin), (real & small, max(length_margin, 0.0), max(margin, 0.0))]
        for h in range(cfg.headings):  # a loop over headings only; cells are one tensor
            p = poses[h].reshape(-1, 3)
            hit = torch.zeros(b, p.shape[0], dtype=torch.bool, device=self.device)
            for group, dl, dw in groups:
                if not bool(group.any()):
                    continue
                ego = torch.stack([p[:, 0], p[:, 1], torch.full_like(p[:, 0], 0.5 * self.car_length + dl),
                                   torch.full_like(p[:, 0], 0.5 * self.car_width + dw),
                                   torch.cos(p[:, 2]), torch.sin(p[:, 2])], dim=-1)
                hit |= boxes_overlap(ego[None].expand(b, -1, 6), obstacles[:, None], group[:, None])
            free[:, h] = ~hit.view(b, n, n)
        return free

    def _goal_region(self, slot_local: torch.Tensor | None, b: int) -> torch.Tensor:
        """``[B, H, n, n]``: lattice poses that (nearly) pass the strict success test."""
        cfg = self.config
        poses = self.lattice_poses()
        x, y = poses[..., 0], poses[..., 1]
        region = torch.zeros(b, cfg.headings, cfg.size, cfg.size, dtype=torch.bool, device=self.device)
        half_cell = 0.5 * cfg.cell_size + 1e-6
        if slot_local is None:
            along = torch.full((b,), cfg.goal_tolerance[0], device=self.device, dtype=self.dtype)
            across = torch.full((b,), cfg.goal_tolerance[1], device=self.device, dtype=self.dtype)
            cx = cy = torch.zeros(b, device=self.device, dtype=self.dtype)
        else:
            along = (slot_local[:, 2] - 0.5 * self.car_length).clamp_min(0.0)
            across = (slot_local[:, 3] - 0.5 * self.car_width).clamp_min(0.0)
            cx, cy = slot_local[:, 0], slot_local[:, 1]
        along = along.clamp_min(half_cell)[:, None, None]
        across = across.clamp_min(cfg.goal_min_across + 1e-6)[:, None, None]
        inside = ((x[0] - cx[:, None, None]).abs() <= along) & ((y[0] - cy[:, None, None]).abs() <= across)
        inside |= (x[0].abs() < half_cell) & (y[0].abs() < half_cell)  # the goal cell itself
        region[:, 0] = inside
        return region

    def compute(self, goal: torch.Tensor, obstacles: torch.Tensor | None = None,
                obstacles_mask: torch.Tensor | None = None,
                slot: torch.Tensor | None = None, primitives=None,
                margin_growth: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Value iteration for ``goal [B, 6]``; returns ``V [B, 2, H, n, n]`` and feasibility
        ``[B, H, n, n]``. ``primitives``: ``motion_primitives`` of another lattice car (default:
        the config's); ``margin_growth``: metres added to the footprint margins."""
        cfg = self.config
        primitives = self._primitives if primitives is None else primitives
        goal = goal.to(self.device, self.dtype)
        b, n, nh = goal.shape[0], cfg.size, cfg.headings
        local_obs = None
        if obstacles is not None and obstacles.shape[-2] > 0:
            local_obs = boxes_to_goal_frame(obstacles.to(self.device, self.dtype), goal)
            obstacles_mask = None if obstacles_mask is None else obstacles_mask.to(self.device, torch.bool)
        free = self._feasibility(local_obs, obstacles_mask, float(margin_growth))
        if free.shape[0] != b:
            free = free.expand(b, -1, -1, -1).clone()
        slot_local = None if slot is None else boxes_to_goal_frame(slot.to(self.device, self.dtype)[:, None], goal)[:, 0]
        target = self._goal_region(slot_local, b) & free
        target[:, 0, n // 2, n // 2] = True  # the goal pose always counts, even if the model of the lot disagrees
        big = cfg.unreachable
        values = torch.full((b, 2, nh, n, n), big, device=self.device, dtype=self.dtype)
        values.masked_fill_(target[:, None], 0.0)

        # Per (heading, primitive): the destination heading, the four bilinear corners as
        # slices of the padded grid and their weights.
        pad = int(math.ceil(max(math.hypot(p[2], p[3]) for p in primitives) / cfg.cell_size)) + 2
        free_f = free.to(self.dtype)
        free_pad = torch.nn.functional.pad(free_f, (pad, pad, pad, pad))
        moves = []
        for h in range(nh):
            th = h * 2 * math.pi / nh
            c, s = math.cos(th), math.sin(th)
            for direction, step, px, py, length in primitives:
                sx = (c * px - s * py) / cfg.cell_size
                sy = (s * px + c * py) / cfg.cell_size
                creep = step == 0 and abs(length - cfg.cell_size) < 1e-9
                if creep and max(abs(sx - round(sx)), abs(sy - round(sy))) > 1e-3:
                    continue
                if not cfg.bilinear:
                    sx, sy = round(sx), round(sy)
                ix, iy = math.floor(sx), math.floor(sy)
                fx, fy = sx - ix, sy - iy
                corners = [(iy + dy, ix + dx, w) for dy, dx, w in
                           ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy))
                           if w > 1e-9]
                h2 = (h + step) % nh
                support = sum(w * free_pad[:, h2, pad + oy: pad + oy + n, pad + ox: pad + ox + n]
                              for oy, ox, w in corners)
                ok = (support >= cfg.min_support) & free[:, h]
                inv_support = torch.where(ok, 1.0 / support.clamp_min(1e-6), torch.zeros_like(support))
                gear = 0 if direction > 0 else 1
                cost = length * (1.0 if direction > 0 else cfg.reverse_factor)
                moves.append((h, h2, gear, cost, corners, inv_support, ok))
        switch = cfg.switch_penalty
        iterations = 0
        for iterations in range(1, cfg.max_iterations + 1):
            weighted = torch.nn.functional.pad(values * free_f[:, None], (pad, pad, pad, pad))
            new = values.clone()
            for h, h2, gear, cost, corners, inv_support, ok in moves:
                dest = sum(w * weighted[:, gear, h2, pad + oy: pad + oy + n, pad + ox: pad + ox + n]
                           for oy, ox, w in corners) * inv_support
                dest = torch.where(ok, dest, torch.full_like(dest, big)) + cost
                # same gear: no penalty; from the other gear: + switch penalty
                torch.minimum(new[:, gear, h], dest, out=new[:, gear, h])
                torch.minimum(new[:, 1 - gear, h], dest + switch, out=new[:, 1 - gear, h])
            new.clamp_max_(big)
            new.masked_fill_(~free[:, None], big)
            new.masked_fill_(target[:, None], 0.0)
            change = (new - values).abs().amax() if iterations % 4 == 0 else None
            values = new
            if change is not None and float(change) <= cfg.tolerance:
                break
        self.last_iterations = iterations
        return values, free

    # ---------------------------------------------------------------- lookup

    def lookup(self, states: torch.Tensor, speed: torch.Tensor | None = None,
               goal: torch.Tensor | None = None) -> torch.Tensor:
        """Cost-to-go ``[B, ...]`` of ``states [B, ..., 6]`` (batch element first).

        Interpolated over the 8 surrounding lattice corners (x, y, heading), using feasible
        corners only; ``unreachable`` where none is feasible or the state is not finite. The gear
        follows the sign of ``speed`` (``[B, ...]``; > 0.05 forward, < -0.05 reverse, else the
        cheaper one); without ``speed``, the cheaper gear.
        """
        if self.values is None:
            raise RuntimeError("CostToGo.lookup called before update()")
        cfg = self.config
        b = states.shape[0]
        if b != self.values.shape[0]:
            raise ValueError(f"states batch {b} does not match the table batch {self.values.shape[0]}")
        lead = states.shape[:-1]
        flat = states.reshape(b, -1, states.shape[-1]).to(self.dtype)
        goal = self._goal if goal is None else goal.to(self.device, self.dtype)
        sp = None if speed is None else speed.reshape(b, -1).to(self.dtype)
        value = self._interpolate(self.values, self.feasible, goal, flat, sp, cfg.size, cfg.headings,
                                  cfg.cell_size, cfg.unreachable)
        return value.reshape(lead)


def interpolate_values(values: torch.Tensor, feasible: torch.Tensor, goal: torch.Tensor, flat: torch.Tensor,
                       speed: torch.Tensor | None, n: int, nh: int, cell_size: float,
                       unreachable: float) -> torch.Tensor:
    """The arithmetic of :meth:`CostToGo.lookup`: the cost-to-go ``[B, Q]`` of ``flat [B, Q, 6]``
    in tables ``values [B, 2, H, n, n]`` / ``feasible [B, H, n, n]`` built for ``goal [B, 6]``,
    gear by ``speed [B, Q]`` (None: the cheaper one). A free function of tensors and the
    lattice's constants, so one compiled graph serves every table (``planning.compiled``)."""
    b = flat.shape[0]
    finite = torch.isfinite(flat).all(-1)
    # Non-finite states (a diverging model) must not become lattice indices: look up the
    # goal instead and mark them unreachable below.
    flat = torch.where(finite[..., None], flat, torch.zeros_like(flat))
    local = to_goal_frame(flat, goal)  # [B, Q, 3]
    half = n // 2
    gx = local[..., 0] / cell_size + half
    gy = local[..., 1] / cell_size + half
    cx, cy = gx.clamp(0, n - 1), gy.clamp(0, n - 1)
    outside = torch.hypot(gx - cx, gy - cy) * cell_size
    gh = torch.remainder(local[..., 2] / (2 * math.pi / nh), nh)
    x0 = cx.floor().clamp_max(n - 2)
    y0 = cy.floor().clamp_max(n - 2)
    h0 = gh.floor()
    fx, fy, fh = cx - x0, cy - y0, gh - h0
    x0, y0, h0 = x0.long(), y0.long(), h0.long() % nh
    h1 = (h0 + 1) % nh
    plane = n * n
    base_b = torch.arange(b, device=flat.device)[:, None]
    table = values.reshape(b, 2, nh * plane)
    free = feasible.reshape(b, nh * plane)
    num = torch.zeros(2, *gx.shape, device=flat.device, dtype=flat.dtype)
    den = torch.zeros_like(gx)
    for hi, wh in ((h0, 1 - fh), (h1, fh)):
        for dy, wy in ((0, 1 - fy), (1, fy)):
            for dx, wx in ((0, 1 - fx), (1, fx)):
                idx = hi * plane + (y0 + dy) * n + (x0 + dx)
                w = wh * wy * wx * free[base_b, idx].to(flat.dtype)
                den = den + w
                num = num + w * table[base_b, :, idx].movedim(-1, 0)
    supported = den > 1e-6
    v = num / den.clamp_min(1e-6)
    if speed is None:
        value = v.amin(0)
    else:
        value = torch.where(speed > 0.05, v[0], torch.where(speed < -0.05, v[1], v.amin(0)))
    value = torch.where(supported, value, torch.full_like(value, unreachable)) + outside
    value = value.clamp_max(unreachable)
    return torch.where(finite, value, torch.full_like(value, unreachable))


__all__ = ["CostToGo", "CostToGoConfig", "boxes_to_goal_frame", "interpolate_values", "motion_primitives",
           "to_goal_frame"]
