"""The recipes' shared option checks: cheap (no torch, TorchRL or tensordict), one line each.

Every command line in ``recipes/`` parses its options with :func:`parse_cli`, checks them with
the functions here *before* it imports anything heavy or does any work, and answers a bad value
with one line ``error: ...`` on stderr and exit code 2 (:func:`fail`). A check raises
:class:`OptionError` (a ``ValueError``) naming the option, the value and what is allowed.

The model and planner names (defined behind ``import torch`` by their factories) and the CEM
presets' top-k are repeated here as plain values; ``tests/test_cli.py`` checks that they equal
the real ones. The method catalogue and the rules between an experiment's fields
(``ExperimentSpec``) are *not* repeated: a recipe checks those right after importing the
catalogue, still before any work and before creating anything (the catalogue imports torch:
that answer takes seconds, not a fraction of one).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import io
import math
import os
import re
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import NoReturn

EXIT_USAGE = 2
"""Exit status of a refused command line (argparse's)."""


class OptionError(ValueError):
    """A bad option value; the message is one line naming the option."""


def flag(name: str) -> str:
    """``--num-envs`` for ``num_envs``."""
    return "--" + name.replace("_", "-")


def one_line(text: str) -> str:
    return " ".join(str(text).split()) or "invalid options"


def fail(message) -> NoReturn:
    """Print ``error: <message>`` (one line) to stderr and exit with status 2."""
    print(f"error: {one_line(message)}", file=sys.stderr, flush=True)
    sys.exit(EXIT_USAGE)


def parse_cli(cls, argv: list[str] | None, description: str | None = None):
    """``torchrl_park.cli.parse_dataclass``, but a malformed command line (unknown flag, a value
    that is not a number) answers one line ``error: ...`` and exit 2 instead of argparse's usage
    block; ``--help`` is unchanged."""
    from torchrl_park.cli import parse_dataclass

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return parse_dataclass(cls, argv, description=description)
    except SystemExit as stop:
        if stop.code in (0, None):
            raise
        lines = [line for line in captured.getvalue().splitlines() if line.strip()]
        message = lines[-1] if lines else "invalid command line"
        message = message.split(" error: ", 1)[1] if " error: " in message else message
        fail(f"{message} (see --help)")


# ---- numbers -----------------------------------------------------------------------------------
def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def integer(name: str, value, least: int | None = 1, most: int | None = None, none: bool = False):
    """``value`` if it is an int in ``[least, most]`` (or None when ``none``)."""
    if value is None and none:
        return None
    bounds = " and ".join(b for b in ((f">= {least}" if least is not None else ""),
                                      (f"<= {most}" if most is not None else "")) if b)
    if not _is_int(value) or (least is not None and value < least) or (most is not None and value > most):
        raise OptionError(f"{flag(name)} must be an integer {bounds}"
                          f"{' (or none)' if none else ''}, got {value!r}")
    return value


def positive_int(name: str, value, none: bool = False):
    return integer(name, value, 1, none=none)


def seed(name: str, value, none: bool = False):
    """Seeds are ints >= 0 (NumPy's and torch's generators take no negative seed)."""
    return integer(name, value, 0, none=none)


def real(name: str, value, low: float | None = None, high: float | None = None, *,
         low_open: bool = False, high_open: bool = False, none: bool = False):
    """``value`` if it is a finite number inside the bounds (NaN and +-inf are refused)."""
    if value is None and none:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        bounds = [f"{'>' if low_open else '>='} {low:g}" if low is not None else "",
                  f"{'<' if high_open else '<='} {high:g}" if high is not None else ""]
        bounds = " and ".join(b for b in bounds if b)
        raise OptionError(f"{flag(name)} must be a finite number{(' ' + bounds) if bounds else ''}"
                          f"{' (or none)' if none else ''}, got {value!r}")
    return value


def choice(name: str, value, allowed: Iterable, none: bool = False):
    """``value`` if it is one of ``allowed`` (or None when ``none``)."""
    allowed = list(allowed)
    if value is None and none:
        return None
    if value not in allowed:
        raise OptionError(f"unknown {flag(name)} {value!r}; allowed: {', '.join(map(str, allowed))}")
    return value


def names(name: str, text: str | None, allowed: Iterable | None = None) -> list[str]:
    """A comma-separated list of names, each one of ``allowed`` (when given); None/'' -> []."""
    items = [item.strip() for item in (text or "").split(",") if item.strip()]
    if allowed is not None:
        allowed = list(allowed)
        unknown = [item for item in items if item not in allowed]
        if unknown:
            raise OptionError(f"unknown {flag(name)} {', '.join(map(repr, unknown))}; "
                              f"allowed: {', '.join(map(str, allowed))}")
    duplicates = sorted({item for item in items if items.count(item) > 1})
    if duplicates:
        raise OptionError(f"{flag(name)} names {', '.join(map(repr, duplicates))} more than once")
    return items


def int_list(name: str, text: str, least: int = 1) -> list[int]:
    """A non-empty comma-separated list of integers >= ``least`` ("10,25,50")."""
    values = []
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        try:
            values.append(int(item))
        except ValueError:
            raise OptionError(f"{flag(name)} must be comma-separated integers, got {text!r}") from None
    if not values or min(values) < least:
        raise OptionError(f"{flag(name)} must be comma-separated integers >= {least}, got {text!r}")
    return values


# ---- paths -------------------------------------------------------------------------------------
def _probe_writable(folder: Path) -> bool:
    """Whether a folder can be created in ``folder`` (``os.access`` says yes for root on a
    read-only mount or sysfs, so actually try: an empty folder, removed at once)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        import tempfile

        probe = tempfile.mkdtemp(prefix=".torchrl_park-probe-", dir=folder)
    except OSError:
        return False
    os.rmdir(probe)
    return True


def _existing_ancestor(path: Path, name: str) -> Path:
    """The nearest existing ancestor of ``path``; OptionError if it is not a folder."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OptionError(f"{flag(name)} {str(path)!r} is under {str(parent)!r}, which is a file, "
                                  "not a folder")
            return parent
    return Path(path.anchor or ".")  # pragma: no cover (the root always exists)


