"""Seeded parking-lot layouts: walls, parked cars, pillars, the target slot and a start pose.

Each scenario is a function ``(rng, clearance, car) -> Layout`` registered in ``SCENARIOS``.
``clearance`` is the difficulty knob: free space (m) between the car and the slot boundary,
summed over both sides (a bay is ``car.width + clearance`` wide).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from torchrl_park.envs.dynamics import CarDynamics
from torchrl_park.envs.geometry import boxes_overlap, make_box

WALL_THICKNESS = 1.0
PILLAR_SIZE = 0.6


@dataclass
class Layout:
    """One episode's lot. Boxes use the ``(cx, cy, half_length, half_width, cos h, sin h)`` rows."""

    extent: tuple[float, float]
    """Inner half-size (x, y) of the walled lot (m); the lot is centred on the origin."""
    walls: np.ndarray
    """[4, 6] wall boxes (outside the inner extent)."""
    obstacles: np.ndarray
    """[K, 6] parked cars and pillars."""
    goal_slot: np.ndarray
    """[6] the target slot; the goal pose is its centre and heading."""
    start: np.ndarray
    """[3] start pose x, y, heading."""

    @property
    def all_obstacles(self) -> np.ndarray:
        return np.concatenate([self.walls, self.obstacles.reshape(-1, 6)], axis=0)


@dataclass(frozen=True)
class ScenarioSpec:
    build: Callable[[np.random.Generator, float, CarDynamics], Layout]
    default_clearance: float
    min_clearance: float
    max_obstacles: Callable[[float, CarDynamics], int]
    description: str


def _walls(half_x: float, half_y: float) -> np.ndarray:
    t = WALL_THICKNESS
    return np.stack([
        make_box(0.0, half_y + t / 2, 2 * half_x + 2 * t, t, 0.0),
        make_box(0.0, -half_y - t / 2, 2 * half_x + 2 * t, t, 0.0),
        make_box(half_x + t / 2, 0.0, 2 * half_y + 2 * t, t, math.pi / 2),
        make_box(-half_x - t / 2, 0.0, 2 * half_y + 2 * t, t, math.pi / 2),
    ])


def _parked_car(rng: np.random.Generator, cx: float, cy: float, heading: float, car: CarDynamics,
                lateral_room: float, jitter: float) -> np.ndarray:
    """A parked car in a bay, jittered within the room it has (never beyond the bay)."""
    room = max(lateral_room, 0.0)
    lateral = rng.uniform(-0.5, 0.5) * room * jitter
    longitudinal = rng.uniform(-0.15, 0.15) * jitter
    yaw = math.radians(rng.uniform(-2.0, 2.0)) * jitter
    flip = math.pi if rng.random() < 0.5 else 0.0  # nose in or out
    c, s = math.cos(heading), math.sin(heading)
    x = cx + longitudinal * c - lateral * s
    y = cy + longitudinal * s + lateral * c
    return make_box(x, y, car.length, car.width, heading + yaw + flip)


def _aisle_start(rng: np.random.Generator, x_range: tuple[float, float], y_range: tuple[float, float],
                 heading_range: tuple[float, float]) -> np.ndarray:
    return np.array([rng.uniform(*x_range), rng.uniform(*y_range), rng.uniform(*heading_range)])


