"""The main job: one method of the catalogue on one env: collect, fit, plan, park, report.

    python recipes/robust_mpc.py                      # defaults: adaptive+robust/.../safe-stop/staged on perpendicular
    python recipes/robust_mpc.py --perturbation unknown_car   # a car no model was fitted on
    python recipes/robust_mpc.py --method interval --ensemble-size 3
    python recipes/robust_mpc.py --env parking-v0 --method notebook
    python recipes/robust_mpc.py --help

The run is exactly one job of ``recipes/benchmark.py`` (same env construction, data, fitting,
planner presets and evaluation episodes: the same numbers for the same method, env, condition,
seed and episodes). Any method of the catalogue runs here; for the world-model methods
``--model/--planner/--ensemble-size/--noise-*/--horizon/...`` change fields of the method, and a
combination in which one of them would be ignored is refused (so is any of them with a method
that is not a world model + planner experiment, e.g. ``adaptive+robust``).

Writes to the output folder: rollouts.rrd (open with ``rerun <folder>/rollouts.rrd``),
trajectories.png, results.md, results.csv (one row per evaluation episode), config.json, and
what the method fitted: model.pt, loss_curves.png and model_errors.md for a world model, or
prepared.pt (e.g. the grey-box prior of ``adaptive+robust``) for a method with its own
prepare step.

Nothing finished is lost: each episode's row is appended to results.csv (and its path to
trajectories.jsonl) as it ends. Ctrl-C, SIGTERM or a write error (a full disk) stops the run
with one line saying what was kept and where; results.md then summarises the finished
episodes, and rollouts.rrd gets its final name only if it holds all of them (else it stays
rollouts.rrd.partial). ``--resume --out <folder>`` continues such a run with the same options:
it reuses model.pt (or prepared.pt) and the finished batches of episodes (the planner's random state is saved
at every batch boundary, in resume.json), so its rows equal an uninterrupted run's; the
resumed episodes are logged to rollouts-from-<k>.rrd.

Every option is checked before anything heavy is imported or any work is done: a bad value
answers one line ``error: ...`` and exit code 2, and no output folder is created.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
import errno
import json
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from torchrl_park import validation as V
from torchrl_park.envs.registry import (  # NumPy + pymunk: no torch
    ENV_NAMES,
    HIGHWAY_KIND,
    PARKING_KIND,
    PARKING_SCENARIOS,
)

if TYPE_CHECKING:  # pragma: no cover
    from torchrl_park.evaluation.experiment import ExperimentSpec
    from torchrl_park.evaluation.methods import Method

DEFAULT_METHODS = {"parking": "adaptive+robust/half-radius/wide-margin/safe-stop/staged/fine-lattice/lag-limit/own-noise/mid-step/"
                              "consistent-members",
                   "highway": "ensemble+robust"}
"""The main job's method per env kind (docs/RESULTS.md, "How the main job's default got here"): on
ParkingEnv lots the online confidence set with its self-normalised radius halved -- chosen on
tuning episodes only (12 cells x 30, env seeds from 700,000: as many collisions as the full
radius, 7 in 360, and 292 parks against 276) -- and, since 0.9, its footprint margin under
observation noise at 3 rather than 2 standard deviations of the filtered position, chosen by a
rule stated before the run on fresh tuning episodes (3 noisy cells x 30 from 720,000: 3
collisions and 45 parks in 90 against 5 and 43; the evaluation episodes show no gain, docs/RESULTS.md);
since 0.10, a row that every candidate crashes at that grown margin is planned again at 1 sigma
and at the plain margin, then brakes to a stop where that scores better (``/safe-stop``; by
the same kind of rule on fresh tuning episodes, 7 cells x 30 from 760,000: 0 collisions and
153 parks in 210 against 6 and 154); since 0.12, a row under observation noise plans first to a
pose square in front of the bay and drives in once on the bay's axis (``/staged``; by the same
kind of rule, 6 cells x 30 from 800,000: 1 collision and 93 parks in 180 against 2 and 91, then
once on the evaluation episodes, 1 and 107 in 240 against 2 and 104). On clean observations the
margin never grows and nothing is staged. Since 0.17, on lots whose slot is entered sideways
(``parallel``) the cost-to-go lattice is 0.25 m with 32 headings, and a lot whose set admits an
actuator lag over 0.2 s plans under 1.5 m/s (``/fine-lattice/lag-limit``; by a rule with a
contact budget, 6 parallel cells x 30 from 900,000: 122 parks and 1 collision in 180 against 64
and 1, then once on the evaluation episodes, 137 and 1 against 49 and 0). Since 0.18, the
margin and speed limit under observation noise are each lot's own (``/own-noise``; they were the
largest of the lots planned side by side; by the same rule, 6 noisy cells x 30 on both lots from
920,000: 71 parks and 2 collisions in 180 against 54 and 2, then once on the evaluation episodes,
79 and 1 against 54 and 1). Since 0.19, every member's footprint is also checked half-way
through each predicted step (``/mid-step``: both clean-observation contacts on ``parallel`` were
a corner cutting a parked car's corner between two checked poses at 3 m/s; by a rule written
before the run, 6 cells x 30 on both lots from 990,000: 168 parks and 2 collisions in 180 against
158 and 5, then once on the evaluation episodes, 167 and 2 against the default's published 165
and 5). Since 0.20, the members are cars the lot's data does not refute (``/consistent-members``:
outside the physical region moved to the nearest car in the set's own metric, not clamped, and
each member's lag held to the lags at which it reproduces the speed data; a floored throttle had
left members of 1.96 s lag and of 0.05 m/s^2 gain, which cannot brake; by a rule written before
the run, 8 cells of both lots chosen by what the change acts on, x 30 from 998,000: 223 parks and
0 collisions in 240 against 210 and 0, then once on the evaluation episodes, 288 and 0 in 310
against the default's published 281 and 1). On highway-env ensemble+robust: the
grey-box car models ParkingEnv's car, and its calibration drives random cars, which
highway-env cannot."""


@dataclass
class Options:
    method: str | None = None
    """A method of the catalogue (torchrl_park.evaluation.catalogue), e.g. adaptive+robust,
    ensemble+robust, prior+cem, interval, drop, notebook, oracle+cem, rs+tracker, nmpc, sac+her;
    None = DEFAULT_METHODS: adaptive+robust/.../own-noise/mid-step/consistent-members on a ParkingEnv lot,
    ensemble+robust on parking-v0."""
    env: str = "perpendicular"
    """Where to park: a ParkingEnv scenario (empty, parallel, perpendicular, pillars) or
    parking-v0 (highway-env's parking task through HighwayParkingEnv)."""
    perturbation: str = "nominal"
    """The evaluation car: nominal, a condition of the mismatch suite (e.g. wheelbase_severe,
    obs_noise_severe, combined_severe) or unknown_car (a new random car every episode); models
    are always fitted on the nominal car."""
    planner: str | None = None
    """Change the method's planner: cem (nominal objective), robust (worst case over the model
    set), interval (interval-hull lower bound), drop (optimistic tree search). None = the method's."""
    model: str | None = None
    """Change the method's world model: structured (the highway-env notebook baseline), residual,
    prior_residual (kinematic bicycle + learned residual) or oracle (the env's exact free-space car).
    None = the method's."""
    ensemble_size: int | None = None
    """Members of the learned model set (bootstrapped); None = the method's (1 for the oracle)."""
    noise_sigma: float = 0.0
    """Std of the bounded Gaussian training noise on state and action (0 = the method's training)."""
    noise_epsilon: float = 0.0
    """L2 bound ||delta|| <= epsilon of that noise (set both or neither)."""
    num_transitions: int | None = None
    """Random transitions to fit the model on (action repeat 2, as in the notebook); None = 2000."""
    episodes: int = 10
    """Evaluation episodes (fixed env seeds seeds.eval_seed(seed) + i, as the benchmark's job for
    this training seed: the same lots for every run)."""
    max_steps: int | None = None
    """Decisions per episode at most; None = the env's own time limit."""
    horizon: int | None = None
    """CEM planning horizon in decisions; None = the preset's (40; a 1.6 s look-ahead for
    interval: 16 decisions on ParkingEnv, 8 on parking-v0)."""
    population: int | None = None
    """CEM candidates per iteration; None = the preset's."""
    iterations: int | None = None
    """CEM iterations per decision; None = the preset's."""
    batch_episodes: int = 10
    """Evaluation episodes run side by side in one batched env (one planner call plans them all)."""
    seed: int = 0
    """Training seed: collection, model initialisation, training and the planner's sampling."""
    out: str = "runs/robust_mpc"
    """Output folder; if it exists and is not empty a new sibling (``<out>-2``, ...) is used
    unless --overwrite."""
    overwrite: bool = False
    """Write into --out even if it already holds results (its earlier outputs are removed)."""
    resume: bool = False
    """Continue the interrupted run in --out (same options; --out, --progress and --rerun may
    differ): reuse its model.pt and its finished episodes."""
    device: str = "cpu"
    """Torch device for the models and planners (the simulators run on the CPU)."""
    threads: int = 1
    """CPU threads of torch and of MKL/OpenMP (set before torch loads). 1 by measurement: on a
    loaded 2-core machine the main job's decision took 11x longer with 2 threads than with 1
    (their teams spin against the other load); on an idle one 2 threads were 8% slower
    (benchmarks/threads.py; the README's threads rows)."""
    compile: bool = False
    """Run the planner's rollouts (and the point scores) through ``torch.compile``
    (``planning.compiled``): the default planner decides ~2.9x faster for one lot, ~2x for 10
    side by side, after a one-off compile of ~15-20 s per process. Off by default: on the
    main job's 10 batched episodes the compile is not paid back (47 s vs 46 s, the same
    episodes; the README's latency rows)."""
    rerun: bool = True
    """Log every evaluation episode to rollouts.rrd (headless)."""
    progress: bool = True
    """Progress bars for collection, fitting and episodes."""


OUTPUTS = ("config.json", "model.pt", "prepared.pt", "model_errors.md", "loss_curves.png", "results.csv", "results.md",
           "trajectories.jsonl", "trajectories.png", "resume.json", "rollouts.rrd", "rollouts.rrd.partial")
"""What a run writes (``rollouts-from-<k>.rrd`` too); --overwrite removes these first."""
RESUME_FREE = ("out", "overwrite", "resume", "progress", "rerun")
"""Options a resumed run may change; every other one must equal the interrupted run's."""
PREPARED = "prepared.pt"
"""The prepare step's artifact of a method that is not a world-model experiment (--resume reuses it)."""
CHANGES = ("model", "planner", "ensemble_size", "num_transitions", "horizon", "population", "iterations")
"""Options that change fields of the method's experiment."""


def env_kind(name: str) -> str:
    """``parking`` (a ParkingEnv scenario) or ``highway`` (a highway-env variant)."""
    return PARKING_KIND if name in PARKING_SCENARIOS else HIGHWAY_KIND


def method_name(options: Options) -> str:
    """``--method``, or the env kind's default (``DEFAULT_METHODS``)."""
    if options.method is not None:
        return options.method
    return DEFAULT_METHODS[env_kind(options.env)]


def experiment_of(options: Options) -> ExperimentSpec | None:
    """The method's experiment with the options' changes, or None for a method that is not one
    (``adaptive+robust``, the baselines); ValueError naming an ignored option, a method that does
    not run on the env, or its missing extra. (Imports the catalogue, i.e. torch: run
    :func:`check_options` first.)"""
    import torchrl_park.evaluation.catalogue  # noqa: F401  (registers the catalogue methods)
    from torchrl_park.evaluation.methods import METHODS

    name = V.choice("method", method_name(options), list(METHODS))
    method = METHODS[name]
    if not method.supports(env_kind(options.env)):
        where = [env for env in ENV_NAMES if method.supports(env_kind(env))]
        raise V.OptionError(f"--method {name!r} does not run on --env {options.env!r}; it runs on: "
                            f"{', '.join(where)}")
    missing = method.missing()
    if missing:
        raise V.OptionError(f"--method {name!r} needs {', '.join(missing)}: pip install -e \".[{method.extra}]\"")
    changes = {k: getattr(options, k) for k in CHANGES if getattr(options, k) is not None}
    check_noise(options)
    if method.experiment is None:
        given = [*changes, *(["noise_sigma", "noise_epsilon"] if options.noise_sigma > 0 else [])]
        if given:
            raise V.OptionError(f"--{given[0].replace('_', '-')} changes a world-model experiment; --method "
                                f"{name!r} is not one (its settings are its build function's): drop "
                                f"{', '.join('--' + g.replace('_', '-') for g in given)}")
        return None
    if options.model == "oracle" and options.ensemble_size is None:
        changes["ensemble_size"] = 1
    if options.noise_sigma > 0:
        changes["obs_noise"] = changes["action_noise"] = (options.noise_sigma, options.noise_epsilon)
    return method.experiment.replace(**changes)


def perturbation_of(options: Options):
    """The evaluation condition ``--perturbation`` names (the benchmark's selectable conditions)."""
    from torchrl_park.evaluation.mismatch import default_suite, unknown_car

    conditions = {p.name: p for p in [*default_suite(), unknown_car()]}
    condition = conditions[V.choice("perturbation", options.perturbation, list(conditions))]
    if not condition.applies_to(env_kind(options.env)):
        noise = [name for name, p in conditions.items() if p.applies_to(env_kind(options.env))]
        raise V.OptionError(f"--perturbation {options.perturbation!r} changes the car, which --env "
                            f"{options.env!r} does not expose; allowed there: {', '.join(noise)}")
    return condition


def check_noise(options: Options) -> None:
    if (options.noise_sigma > 0) != (options.noise_epsilon > 0):
        raise V.OptionError(f"noise_sigma ({options.noise_sigma}) and noise_epsilon ({options.noise_epsilon}) "
                            "work together: set both > 0, or neither (the one set alone would be ignored)")


def stored_config(folder: Path) -> dict:
    """The options an earlier run in ``folder`` recorded (config.json); OptionError if none."""
    path = folder / "config.json"
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise V.OptionError(f"--resume: {str(folder)!r} holds no run to resume (no config.json)") from None
    except (OSError, ValueError) as error:
        raise V.OptionError(f"--resume: cannot read {str(path)!r}: {error}") from None
    if not isinstance(config, dict):
        raise V.OptionError(f"--resume: {str(path)!r} is not a run's config")
    return config


def config_differences(options: Options, config: dict) -> list[str]:
    """``key (was, now)`` for every option (but ``RESUME_FREE``) that differs from ``config``."""
    now = dataclasses.asdict(options)
    keys = [k for k in dict.fromkeys([*now, *config]) if k not in RESUME_FREE]
    return [f"{k} (was {config.get(k, '<unset>')!r}, now {now.get(k, '<unset>')!r})"
            for k in keys if config.get(k, "<unset>") != now.get(k, "<unset>")]


def check_options(options: Options) -> None:
    """Every option, cheaply (no torch): OptionError naming the option. The device is checked
    last (its check may load the CUDA driver). The method's name and the rules between the
    experiment's fields are :func:`experiment_of`'s (the catalogue imports torch)."""
    V.choice("env", options.env, ENV_NAMES)
    if options.method is not None and (not isinstance(options.method, str) or not options.method.strip()):
        raise V.OptionError(f"--method must name a catalogue method, got {options.method!r}")
    perturbation_of(options)
    V.choice("planner", options.planner, V.PLANNER_KINDS, none=True)
    V.choice("model", options.model, V.MODEL_KINDS, none=True)
    V.positive_int("ensemble_size", options.ensemble_size, none=True)
    for name in ("noise_sigma", "noise_epsilon"):
        V.real(name, getattr(options, name), 0.0)
    check_noise(options)
    V.integer("num_transitions", options.num_transitions, 100, none=True)
    V.integer("episodes", options.episodes, 1, 10_000)  # seeds.EVAL_STRIDE: a training seed's own episodes
    for name in ("max_steps", "horizon", "iterations"):
        V.positive_int(name, getattr(options, name), none=True)
    V.population("population", options.population)
    V.positive_int("batch_episodes", options.batch_episodes)
    V.seed("seed", options.seed)
    V.positive_int("threads", options.threads)
    V.output_folder("out", options.out)
    if options.resume:
        if options.overwrite:
            raise V.OptionError("--resume continues the run in --out, --overwrite replaces it: pick one")
        if not Path(options.out).is_dir():
            raise V.OptionError(f"--resume: {options.out!r} does not exist (nothing to resume)")
        differ = config_differences(options, stored_config(Path(options.out)))
        if differ:
            raise V.OptionError(f"--resume: the options differ from the run in {options.out!r}: "
                                f"{'; '.join(differ)} (resume with the same options, or start a new run)")
    V.device("device", options.device)


def validate(options: Options) -> ExperimentSpec | None:
    """Fail before any work, naming the option and its allowed values; the run's experiment
    (None for a method that is not a world-model experiment)."""
    check_options(options)
    return experiment_of(options)


def method_of(options: Options, experiment: ExperimentSpec | None) -> Method:
    """The catalogue's method, or a renamed copy when an option changed its experiment."""
    from torchrl_park.evaluation.methods import METHODS, Method

    method = METHODS[method_name(options)]
    if experiment == method.experiment:
        return method
    changed = [f"{f.name}={getattr(experiment, f.name)}" for f in dataclasses.fields(experiment)
               if getattr(experiment, f.name) != getattr(method.experiment, f.name)]
    return Method(f"{method.name} ({'; '.join(changed)})", method.description, experiment=experiment)


def choose_folder(out: str, overwrite: bool, resume: bool = False) -> Path:
    """``out`` if free (or --overwrite / --resume), else the first free ``out-2``, ``out-3``, ..."""
    path = Path(out)
    if overwrite or resume or not path.exists() or not any(path.iterdir()):
        return path
    for k in range(2, 10_000):
        candidate = path.with_name(f"{path.name}-{k}")
        if not candidate.exists():
            return candidate
    raise RuntimeError(f"no free output folder next to {out!r}")  # pragma: no cover


def output_folder(out: str, overwrite: bool) -> Path:
    """:func:`choose_folder`, created."""
    path = choose_folder(out, overwrite)
    path.mkdir(parents=True, exist_ok=True)
    return path


def main(argv: list[str] | None = None) -> Path:
    options = V.parse_cli(Options, argv, description=__doc__.splitlines()[0])
    try:
        check_options(options)  # cheap: no torch yet
        for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # torch.set_num_threads misses MKL's vector math
            os.environ.setdefault(name, str(options.threads))
        experiment = experiment_of(options)  # the catalogue: method name, ExperimentSpec's rules
    except ValueError as error:  # a bad option: one clear line, no traceback, no work done
        V.fail(error)
    return run(options, experiment)


# ---- what survives an interruption ---------------------------------------------------------------
class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived (``signal_name`` says which)."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


class ResumeError(Exception):
    """The run in --out cannot be resumed (damaged results.csv, resume.json or model.pt)."""


class RecordingError(Exception):
    """The Rerun logger could not write (its file-writer thread died, the disk is full, ...)."""


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class _StopRequest:
    """The first SIGINT/SIGTERM of a run (its name), and whether an episode is being recorded.

    Deferral is done here in Python, not with the thread's signal mask: the kernel hands a
    process-directed signal to any thread that does not block it (the Rerun writer's, torch's),
    and Python then runs the handler in the main thread anyway, inside the recorded block."""

    def __init__(self):
        self.name: str | None = None
        self.recording = 0


_STOP = _StopRequest()


@contextlib.contextmanager
def _stop_signals_handled_by(handler):
    """SIGINT and SIGTERM go to ``handler`` while the block runs; the previous handlers after."""
    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def signals_interrupt():
    """While the block runs, the first SIGINT or SIGTERM raises :class:`Interrupted` in the main
    thread (at the end of the episode being recorded, if one is); repeats are ignored, since
    the stop is already on its way."""
    def handler(signum, frame):
        if _STOP.name is not None:
            return
        _STOP.name = signal.Signals(signum).name
        if not _STOP.recording:
            raise Interrupted(_STOP.name)

    _STOP.name, _STOP.recording = None, 0
    try:
        with _stop_signals_handled_by(handler):
            yield
    finally:
        _STOP.name = None


def signals_ignored():
    """Finish writing what was kept without a second Ctrl-C cutting it short."""
    return _stop_signals_handled_by(signal.SIG_IGN)


@contextlib.contextmanager
def signals_deferred():
    """Hold a stop back while an episode is recorded (its row on disk and in memory together): a
    signal arriving in between would count a row the file already holds as lost. A stop that
    arrived, during the block or before it (one whose exception a library swallowed, e.g. a
    C callback's), is raised when the block ends, so a run stops at the latest after the
    episode it is in."""
    _STOP.recording += 1
    try:
        yield
    finally:
        _STOP.recording -= 1
    if _STOP.name is not None and not _STOP.recording:
        raise Interrupted(_STOP.name)


def _b64(tensor) -> str:
    return base64.b64encode(tensor.cpu().numpy().tobytes()).decode("ascii")


def _unb64(text: str):
    import torch

    return torch.frombuffer(bytearray(base64.b64decode(text)), dtype=torch.uint8).clone()


def policy_generators(policy) -> list:
    """Every ``torch.Generator`` the policy carries (the planners' sampling), in a fixed order."""
    import torch

    found, seen = [], set()

    def visit(obj, depth):
        if id(obj) in seen or depth > 8 or isinstance(obj, (torch.Tensor, str, bytes, int, float)):
            return
        seen.add(id(obj))
        if isinstance(obj, torch.Generator):
            found.append(obj)
        elif isinstance(obj, (list, tuple)):
            for value in obj:
                visit(value, depth + 1)
        elif isinstance(obj, dict):
            for value in obj.values():
                visit(value, depth + 1)
        elif isinstance(obj, torch.nn.Module) or type(obj).__module__.startswith("torchrl_park"):
            for value in vars(obj).values():
                visit(value, depth + 1)

    visit(policy, 0)
    return found


def random_state(policy) -> dict:
    """The policy's generators and the global ones (torch, CUDA, NumPy, random), JSON-ready."""
    import numpy as np
    import torch

    name, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"generators": [_b64(g.get_state()) for g in policy_generators(policy)],
             "torch": _b64(torch.get_rng_state()),
             "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
             "random": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]]}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [_b64(s) for s in torch.cuda.get_rng_state_all()]
    return state