def output_folder(name: str, value) -> Path:
    """A folder to write into: not a file, not under a file, and writable (it, or the nearest
    existing folder above it where it would be created). Nothing is created."""
    if not isinstance(value, (str, os.PathLike)) or not str(value).strip():
        raise OptionError(f"{flag(name)} must be a folder path, got {value!r}")
    path = Path(value).expanduser()
    if path.exists():
        if not path.is_dir():
            raise OptionError(f"{flag(name)} {str(path)!r} is a file, not a folder")
        where = path
    else:
        where = _existing_ancestor(path.absolute(), name)
    if not _probe_writable(where):
        raise OptionError(f"{flag(name)} {str(path)!r}: cannot write in {str(where)!r} "
                          "(read-only or no permission)")
    return path


def output_file(name: str, value) -> Path:
    """A file to write (atomically, so its folder must take a temp file): not a folder, not
    under a file, its folder writable. Nothing is created."""
    if not isinstance(value, (str, os.PathLike)) or not str(value).strip():
        raise OptionError(f"{flag(name)} must be a file path, got {value!r}")
    path = Path(value).expanduser()
    if path.is_dir() or str(value).endswith(("/", os.sep)):
        raise OptionError(f"{flag(name)} {str(path)!r} is a folder; give a file name")
    parent = path.absolute().parent
    where = parent if parent.is_dir() else _existing_ancestor(path.absolute(), name)
    if parent.exists() and not parent.is_dir():
        raise OptionError(f"{flag(name)} {str(path)!r} is under {str(parent)!r}, which is a file, not a folder")
    if not _probe_writable(where):
        raise OptionError(f"{flag(name)} {str(path)!r}: cannot write in {str(where)!r} "
                          "(read-only or no permission)")
    return path


def missing_folders(path: Path) -> list[Path]:
    """The folders ``path`` (a folder) needs created, outermost first."""
    path = Path(path).absolute()
    missing = [p for p in (path, *path.parents) if not p.exists()]
    return missing[::-1]