def _bay_row_count(half_x: float, bay_width: float) -> int:
    return int((2 * half_x - 2.0) // bay_width)


# ---------------------------------------------------------------- scenarios

def _empty(rng: np.random.Generator, clearance: float, car: CarDynamics) -> Layout:
    half_x, half_y = 20.0, 15.0
    heading = rng.uniform(-math.pi, math.pi)
    slot = make_box(rng.uniform(-12, 12), rng.uniform(-8, 8), car.length + clearance,
                    car.width + clearance, heading)
    for _ in range(100):
        start = _aisle_start(rng, (-14, 14), (-10, 10), (-math.pi, math.pi))
        if math.hypot(start[0] - slot[0], start[1] - slot[1]) >= 8.0:
            break
    return Layout((half_x, half_y), _walls(half_x, half_y), np.zeros((0, 6)), slot, start)


def _bay_rows(rng, clearance, car, *, pillars: bool, occupancy: float) -> Layout:
    """Two rows of perpendicular bays (top and bottom walls) around a central aisle."""
    half_x, half_y = 20.0, 15.0
    bay_width = car.width + clearance
    bay_depth = car.length + 0.8
    n = _bay_row_count(half_x, bay_width)
    x0 = -0.5 * n * bay_width
    rows = [(half_y - bay_depth / 2, math.pi / 2), (-half_y + bay_depth / 2, -math.pi / 2)]
    # With pillars the target is always in the top (garage) row.
    target_row = 0 if pillars else int(rng.integers(2))
    target_bay = int(rng.integers(1, n - 1))
    obstacles = []
    slot = None
    for r, (cy, heading) in enumerate(rows):
        for b in range(n):
            cx = x0 + (b + 0.5) * bay_width
            if r == target_row and b == target_bay:
                # Pillars on the bay's boundaries eat half a pillar into it on each side.
                slot_width = bay_width - (PILLAR_SIZE if pillars else 0.0)
                slot = make_box(cx, cy, bay_depth, slot_width, heading)
                continue
            neighbour = r == target_row and abs(b - target_bay) == 1
            if neighbour or rng.random() < occupancy:
                obstacles.append(_parked_car(rng, cx, cy, heading, car, clearance - 0.2, 1.0))
    if pillars:
        # Pillars stand on bay boundaries at the mouth of the garage row: always on both sides of
        # the target bay, elsewhere every third boundary.
        cy_mouth = half_y - bay_depth + PILLAR_SIZE / 2
        for k in range(n + 1):
            if k in (target_bay, target_bay + 1) or k % 3 == 0:
                obstacles.append(make_box(x0 + k * bay_width, cy_mouth, PILLAR_SIZE, PILLAR_SIZE, 0.0))
    aisle = half_y - bay_depth - 3.0
    start = _aisle_start(rng, (-half_x + 5, half_x - 5), (-aisle, aisle), (-math.pi, math.pi))
    obstacles = np.stack(obstacles) if obstacles else np.zeros((0, 6))
    return Layout((half_x, half_y), _walls(half_x, half_y), obstacles, slot, start)


def _perpendicular(rng, clearance, car):
    return _bay_rows(rng, clearance, car, pillars=False, occupancy=0.7)


def _pillars(rng, clearance, car):
    return _bay_rows(rng, clearance, car, pillars=True, occupancy=0.7)


def _parallel(rng: np.random.Generator, clearance: float, car: CarDynamics) -> Layout:
    """A street with kerbside parking on both sides; the gap is in the bottom (right-hand) row."""
    half_x, half_y = 20.0, 6.5
    kerb_gap = 0.3
    gap_length = car.length + clearance
    row_y = -half_y + kerb_gap + car.width / 2
    # The gap sits anywhere along the middle of the street; parked cars fill both sides of it
    # with random bumper-to-bumper spacing.
    slot_x = rng.uniform(-half_x + 9.0, half_x - 9.0)
    slot = make_box(slot_x, row_y, gap_length, car.width + 2 * kerb_gap, 0.0)
    obstacles = []
    for direction in (-1.0, 1.0):
        edge = slot_x + direction * gap_length / 2
        while True:
            near = edge + direction * rng.uniform(0.1, 0.3)  # keeps jitter out of the gap
            centre = near + direction * car.length / 2
            if abs(centre) + car.length / 2 > half_x - 0.3:
                break
            obstacles.append(make_box(centre, row_y + rng.uniform(-0.1, 0.1), car.length, car.width,
                                      math.radians(rng.uniform(-1.5, 1.5))))
            edge = near + direction * (car.length + rng.uniform(0.6, 1.6))
    # Opposite kerb: parked cars too, with random gaps (not a target).
    x = -half_x + rng.uniform(0.3, 2.0)
    while x + car.length < half_x - 0.3:
        if rng.random() < 0.7:
            obstacles.append(make_box(x + car.length / 2, half_y - kerb_gap - car.width / 2,
                                      car.length, car.width, math.pi))
        x += car.length + rng.uniform(0.8, 1.6)
    lane_y = row_y + car.width / 2 + 2.0
    # Start in the lane, upstream of the gap, roughly aligned with the street.
    start = _aisle_start(rng, (max(-half_x + 3.0, slot_x - 14), slot_x - 3),
                         (lane_y, lane_y + 1.2), (-math.radians(10), math.radians(10)))
    obstacles = np.stack(obstacles) if obstacles else np.zeros((0, 6))
    return Layout((half_x, half_y), _walls(half_x, half_y), obstacles, slot, start)


def _rows_capacity(clearance: float, car: CarDynamics, pillars: bool) -> int:
    n = _bay_row_count(20.0, car.width + clearance)
    return 4 + 2 * n - 1 + ((n + 1) if pillars else 0)


def _parallel_capacity(clearance: float, car: CarDynamics) -> int:
    return 4 + int(40.0 // (car.length + 0.6)) + int(40.0 // (car.length + 0.8))


SCENARIOS: dict[str, ScenarioSpec] = {
    "empty": ScenarioSpec(_empty, 0.8, 0.2, lambda c, car: 4,
                          "walled 40x30 m lot, no obstacles, a marked slot anywhere"),
    "perpendicular": ScenarioSpec(_perpendicular, 0.9, 0.3,
                                  lambda c, car: _rows_capacity(c, car, False),
                                  "two rows of nose-in bays, ~70% occupied, neighbours of the target always occupied"),
    "parallel": ScenarioSpec(_parallel, 1.6, 0.6, _parallel_capacity,
                             "a street with kerbside parking; a gap of car length + clearance"),
    "pillars": ScenarioSpec(_pillars, 1.3, 0.8, lambda c, car: _rows_capacity(c, car, True),
                            "garage row whose target bay is flanked by 0.6 m pillars at its mouth"),
}


LOT_DESCRIPTION = {
    "empty": "the 40 x 30 m walled lot (the slot must lie inside it whatever its heading)",
    "perpendicular": "the 40 x 30 m lot with two rows of bays (car width + clearance wide, "
                     "car length + 0.8 m deep, at least 3 per 38 m row) around an aisle",
    "pillars": "the 40 x 30 m garage with two rows of bays (car width + clearance wide, car "
               "length + 0.8 m deep, at least 3 per 38 m row) around an aisle",
    "parallel": "the 40 x 13 m street (a start lane between both kerbside rows, and room "
                "upstream of the gap)",
}


def car_fit_problem(name: str, clearance: float, car: CarDynamics) -> str | None:
    """Why the car cannot be placed in scenario ``name`` with ``clearance``, or None if it can.

    Checked up front (``ParkingConfig``, ``build_layout``) so an oversized car is a clear
    ValueError rather than NumPy's ``low >= high`` deep inside a layout draw.
    """
    if name == "empty":
        half_diagonal = math.hypot(car.length + clearance, car.width + clearance) / 2
        if half_diagonal > 7.0:  # slot centres reach 12 m / 8 m of the 20 m / 15 m half-sizes
            return f"the slot's half-diagonal is {half_diagonal:.2f} m (at most 7 m)"
    elif name in ("perpendicular", "pillars"):
        bays = _bay_row_count(20.0, car.width + clearance)
        if bays < 3:
            return f"{bays} bay(s) of {car.width + clearance:.2f} m fit a row (at least 3 needed)"
        bay_depth = car.length + 0.8
        aisle = 2 * (15.0 - bay_depth)
        if 15.0 - bay_depth - 3.0 < 0 or aisle < car.width + 0.6:
            return (f"bays {bay_depth:.2f} m deep leave a {aisle:.2f} m aisle (the car needs "
                    f"length <= 11.2 m and width + 0.6 m <= aisle)")
    elif name == "parallel":
        if car.width > 3.9:
            return f"a {car.width:.2f} m wide car leaves no free start lane (width <= 3.9 m)"
        if car.length > 11.4:
            return (f"a {car.length:.2f} m long car does not fit between the wall and the gap "
                    f"(length <= 11.4 m)")
    return None


def check_car_fits(name: str, clearance: float | None, car: CarDynamics) -> None:
    """Raise ValueError naming the car size and the lot when ``car_fit_problem`` finds one."""
    spec = get_scenario(name)
    clearance = spec.default_clearance if clearance is None else clearance
    problem = car_fit_problem(name, clearance, car)
    if problem is not None:
        raise ValueError(
            f"a car of {car.length:g} x {car.width:g} m (CarDynamics length x width) with "
            f"slot_clearance {clearance:g} m does not fit scenario {name!r}, "
            f"{LOT_DESCRIPTION[name]}: {problem}")


def get_scenario(name: str) -> ScenarioSpec:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; allowed: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


def build_layout(name: str, rng: np.random.Generator, clearance: float | None,
                 car: CarDynamics) -> Layout:
    """Draw a layout of scenario ``name``; redraws (same stream) until the start pose is free."""
    spec = get_scenario(name)
    clearance = spec.default_clearance if clearance is None else clearance
    if not (math.isfinite(clearance) and spec.min_clearance <= clearance <= 3.0):
        raise ValueError(
            f"slot_clearance for scenario {name!r} must be in [{spec.min_clearance}, 3.0] m, got {clearance!r}"
        )
    check_car_fits(name, clearance, car)
    for _ in range(1000):
        layout = spec.build(rng, clearance, car)
        if start_is_free(layout, car):
            return layout
    raise ValueError(  # pragma: no cover - check_car_fits is meant to catch this first
        f"scenario {name!r} ({LOT_DESCRIPTION[name]}) found no free start pose in 1000 draws "
        f"for a car of {car.length:g} x {car.width:g} m with slot_clearance {clearance:g} m")


def start_is_free(layout: Layout, car: CarDynamics, margin: float = 0.3) -> bool:
    """Whether the start footprint keeps at least ``margin`` clear of every obstacle and wall."""
    start_box = make_box(layout.start[0], layout.start[1], car.length, car.width, layout.start[2])
    return not bool(boxes_overlap(start_box[None], layout.all_obstacles, margin).any())