def restore_random_state(policy, state: dict) -> None:
    import numpy as np
    import torch

    generators = policy_generators(policy)
    if len(generators) != len(state["generators"]):
        raise ValueError(f"resume.json holds {len(state['generators'])} planner generators, the "
                         f"policy has {len(generators)}: it is not this run's")
    for generator, saved in zip(generators, state["generators"], strict=True):
        generator.set_state(_unb64(saved))
    torch.set_rng_state(_unb64(state["torch"]))
    name, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["random"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_unb64(s) for s in state["cuda"]])


def metric_fields():
    from torchrl_park.evaluation.metrics import EpisodeMetrics

    return dataclasses.fields(EpisodeMetrics)


def read_rows(path: Path, count: int) -> list:
    """The EpisodeMetrics of results.csv's first ``count`` rows (episodes 0, 1, ...; a line cut
    short by an interruption after them is never read)."""
    from torchrl_park.evaluation.metrics import EpisodeMetrics

    if not path.is_file():
        return []
    convert = {"bool": lambda s: {"True": True, "False": False}[s], "int": int, "float": float}
    metrics = []
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        missing = [f.name for f in metric_fields() if f.name not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path} has no column {', '.join(map(repr, missing))}: an older "
                             "version's file, which cannot be resumed")
        for i, row in enumerate(reader):
            if i == count:
                break
            if int(row["episode"]) != i:
                raise ValueError(f"{path}: row {i} is episode {row['episode']}: not this recipe's file")
            metrics.append(EpisodeMetrics(**{f.name: convert[str(f.type)](row[f.name]) for f in metric_fields()}))
    return metrics