def write_json(name: str, value, report) -> Path:
    """Write ``report`` as JSON to option ``name``'s file ``value``, atomically, creating the
    folders it needs first (removed again, if empty, when the write fails)."""
    import json

    from torchrl_park.io import atomic_open

    path = output_file(name, value)
    folder = path.absolute().parent
    created = missing_folders(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_open(path, "w") as f:
            json.dump(report, f, indent=2)
    except BaseException:
        remove_created(created)
        raise
    return path


def remove_created(folders: list[Path], whole: bool = False) -> None:
    """Undo ``mkdir`` of ``folders`` (outermost first, as :func:`missing_folders` gives them):
    the innermost is removed with what it holds when ``whole``, else only if empty; the others
    only if empty. Never raises."""
    for i, folder in enumerate(reversed(folders)):
        with contextlib.suppress(OSError):
            if whole and i == 0:
                shutil.rmtree(folder)
            else:
                folder.rmdir()


# ---- devices -----------------------------------------------------------------------------------
def _torch_build() -> dict[str, str | None]:
    """``torch.version``'s cuda / hip fields, read from its source without importing torch."""
    spec = importlib.util.find_spec("torch")
    if spec is None or not spec.submodule_search_locations:
        return {}
    try:
        text = (Path(next(iter(spec.submodule_search_locations))) / "version.py").read_text()
    except OSError:
        return {}
    out = {}
    for key in ("cuda", "hip"):
        match = re.search(rf"^{key}\s*(?::[^=\n]*)?=\s*(.+)$", text, re.MULTILINE)
        out[key] = None if match is None or match.group(1).strip() == "None" else match.group(1).strip(" '\"")
    return out


def cuda_devices() -> tuple[int, str]:
    """(number of CUDA GPUs torch could use here, why none) without importing torch: torch's
    build has CUDA, and the NVIDIA driver (``libcuda``) initialises and counts devices
    (``CUDA_VISIBLE_DEVICES`` applies)."""
    build = _torch_build()
    if build.get("hip"):
        import torch  # ROCm: no cheap driver probe; ask torch (after every other check)

        count = torch.cuda.device_count()
        return count, "" if count else "torch sees no ROCm GPU"
    if not build.get("cuda"):
        return 0, "this torch build has no CUDA support (a CPU-only wheel)"
    for lib in ("libcuda.so.1", "libcuda.so", "nvcuda.dll"):
        try:
            cuda = ctypes.CDLL(lib)
            break
        except OSError:
            continue
    else:
        return 0, "no NVIDIA driver (libcuda) on this machine"
    status = cuda.cuInit(0)
    if status != 0:
        return 0, f"the CUDA driver found no usable GPU (cuInit error {status})"
    count = ctypes.c_int(0)
    if cuda.cuDeviceGetCount(ctypes.byref(count)) != 0:
        return 0, "the CUDA driver could not count its GPUs"
    return count.value, "" if count.value else "no CUDA GPU visible (CUDA_VISIBLE_DEVICES?)"


def device(name: str, value) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` or ``mps``, and available here (checked cheaply)."""
    match = re.fullmatch(r"(cpu|cuda|mps)(?::(\d+))?", value) if isinstance(value, str) else None
    if match is None:
        raise OptionError(f"unknown {flag(name)} {value!r}; allowed: cpu, cuda, cuda:N (N = GPU index), mps")
    kind, index = match.group(1), int(match.group(2) or 0)
    if kind == "cpu":
        if index:
            raise OptionError(f"{flag(name)} {value!r}: there is one cpu device; use cpu")
    elif kind == "cuda":
        count, why = cuda_devices()
        if count == 0:
            raise OptionError(f"{flag(name)} {value!r} is not available: {why}; use --device cpu")
        if index >= count:
            raise OptionError(f"{flag(name)} {value!r} is not available: this machine has {count} "
                              f"CUDA GPU(s) (cuda:0..cuda:{count - 1})")
    else:
        if sys.platform != "darwin":
            raise OptionError(f"{flag(name)} {value!r} is not available: MPS is Apple's GPU backend "
                              "(macOS only); use --device cpu")
        import torch  # macOS only, after every other check

        if not torch.backends.mps.is_available():
            raise OptionError(f"{flag(name)} {value!r} is not available on this Mac; use --device cpu")
    return value


# ---- the names behind `import torch` ----------------------------------------------------------
MODEL_KINDS = ("structured", "residual", "prior_residual", "oracle")
"""= ``torchrl_park.models.factory.MODEL_KINDS``."""
PLANNER_KINDS = ("cem", "robust", "interval", "drop")
"""= ``torchrl_park.planning.factory.PLANNER_KINDS``."""
CEM_TOP_K = 10
"""Elites per CEM iteration in every preset (``CEMConfig.notebook()``, ``.improved()``): a
population below it is refused by ``CEMConfig``, here without building one."""


def population(name: str, value, none: bool = True):
    """A CEM population: an int >= ``CEM_TOP_K`` (the presets keep that many elites)."""
    if value is None and none:
        return None
    integer(name, value, 1, none=none)
    if value < CEM_TOP_K:
        raise OptionError(f"{flag(name)} {value} is below the CEM's {CEM_TOP_K} elites per iteration "
                          f"(top-k); use {flag(name)} >= {CEM_TOP_K}")
    return value
