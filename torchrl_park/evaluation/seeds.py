"""Disjoint env-seed ranges: what the models train on, what is tuned on, what is reported.

Every env seed a run uses falls in exactly one range (``RANGES``; tested disjoint):

===================  ===========  ==============================================================
range                first seed   used for
===================  ===========  ==============================================================
tuning               0            choosing planner settings, horizons, noise levels
evaluation           1,000,000    reported episodes; training seed s gets its own episodes
                                  ``eval_seed(s) + i`` (``EVAL_STRIDE`` apart), so pooled
                                  intervals count unique episodes
calibration          2,000,000    data that calibrates a model's error bound (not for fitting)
training             3,000,000    the random transitions a model is fitted on (training seed s:
                                  collection seed ``training_data_seed(s)``)
report               4,000,000    held-out model error (multi-step error under each condition)
===================  ===========  ==============================================================

A collector seeded with ``s`` draws its lots from generators seeded by ``s`` (not one env seed
per episode), so a range is a block of starting seeds; blocks are ``RANGE_WIDTH`` wide.
"""

from __future__ import annotations

TUNING_SEED_BASE = 0
EVAL_SEED_BASE = 1_000_000
CALIBRATION_SEED_BASE = 2_000_000
TRAINING_SEED_BASE = 3_000_000
REPORT_SEED_BASE = 4_000_000
RANGE_WIDTH = 1_000_000
"""Every range is [base, base + RANGE_WIDTH)."""
EVAL_STRIDE = 10_000
"""Evaluation seeds of consecutive training seeds are this far apart (max episodes per job)."""
MAX_TRAINING_SEEDS = RANGE_WIDTH // EVAL_STRIDE
"""Training seeds 0 .. MAX_TRAINING_SEEDS - 1 keep every derived seed inside its range."""
RANGES = {"tuning": TUNING_SEED_BASE, "evaluation": EVAL_SEED_BASE, "calibration": CALIBRATION_SEED_BASE,
          "training": TRAINING_SEED_BASE, "report": REPORT_SEED_BASE}


def _check(training_seed: int) -> int:
    if isinstance(training_seed, bool) or not isinstance(training_seed, int) or not 0 <= training_seed < MAX_TRAINING_SEEDS:
        raise ValueError(f"training seed must be an int in [0, {MAX_TRAINING_SEEDS}), got {training_seed!r}")
    return training_seed


def eval_seed(training_seed: int) -> int:
    """First evaluation env seed of training seed ``s`` (``EVAL_SEED_BASE`` for seed 0)."""
    return EVAL_SEED_BASE + EVAL_STRIDE * _check(training_seed)


def training_data_seed(training_seed: int) -> int:
    """Collection seed of the random transitions training seed ``s`` fits on."""
    return TRAINING_SEED_BASE + EVAL_STRIDE * _check(training_seed)


def report_seed(training_seed: int) -> int:
    """Collection seed of the held-out transitions the model error is reported on."""
    return REPORT_SEED_BASE + EVAL_STRIDE * _check(training_seed)


def calibration_seed(training_seed: int) -> int:
    """Collection seed of calibration data (error bounds), never fitted on nor reported."""
    return CALIBRATION_SEED_BASE + EVAL_STRIDE * _check(training_seed)


def range_of(seed: int) -> str:
    """The name of the range ``seed`` falls in (ValueError outside every range)."""
    for name, base in RANGES.items():
        if base <= seed < base + RANGE_WIDTH:
            return name
    raise ValueError(f"seed {seed} is in no range; ranges start at {RANGES}")