def read_trajectories(path: Path, count: int) -> list[dict]:
    import numpy as np

    if not path.is_file():
        return []
    out = []
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            if len(out) == count:
                break
            item = json.loads(line)
            out.append({"xy": np.asarray(item["xy"], dtype=np.float64),
                        "obstacles": np.asarray(item["obstacles"], dtype=np.float64).reshape(-1, 6),
                        "goal_slot": None if item["goal_slot"] is None else np.asarray(item["goal_slot"]),
                        "success": bool(item["success"]), "crashed": bool(item["crashed"])})
    return out


def append_line(path: Path, text: str) -> None:
    """Append ``text`` to ``path`` and make it durable (flush + fsync) before returning."""
    with open(path, "a", encoding="utf-8", newline="") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())


class EpisodeLog:
    """The evaluation's ``logger``: for each finished episode appends its metrics row to
    results.csv and its path to trajectories.jsonl (both flushed to disk), forwards the rollout
    to the Rerun logger, and at each batch boundary saves the random state to resume.json."""

    def __init__(self, out: Path, dt: float, rerun, *, first: int, batch: int, total: int, policy,
                 kept: list | None = None, trajectories: list[dict] | None = None,
                 car_size: tuple[float, float] | None = None):
        from torchrl_park.evaluation.metrics import METRIC_FIELDS

        self.out, self.dt, self.rerun, self.car_size = out, dt, rerun, car_size
        self.first, self.batch, self.total, self.policy = first, batch, total, policy
        self.metrics = list(kept or [])
        self.trajectories = list(trajectories or [])
        self.logged: set[int] = set()  # episodes this invocation sent to the Rerun file
        self.columns = ["episode", *METRIC_FIELDS]
        self.rows_path, self.paths_path = out / "results.csv", out / "trajectories.jsonl"
        self._rewrite()

    @property
    def done(self) -> int:
        return len(self.metrics)

    def _row_text(self, index: int, metrics) -> str:
        import io

        buffer = io.StringIO()
        csv.DictWriter(buffer, self.columns, lineterminator="\n").writerow(
            {"episode": index, **dataclasses.asdict(metrics)})
        return buffer.getvalue()

    def _rewrite(self) -> None:
        """results.csv and trajectories.jsonl with the kept episodes only (atomically)."""
        from torchrl_park.io import atomic_open

        with atomic_open(self.rows_path, "w", encoding="utf-8", newline="") as handle:
            handle.write(",".join(self.columns) + "\n")
            handle.writelines(self._row_text(i, m) for i, m in enumerate(self.metrics))
        with atomic_open(self.paths_path, "w", encoding="utf-8") as handle:
            handle.writelines(self._path_text(i, t) for i, t in enumerate(self.trajectories))

    @staticmethod
    def _path_text(index: int, episode: dict) -> str:
        import numpy as np

        def plain(value):
            return None if value is None else np.asarray(value).tolist()

        return json.dumps({"episode": index, "xy": plain(episode["xy"]), "obstacles": plain(episode["obstacles"]),
                           "goal_slot": plain(episode["goal_slot"]), "success": bool(episode["success"]),
                           "crashed": bool(episode["crashed"])}) + "\n"

    def write_row(self, index: int, metrics) -> None:
        append_line(self.rows_path, self._row_text(index, metrics))

    def write_path(self, index: int, episode: dict) -> None:
        append_line(self.paths_path, self._path_text(index, episode))

    def log_rollout(self, rollout, episode_index: int) -> None:
        from torchrl_park.evaluation.metrics import episode_metrics
        from torchrl_park.evaluation.rollouts import episodes_from_rollout

        index = self.first + int(episode_index)
        if index != self.done:
            raise RuntimeError(f"episode {index} finished out of order (expected {self.done})")
        metrics = episode_metrics(rollout, self.dt, car_size=self.car_size)[0]
        episode = episodes_from_rollout(rollout, "first")[0]
        with signals_deferred():
            self.write_row(index, metrics)
            self.metrics.append(metrics)
            self.write_path(index, episode)
            self.trajectories.append(episode)
        if self.rerun is not None:
            try:
                self.rerun.log_rollout(rollout, episode_index=index)
            except (OSError, RuntimeError) as error:
                raise RecordingError(f"{error}") from error
            self.logged.add(index)
        if self.done % self.batch == 0 or self.done == self.total:
            from torchrl_park.io import atomic_open

            with atomic_open(self.out / "resume.json", "w", encoding="utf-8") as handle:
                json.dump({"episodes": self.done, **random_state(self.policy)}, handle)


def load_resume_point(out: Path, batch: int) -> tuple[int, dict | None]:
    """(finished episodes to keep, random state at that batch boundary) of the run in ``out``."""
    path = out / "resume.json"
    if not path.is_file():
        return 0, None
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
        done = int(state["episodes"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ResumeError(f"{path} is damaged ({error}); rerun without --resume") from None
    return done, state


def prepare_or_reuse(options: Options, experiment, env, job, out: Path, resumed: bool):
    """The job with its fitted model: reused from model.pt on --resume, else prepared and saved."""
    from torchrl_park.evaluation.experiment import load_model, prepare
    from torchrl_park.models.checkpoint import load_checkpoint, save_checkpoint
    from torchrl_park.seeding import seed_everything, stable_seed

    path = out / "model.pt"
    if resumed and path.is_file():
        try:
            checkpoint = load_checkpoint(path)
        except ValueError as error:
            raise ResumeError(str(error)) from None
        saved = checkpoint.metadata.get("artifact")
        differ = config_differences(options, checkpoint.metadata.get("options", {}))
        if differ:
            raise ResumeError(f"{path} was fitted with other options: {'; '.join(differ)}")
        if isinstance(saved, dict):
            artifact = {**saved, "state_dict": checkpoint.model.state_dict()}
            print(f"Resuming: reusing the model in {path}", flush=True)
            return dataclasses.replace(job, artifact=artifact), artifact
        print(f"{path} has no training record (an older run): fitting again", flush=True)
    seed_everything(stable_seed("prepare", *job.prepare_key))
    artifact = prepare(experiment, env, options.seed, device=options.device, progress=options.progress)
    record = {k: v for k, v in artifact.items() if k != "state_dict"}
    save_checkpoint(load_model(experiment, env, options.seed, artifact), path,
                    metadata={"options": dataclasses.asdict(options), "artifact": record})
    return dataclasses.replace(job, artifact=artifact), artifact


def prepared_or_reuse(options: Options, job, out: Path, resumed: bool):
    """The job with its prepare step's artifact (a method that is not a world-model experiment:
    e.g. ``adaptive+robust``'s grey-box prior), reused from prepared.pt on --resume, else
    prepared as the benchmark prepares it and saved atomically."""
    import torch

    from torchrl_park.evaluation.runner import prepare_job
    from torchrl_park.io import atomic_open
    from torchrl_park.models.checkpoint import torch_load_error_reason

    path = out / PREPARED
    if resumed and path.is_file():
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # unpickling, truncation, a foreign file
            raise ResumeError(f"{path} cannot be loaded safely ({torch_load_error_reason(error)}); "
                              "rerun without --resume") from None
        if not isinstance(saved, dict) or not {"options", "artifact"} <= set(saved):
            raise ResumeError(f"{path} is not a prepared artifact of this recipe; rerun without --resume")
        differ = config_differences(options, saved["options"])
        if differ:
            raise ResumeError(f"{path} was prepared with other options: {'; '.join(differ)}")
        print(f"Resuming: reusing the prepared artifact in {path}", flush=True)
        return dataclasses.replace(job, artifact=saved["artifact"]), saved["artifact"]
    artifact = prepare_job(job)  # seeded from (method, env, seed), as the benchmark's prepare phase
    with atomic_open(path, "wb") as handle:
        torch.save({"options": dataclasses.asdict(options), "artifact": artifact}, handle)
    return dataclasses.replace(job, artifact=artifact), artifact


def prepared_summary(artifact) -> list[dict]:
    """The numbers of a prepare step's artifact, one row per group, for results.md."""
    if not isinstance(artifact, dict):
        return []
    number = (int, float)
    top = {k: v for k, v in artifact.items() if isinstance(v, number) and not isinstance(v, bool)}
    rows = [{"": "prepare", **top}] if top else []
    for key, value in artifact.items():
        if isinstance(value, dict):
            values = {k: v for k, v in value.items() if isinstance(v, number) and not isinstance(v, bool)}
            if values:
                rows.append({"": key, **values})
    return rows


def run(options: Options, experiment: ExperimentSpec | None) -> Path:
    """Create the output folder (after validation) and run; see :func:`_run` for the job and
    :func:`finish` for what an interrupted or failed run keeps."""
    out = choose_folder(options.out, options.overwrite, options.resume)
    created = V.missing_folders(out)
    out.mkdir(parents=True, exist_ok=True)
    if options.overwrite:
        for name in OUTPUTS:
            with contextlib.suppress(FileNotFoundError):
                (out / name).unlink()
        for old in out.glob("rollouts-from-*.rrd*"):
            old.unlink()
    state = {"out": out, "created": created, "log": None, "rerun": None, "rerun_path": None,
             "model": None, "table": None, "started": time.perf_counter()}
    with signals_interrupt():  # around the handlers too: a second Ctrl-C cannot cut them short
        try:
            _run(options, experiment, state)
        except (Interrupted, KeyboardInterrupt) as stop:
            name = getattr(stop, "signal_name", "SIGINT")
            with signals_ignored():
                finish(options, state, f"interrupted ({name})", 130 if name == "SIGINT" else 143)
        except ResumeError as error:
            with signals_ignored():
                finish(options, state, f"cannot resume ({error})", 2)
        except RecordingError as error:
            with signals_ignored():
                finish(options, state, f"the Rerun file could not be written ({error})", 1, rerun_failed=True)
        except OSError as error:
            with signals_ignored():
                finish(options, state, f"a write failed ({describe_os_error(error)})", 1)
        except BaseException:
            with signals_ignored():
                finish(options, state, None, None)
            raise
    return out


def describe_os_error(error: OSError) -> str:
    where = f": {error.filename}" if getattr(error, "filename", None) else ""
    if error.errno == errno.ENOSPC:
        return f"no space left on device{where}"
    return f"{error.strerror or error}{where}"


def _run(options: Options, experiment: ExperimentSpec | None, state: dict) -> None:
    import torch

    from torchrl_park import contract as K
    from torchrl_park.envs.registry import env_spec
    from torchrl_park.evaluation.episodes import evaluate_policy
    from torchrl_park.evaluation.metrics import to_markdown, write_text_atomic
    from torchrl_park.evaluation.runner import Job, build_job_policy
    from torchrl_park.evaluation.seeds import eval_seed
    from torchrl_park.planning.preview import PlanPreview
    from torchrl_park.viz.figures import plot_loss_curves

    out = state["out"]
    torch.set_num_threads(options.threads)
    write_text_atomic(json.dumps(dataclasses.asdict(options), indent=2) + "\n", out / "config.json")
    method = method_of(options, experiment)
    env = env_spec(options.env, options.max_steps)
    state.update(method=method, env=env)
    job = Job(method, options.env, options.seed, perturbation_of(options), num_episodes=options.episodes,
              eval_seed=eval_seed(options.seed), max_steps=options.max_steps,
              episodes_per_batch=options.batch_episodes, device=options.device, compile=options.compile)
    batch = min(options.batch_episodes, options.episodes)
    try:
        first, saved = load_resume_point(out, batch) if options.resume else (0, None)
        kept = read_rows(out / "results.csv", first) if first else []
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ResumeError(str(error)) from None
    first = len(kept)  # rows lost after the state was saved are run again
    if first == 0:
        saved = None

    # 1-2. Data and world model(s): the benchmark's prepare step, seeded the same way (or model.pt).
    errors = []
    if experiment is not None and experiment.learned:
        job, artifact = prepare_or_reuse(options, experiment, env, job, out, options.resume)
        state["model"] = "model.pt"
        kind = f"{experiment.model} x{experiment.ensemble_size}"
        plot_loss_curves({kind: {"train": artifact["train_loss"], "val": artifact["val_loss"]}},
                         out / "loss_curves.png", title=f"{kind} world model: MSE per epoch")
        errors.append({"model": kind, "one-step MSE": artifact["val_mse"],
                       **{f"MSE@{h}": e["mse"] for h, e in artifact["val_open_loop"].items()},
                       **{f"pos err@{h} (m)": e["position_error"] for h, e in artifact["val_open_loop"].items()}})
        write_text_atomic("# World-model error on held-out episodes\n\n" + to_markdown(errors),
                          out / "model_errors.md")
    elif experiment is None and method.prepare is not None:
        job, artifact = prepared_or_reuse(options, job, out, options.resume)
        state["model"] = PREPARED
        state["prepared"] = prepared_summary(artifact)
    state["errors"] = errors

    # 3. The planner, as the env.rollout policy (PlanPreview adds its predicted plan for the logs,
    #    unless the planner writes its own: the robust-adaptive one plans from a filtered state).
    _, policy = build_job_policy(job)
    out_keys = list(getattr(policy, "out_keys", ()))
    previews = hasattr(policy, "model") and K.PLAN in out_keys and K.PLAN_STATES not in out_keys
    planner = PlanPreview(policy) if previews else policy
    if saved is not None:
        restore_random_state(planner, saved)

    # 4. Evaluation episodes (the benchmark job's), each kept as it ends, logged headlessly to Rerun.
    log = EpisodeLog(out, env.dt, None, first=first, batch=batch, total=options.episodes, policy=planner,
                     kept=kept, trajectories=read_trajectories(out / "trajectories.jsonl", first) if first else [],
                     car_size=env.car_size)
    if first and len(log.trajectories) != first:
        log.trajectories = []  # the figure then shows this invocation's episodes only
    state["log"] = log
    remaining = options.episodes - first
    if remaining and options.rerun:
        from torchrl_park.viz.rerun_logger import RolloutLogger

        name = "rollouts.rrd" if first == 0 else f"rollouts-from-{first}.rrd"
        car_length, car_width = env.car_size
        try:
            log.rerun = RolloutLogger(out / name, car_length=car_length, car_width=car_width)
        except (OSError, RuntimeError) as error:
            raise RecordingError(str(error)) from error
        state["rerun"], state["rerun_path"] = log.rerun, out / name
    if first:
        print(f"Resuming: {first} of {options.episodes} episodes kept from {out / 'results.csv'}", flush=True)
    elif options.resume:
        print("Resuming: no finished batch of episodes to keep; running every episode", flush=True)
    if remaining:
        evaluate_policy(job.eval_env_factory(), planner, remaining, seed=job.eval_seed + first,
                        max_steps=options.max_steps, progress=options.progress, logger=log)
    state["complete"] = True
    finish(options, state, None, 0)


def write_summary(options: Options, state: dict) -> list[str]:
    """results.md (+ trajectories.png) of the kept episodes; the names written."""
    from torchrl_park.evaluation.metrics import (
        summarize,
        summary_cells,
        to_markdown,
        write_text_atomic,
    )
    from torchrl_park.evaluation.seeds import eval_seed
    from torchrl_park.viz.figures import plot_trajectories

    out, log, env = state["out"], state["log"], state["env"]
    method = state["method"]
    summary = summarize(log.metrics)
    table = to_markdown([{"method": method.name, "env": options.env, "episodes": summary["episodes"],
                          **summary_cells(summary)}])
    state["table"] = table
    wall = time.perf_counter() - state["started"]
    done = f"{summary['episodes']} evaluation episodes" if state.get("complete") else (
        f"{summary['episodes']} of {options.episodes} evaluation episodes (the run stopped early; "
        f"--resume continues it)")
    report = [f"# robust_mpc: {method.name} on {options.env}", "",
              f"{done} (env seeds {eval_seed(options.seed)}..), wall time {wall:.0f} s. "
              "Rates: % [95% Wilson interval]; times and errors: median [IQR]; smoothness in "
              "normalised action units; planning ms is one planner call, which plans the "
              f"{min(options.batch_episodes, options.episodes)} episodes that run side by side.", "", table]
    if state.get("errors"):
        report += ["## World model on held-out episodes", "", to_markdown(state["errors"])]
    if state.get("prepared"):
        report += ["## What the prepare step fitted", ""]
        for row in state["prepared"]:
            report += [to_markdown([row]), ""]
    report += ["## Options", "", "```json", json.dumps(dataclasses.asdict(options), indent=2), "```", ""]
    write_text_atomic("\n".join(report), out / "results.md")
    written = ["results.md"]
    if log.trajectories:
        car_length, car_width = env.car_size
        plot_trajectories({method.name: log.trajectories}, out / "trajectories.png",
                          title=f"{options.env}: {method.name}", car_length=car_length, car_width=car_width)
        written.append("trajectories.png")
    return written


def close_rerun(state: dict, publish: bool) -> str | None:
    """Close the Rerun file: under its final name when ``publish``, else left as ``.partial``
    (RolloutLogger.close always publishes, so the file is moved back). What it is now, or None."""
    rerun, path = state["rerun"], state["rerun_path"]
    if rerun is None:
        return None
    partial = path.with_name(path.name + ".partial")
    try:
        rerun.close()
    except Exception:  # the file-writer died (disk full, ...): what was written stays .partial
        return partial.name if partial.exists() else None
    if not publish:
        with contextlib.suppress(OSError):
            os.replace(path, partial)
        return partial.name
    return path.name


def finish(options: Options, state: dict, reason: str | None, code: int | None, rerun_failed: bool = False):
    """Summarise what finished, settle the Rerun file, say in one line what was kept; exit
    with ``code`` when the run stopped (``reason``), return when it completed (``code`` 0).
    ``code`` None: an unexpected error, re-raised by the caller after the summary."""
    out, log = state["out"], state["log"]
    kept = log.done if log is not None else 0
    this_run = set(range(log.first, log.done)) if log is not None else set()
    written, problems = [], []
    if kept and "env" in state:
        try:
            written = write_summary(options, state)
        except OSError as error:
            problems.append(f"the summary could not be written ({describe_os_error(error)})")
    holds = (not rerun_failed and log is not None and bool(this_run) and this_run <= log.logged)
    rrd = close_rerun(state, publish=holds and (code == 0 or kept > 0))
    if reason is None and code == 0:  # completed
        print()
        print(state["table"])
        print(f"Results in {out}/ ({', '.join(written)}, results.csv"
              f"{', loss_curves.png' if state.get('errors') else ''}, config.json).")
        if rrd is not None and not rrd.endswith(".partial"):
            print(f"Rollouts: rerun {out / rrd}")
        elif rrd is not None:
            problems.append(f"the Rerun file could not be completed: {out / rrd} is partial")
        print(f"Finished in {time.perf_counter() - state['started']:.0f} s.")
        if problems:
            print(f"error: all {kept} episodes are in {out / 'results.csv'}, but {'; '.join(problems)}",
                  file=sys.stderr, flush=True)
            sys.exit(1)
        return
    nothing = kept == 0 and not state["model"]
    if nothing and state["created"] and not options.resume and not options.overwrite:
        V.remove_created(state["created"], whole=True)
        where = f"nothing was kept (removed {out})"
    elif kept == 0:
        where = f"no episode finished; {out} keeps {state['model'] or 'config.json'}"
    else:
        files = ["results.csv", *written]
        if rrd is not None:
            files.append(rrd + (" (incomplete: not every kept episode is in it)" if rrd.endswith(".partial") else ""))
        where = f"kept {kept} of {options.episodes} episodes in {out}/ ({', '.join(files)})"
    if (kept or state["model"]) and kept < options.episodes and out.exists():
        where += f"; continue with --resume --out {out}"
    elif rrd is not None and rrd.endswith(".partial") and kept == 0:
        where += f"; {rrd} left"
    message = "; ".join([f"{reason}: {where}" if reason else f"the run failed: {where}", *problems])
    if code is None:
        print(f"error: {message}", file=sys.stderr, flush=True)
        return
    if state.get("table") and kept:
        print(f"\n{state['table']}", flush=True)
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(code)


if __name__ == "__main__":
    try:
        main()
    except SystemExit:  # the exit code says what was kept: a repeated Ctrl-C while the
        for stop_signal in STOP_SIGNALS:  # interpreter shuts down must not replace it (-2)
            signal.signal(stop_signal, signal.SIG_IGN)
        raise
