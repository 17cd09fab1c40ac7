"""The run directory: its files, named once here, and every read and write of them.

A run directory (what :func:`crop_marl.rl.train.train` writes, one per run) holds::

    config.json    everything needed to rerun it (package versions and seed included)
    metrics.csv    one row per evaluation: steps, wall time, every return
    tb/            TensorBoard events (SB3's logger plus the evaluation returns)
    model.zip      the final model as SB3 saves it (``PPO.load`` reads it)
    model_agent<j>.zip   with separate parameters (``shared_parameters = false``), agent j's
                   model for j >= 1, as model.zip (which is agent 0's)
    summary.json   final figures (returns, steps to threshold, time spent evaluating)
    done           written last: a directory without it is unfinished and is redone
    error.txt      a failed run's traceback; its last line says what failed in one line

and beside it the lock file ``.<name>.lock`` that keeps two processes out of one run.

What this module guarantees:

- **Nothing it did not write is deleted.** A folder is reused for a run only when it holds
  nothing but the files above (or nothing); otherwise :meth:`RunDir.prepare` refuses, naming the
  folder and what is in it. Clearing removes those files one by one, never the folder's tree.
- **Durable, atomic writes.** Every file goes through a temporary file renamed into place and is
  fsynced with its folder; :meth:`RunDir.mark_done` fsyncs every file and folder of the run before
  ``done`` is written, so after a power loss a run with ``done`` is whole.
- **No code runs from a run folder.** :meth:`RunDir.load_model` reads the policy's weights —
  ``policy.pth`` inside model.zip, a plain state dict — with ``torch.load(weights_only=True)`` into
  a policy rebuilt from config.json (the optimizer's state likewise, and the plain numbers of the
  zip's ``data`` JSON). SB3's own loader unpickles the pickled entries of ``data`` (cloudpickle),
  which runs whatever code a crafted file holds; it is used only with ``trust_pickle=True``
  (``--trust-pickle`` on the command line). model.zip itself is written by SB3 as before, so SB3
  users load it with ``PPO.load``.
- **Faults read as one line naming the path** (:func:`fs_error_line`), and names that become
  folders are checked before anything runs (:func:`check_name`).
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import math
import os
import re
import time
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..gridworld.grid import ACTION_NAMES
from .checks import check_path, finite, is_int

if TYPE_CHECKING:
    from .config import RunConfig

MAX_JSON_BYTES = 16 << 20
"""Largest config.json / summary.json read (they are a few KB)."""
POLICY_ENTRY = "policy.pth"
"""The entry of SB3's model.zip that holds the policy's state dict (``torch.save``)."""
OPTIMIZER_ENTRY = "policy.optimizer.pth"
"""... and the one with its optimizer's state dict."""

TRUST_PICKLE_HELP = (
    "load models with SB3's own loader, which unpickles model.zip and so RUNS ANY CODE a crafted "
    "file holds: only for runs you made yourself. Default: the policy's weights alone, read "
    "without unpickling (torch.load weights_only) into a policy rebuilt from config.json"
)

_FULL_DISK = frozenset({errno.ENOSPC, errno.EROFS, getattr(errno, "EDQUOT", errno.ENOSPC)})


MAX_AGENT_MODELS = 64
"""Most per-agent models config.json may name (separate parameters)."""
MAX_SPACE_VALUES = 1 << 20
"""Largest observation space config.json may describe (a 101x101 Full observation: 10,201)."""


def space_to_json(space: Any) -> dict[str, Any]:
    """An observation Box as config.json records it: shape, dtype, and low/high as one number
    where every value is the same, else as nested lists of that shape."""

    def bound(values: NDArray[Any]) -> Any:
        flat = np.unique(values)
        return flat[0].item() if len(flat) == 1 else values.tolist()

    return {
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": bound(space.low),
        "high": bound(space.high),
    }


def space_from_json(data: Any, where: str) -> Any:
    """The Box :func:`space_to_json` wrote.

    Raises:
        RunDirError: not such a record (naming ``where`` and what is wrong).
    """
    from gymnasium.spaces import Box

    ok = (
        isinstance(data, dict)
        and isinstance(data.get("shape"), list)
        and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in data["shape"])
        and data.get("dtype") in ("int8", "int16", "int32", "float32")
    )
    if not ok or int(np.prod(data["shape"])) > MAX_SPACE_VALUES:
        raise RunDirError(f"{where}: 'spaces' holds no observation space crop-marl wrote")
    shape = tuple(data["shape"])
    try:
        low, high = (
            np.broadcast_to(np.asarray(data[k], dtype=float), shape) for k in ("low", "high")
        )
    except (KeyError, ValueError, TypeError) as err:
        raise RunDirError(
            f"{where}: the observation space's bounds are unreadable ({err})"
        ) from None
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
        raise RunDirError(f"{where}: the observation space's bounds are not finite low <= high")
    dtype = np.dtype(data["dtype"])
    return Box(low.astype(dtype), high.astype(dtype), shape=shape, dtype=dtype)


class RunDirError(ValueError):
    """A run directory that cannot be read or used, with the path and what is wrong."""


class RunBusy(RunDirError):
    """Another process holds the run's lock (a sweep worker or ``crop-marl train``)."""


class NotARunFolder(RunDirError):
    """The path is a file, a link, or a folder holding what a run does not write: crop-marl
    neither clears it nor writes into it."""


# -- names, paths and errors --------------------------------------------------------------------


_HINTS = {
    errno.ENOSPC: "the disk is full",
    errno.EROFS: "the file system is read-only",
    errno.ENAMETOOLONG: "a name in the path is longer than the file system allows",
    errno.EEXIST: "something is already there",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "it is a folder, not a file",
    errno.EACCES: "no permission",
}


def fs_error_line(err: OSError) -> str:
    """One line for a filesystem fault: the path(s), the system's words, the errno name.

    Example: ``/data/runs/x/metrics.csv: No space left on device [ENOSPC: the disk is full]``.
    """
    path = err.filename if err.filename is not None else "(path unknown)"
    if err.filename2 is not None:
        path = f"{path} -> {err.filename2}"
    reason = err.strerror or str(err) or type(err).__name__
    code = errno.errorcode.get(err.errno or -1)
    hint = _HINTS.get(err.errno or -1)
    if err.errno == errno.EEXIST and isinstance(err.filename, str):
        with contextlib.suppress(OSError, ValueError):
            if os.path.exists(err.filename) and not os.path.isdir(err.filename):
                hint = "a file is where a folder should be"
    tag = f" [{code}: {hint}]" if hint else (f" [{code}]" if code else "")
    return f"{path}: {reason}{tag}"


def fills_the_disk(err: BaseException) -> bool:
    """Whether ``err`` says nothing more can be written anywhere on that disk (full, read-only)."""
    return isinstance(err, OSError) and err.errno in _FULL_DISK


@contextlib.contextmanager
def named_errors(path: Path) -> Iterator[None]:
    """Give an OSError raised inside the block ``path`` as its file name when it has none
    (a write to an open file that hits a full disk names no file)."""
    try:
        yield
    except OSError as err:
        if err.filename is None:
            err.filename = str(path)
        raise


def fsync_file(path: Path) -> None:
    """Flush ``path``'s data to the disk."""
    with named_errors(path):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush ``path``'s entries (new and renamed names) to the disk, where the OS allows it."""
    if not hasattr(os, "O_DIRECTORY"):  # Windows: folders cannot be opened, NTFS journals names
        return
    with named_errors(path):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        except OSError as err:
            if err.errno != errno.EINVAL:  # some file systems do not sync folders
                raise
        finally:
            os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, fsynced, renamed into place, and the
    folder fsynced: no reader ever sees half of it, and after a power loss it is whole or absent.

    The temporary file is removed when the write fails (e.g. the disk is full).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with named_errors(tmp), open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        with named_errors(path):
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def _read_json(path: Path, what: str) -> Any:
    try:
        with path.open("rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path.parent}: no {path.name} ({what})") from None
    if len(data) > MAX_JSON_BYTES:
        raise RunDirError(f"{path}: over {MAX_JSON_BYTES:,} bytes, no {what}")
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunDirError(f"{path}: not valid JSON ({err})") from None


# -- locks --------------------------------------------------------------------------------------


class RunLock:
    """An exclusive, non-blocking ``flock`` on a file beside a run directory.

    The kernel drops it when its holder dies, however it dies. Lock files are never deleted
    (deleting them would race with a process about to lock them). Without ``fcntl`` (Windows)
    locking is a no-op.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self) -> bool:
        """Take the lock; False when another process holds it.

        Raises:
            OSError: the lock file cannot be made (read-only or full disk, a file in the way).
        """
        try:
            import fcntl
        except ImportError:
            return True
        with named_errors(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None


# -- metrics ------------------------------------------------------------------------------------


def read_metrics(path: Path, strict: bool = True) -> dict[str, NDArray[np.float64]]:
    """metrics.csv as column → (evaluations,) values.

    Args:
        strict: raise on a malformed row; otherwise stop at it (an unfinished run may end in a
            half-written line).

    Raises:
        ValueError: a malformed file (strict), naming the file and line: a row of another length,
            a value that is no number, or one that is not finite (``inf``, ``nan``).
    """
    columns: dict[str, list[float]] = {}
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if not header or "steps" not in header:
                raise ValueError(f"{path}: no header with a 'steps' column")
            for name in header:
                columns[name] = []
            for line_no, row in enumerate(reader, start=2):
                try:
                    if len(row) != len(header):
                        raise ValueError(f"{len(row)} fields, the header has {len(header)}")
                    values = [float(v) for v in row]
                    bad = next((i for i, v in enumerate(values) if not math.isfinite(v)), None)
                    if bad is not None:  # every value train writes is finite; a plot is not
                        raise ValueError(
                            f"column {header[bad]!r} is {row[bad]!r}, not a finite number"
                        )
                except ValueError as err:
                    if strict:
                        raise ValueError(f"{path}, line {line_no}: {err}") from None
                    break
                for name, v in zip(header, values, strict=True):
                    columns[name].append(v)
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a CSV file crop-marl wrote ({err})") from None
    return {k: np.asarray(v, dtype=float) for k, v in columns.items()}


# -- the run directory --------------------------------------------------------------------------

_TEMP = re.compile(
    r"\.(config\.json|summary\.json|done|error\.txt)\.tmp\d+|\.model(_agent[1-9]\d*)?\.tmp\.zip"
)
_AGENT_MODEL = re.compile(r"model_agent[1-9]\d*\.zip")
_EVENTS = re.compile(r"events\.out\.tfevents\..+")


class RunDir:
    """One run directory: its paths, what it holds, and safe reads and writes of its files.

    Args:
        path: the run directory (it need not exist yet).

    Raises:
        ValueError: a path with a NUL byte.
    """

    CONFIG = "config.json"
    METRICS = "metrics.csv"
    TB = "tb"
    MODEL = "model.zip"
    SUMMARY = "summary.json"
    DONE = "done"
    ERROR = "error.txt"
    FILES = (CONFIG, METRICS, MODEL, SUMMARY, DONE, ERROR)
    """The regular files a run directory may hold (besides tb/ and temporary files)."""
    READ_BY_REPORTS = (CONFIG, METRICS, SUMMARY, MODEL)
    """What a report reads of a run (the model only for heatmaps)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = check_path(path, "run directory")

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def config_file(self) -> Path:
        return self.path / self.CONFIG

    @property
    def metrics_file(self) -> Path:
        return self.path / self.METRICS

    @property
    def tb_dir(self) -> Path:
        return self.path / self.TB

    @property
    def model_file(self) -> Path:
        return self.path / self.MODEL

    @property
    def temp_model_file(self) -> Path:
        """Where the model is saved before it is renamed to model.zip."""
        return self.path / ".model.tmp.zip"

    def agent_model_file(self, agent: int) -> Path:
        """Agent ``agent``'s model with separate parameters: model.zip for agent 0, else
        ``model_agent<j>.zip``."""
        return self.model_file if agent == 0 else self.path / f"model_agent{agent}.zip"

    @property
    def summary_file(self) -> Path:
        return self.path / self.SUMMARY

    @property
    def done_file(self) -> Path:
        return self.path / self.DONE

    @property
    def error_file(self) -> Path:
        return self.path / self.ERROR

    @property
    def lock_file(self) -> Path:
        """``.<name>.lock`` beside the run: the same file for a sweep and ``crop-marl train``."""
        return self.path.parent / f".{self.path.name}.lock"

    def lock(self) -> RunLock:
        return RunLock(self.lock_file)

    def is_finished(self) -> bool:
        """It has its ``done`` marker."""
        return self.done_file.is_file()

    # -- replacing and writing ------------------------------------------------------------------

    def foreign_entries(self) -> list[str]:
        """What the folder holds that a run does not write (sorted; ``tb/x`` for inside tb/)."""
        foreign = []
        for entry in sorted(self.path.iterdir(), key=lambda p: p.name):
            name = entry.name
            if entry.is_symlink():  # a run writes no links: what one points at is not ours
                foreign.append(name)
            elif name == self.TB and entry.is_dir():
                inside = sorted(entry.iterdir(), key=lambda p: p.name)
                foreign += [
                    f"{self.TB}/{p.name}"
                    for p in inside
                    if p.is_symlink() or not p.is_file() or not _EVENTS.fullmatch(p.name)
                ]
            elif not entry.is_file() or not (
                name in self.FILES or _TEMP.fullmatch(name) or _AGENT_MODEL.fullmatch(name)
            ):
                foreign.append(name + ("/" if entry.is_dir() else ""))
        return foreign

    def prepare(self) -> None:
        """Make the folder ready for a fresh run: create it, or clear a previous run's files.

        The caller holds the run's lock.

        Raises:
            NotARunFolder: the path is a file or a link, or the folder holds anything a run does
                not write (nothing is deleted then).
            OSError: the folder cannot be made or cleared.
        """
        if self.path.is_symlink():  # what it points at is not ours to clear
            raise NotARunFolder(f"{self.path} is a link; choose another --out for the run")
        if self.path.exists() and not self.path.is_dir():
            raise NotARunFolder(
                f"{self.path} is a file, not a folder; choose another --out for the run"
            )
        if self.path.is_dir():
            foreign = self.foreign_entries()
            if foreign:
                listed = ", ".join(foreign[:5])
                if len(foreign) > 5:
                    listed += f" and {len(foreign) - 5} more"
                raise NotARunFolder(
                    f"refusing to replace {self.path}: it holds {listed}, which crop-marl did "
                    "not write; move them away or choose another --out"
                )
            self.clear()
        with named_errors(self.path):
            self.path.mkdir(parents=True, exist_ok=True)

    def clear(self) -> None:
        """Remove the run's own files (those :meth:`foreign_entries` does not list), keep the
        folder; ``done`` goes first, so a clear cut short leaves an unfinished run."""
        with named_errors(self.done_file):
            self.done_file.unlink(missing_ok=True)
        foreign = set(self.foreign_entries())
        for entry in sorted(self.path.iterdir(), key=lambda p: p.name):
            if entry.name == self.TB and entry.is_dir() and not entry.is_symlink():
                for event in entry.iterdir():
                    if f"{self.TB}/{event.name}" not in foreign:
                        with named_errors(event):
                            event.unlink()
                if not any(entry.iterdir()):
                    entry.rmdir()
            elif entry.name not in foreign:
                with named_errors(entry):
                    entry.unlink()

    def write_text(self, name: str, text: str) -> Path:
        """Write one file of the run atomically and durably (:func:`write_atomic`)."""
        path = self.path / name
        write_atomic(path, text)
        return path

    def write_json(self, name: str, data: Any) -> Path:
        return self.write_text(name, json.dumps(data, indent=2, default=str))

    def mark_done(self) -> None:
        """fsync every file and folder of the run, then write ``done`` (itself fsynced)."""
        for folder, _, files in os.walk(self.path):
            for name in files:
                fsync_file(Path(folder) / name)
            fsync_dir(Path(folder))
        self.write_text(self.DONE, time.strftime("%Y-%m-%dT%H:%M:%S\n"))

    def write_error(self, text: str) -> Path:
        """``error.txt`` with ``text`` (a traceback whose last line says what failed).

        Raises:
            OSError: it cannot be written (callers that must go on catch it).
        """
        with named_errors(self.path):
            self.path.mkdir(parents=True, exist_ok=True)
        return self.write_text(self.ERROR, text if text.endswith("\n") else text + "\n")

    # -- reading ---------------------------------------------------------------------------------

    def error_line(self) -> str | None:
        """The last non-empty line of ``error.txt``; None without one."""
        try:
            text = self.error_file.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return None
        lines = [x.strip() for x in text.splitlines() if x.strip()]
        return lines[-1] if lines else f"{self.ERROR} is empty"

    def read_config(self) -> dict[str, Any]:
        """config.json as saved: ``{"config": {...RunConfig fields}, "method": ..., ...}``.

        The fields that reports read without building a RunConfig (env, seed, steps, stop) are
        checked for their types here.

        Raises:
            FileNotFoundError: no config.json.
            RunDirError: not JSON, or not the layout train() writes (naming the key).
        """
        data = _read_json(self.config_file, "run config")
        if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
            raise RunDirError(
                f"{self.config_file}: no 'config' table; not a config.json crop-marl train wrote"
            )
        config = data["config"]
        checks = {
            "env": (lambda v: isinstance(v, str) and v, "a non-empty string"),
            "seed": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
            "steps": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
            "stop": (
                lambda v: v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)),
                "a number or null",
            ),
        }
        for key, (ok, allowed) in checks.items():
            if key in config and not ok(config[key]):
                raise RunDirError(
                    f"{self.config_file}: config key {key!r} must be {allowed}, got {config[key]!r}"
                )
        if "env" not in config:
            raise RunDirError(f"{self.config_file}: the config has no 'env'")
        return data

    def load_config(self) -> RunConfig:
        """The run's :class:`~crop_marl.rl.config.RunConfig`, its fields checked.

        Raises:
            FileNotFoundError: no config.json.
            RunDirError: unreadable, or a field a run could not have had (naming it).
        """
        from .config import RunConfig

        data = self.read_config()
        try:
            config = RunConfig.from_json(data["config"])
            config.check_fields()
        except (TypeError, ValueError) as err:
            raise RunDirError(f"{self.config_file}: {err}") from None
        return config

    def read_summary(self) -> dict[str, Any]:
        """summary.json as saved.

        Raises:
            FileNotFoundError: no summary.json.
            RunDirError: not a JSON object.
        """
        data = _read_json(self.summary_file, "run summary")
        if not isinstance(data, dict):
            raise RunDirError(f"{self.summary_file}: not a JSON object")
        return data

    def read_metrics(self, strict: bool = True) -> dict[str, NDArray[np.float64]]:
        """metrics.csv (:func:`read_metrics`)."""
        return read_metrics(self.metrics_file, strict=strict)

    def load_model(self, trust_pickle: bool = False) -> tuple[RunConfig, Any]:
        """The config and final model of a finished run, without unpickling anything.

        The model is the SB3 algorithm (PPO or A2C) rebuilt from config.json — the observation
        and action spaces as it records them (older runs: from the run's training env, which must
        then still exist), the networks and schedules from its
        hyperparameters — into which model.zip's saved state is read without running code:

        - ``policy.pth`` (the policy's weights) and ``policy.optimizer.pth`` (the optimizer's
          state) with ``torch.load(weights_only=True)``: tensors, numbers and lists only;
        - of ``data`` (JSON), only the plain numbers and flags of attributes the rebuilt model
          has, with the same type (``num_timesteps``, ``ent_coef`` as a schedule left it, ...);
          its pickled entries (``:serialized:``, what SB3 unpickles) are never decoded.

        It acts like the saved model (tested); it has no env. A run with separate parameters
        gives an :class:`~crop_marl.rl.algorithms.AgentModels` of one such model per agent
        (model.zip, then model_agent1.zip, ...), which acts only with that agent count.

        Args:
            trust_pickle: load model.zip with SB3's own loader instead, which unpickles its
                ``data`` entry and so runs any code in it: only for files you made yourself.

        Raises:
            FileNotFoundError: not a finished run directory.
            RunDirError: an unreadable config or model, naming the file and what is wrong.
        """
        if not self.is_finished():
            raise FileNotFoundError(f"{self.path} is not a finished run (no '{self.DONE}' marker)")
        config = self.load_config()
        if not self.model_file.is_file():
            raise RunDirError(f"{self.path}: no {self.MODEL} (the run is marked done without it)")
        from gymnasium.spaces import Discrete

        from .algorithms import AgentModels, algo_class, build_model

        spaces = self.read_config().get("spaces")
        if spaces is not None and (
            not isinstance(spaces, dict)
            or spaces.get("actions") != len(ACTION_NAMES)
            or not is_int(spaces.get("agents", 1))
            or not 1 <= spaces.get("agents", 1) <= MAX_AGENT_MODELS
        ):
            raise RunDirError(f"{self.config_file}: 'spaces' is not what train wrote")
        n_models = 1
        if not config.shared_parameters:
            if spaces is not None and "agents" in spaces:
                n_models = spaces["agents"]
            else:  # a run written before config.json recorded its agent count
                from ..gridworld.core import GridCore

                n_models = GridCore(**config.env_options()).n_agents
        files = [self.agent_model_file(j) for j in range(n_models)]
        for path in files[1:]:
            if not path.is_file():
                raise RunDirError(
                    f"{self.path}: no {path.name} (a run with separate parameters for "
                    f"{n_models} agents saves one model per agent)"
                )
        models = []
        for path in files:
            if trust_pickle:
                try:
                    model = algo_class(config.algo).load(path, device="cpu")
                except Exception as err:  # whatever SB3's unpickling of a foreign file raises
                    raise RunDirError(f"{path}: SB3 cannot load it ({_brief(err)})") from None
            else:
                try:
                    if spaces is None:  # a run written before config.json recorded its spaces
                        model = build_model(config)
                    else:
                        observation = space_from_json(
                            spaces.get("observation"), str(self.config_file)
                        )
                        model = build_model(config, observation, Discrete(len(ACTION_NAMES)))
                except RunDirError:
                    raise
                except ValueError as err:
                    raise RunDirError(f"{self.config_file}: {err}") from None
                self._read_model(path, model)
            models.append(model)
        if config.shared_parameters:
            return config, models[0]
        return config, AgentModels(models)

    def _read_model(self, path: Path, model: Any) -> None:
        """Read the SB3 model.zip at ``path`` into ``model`` without unpickling (see
        :meth:`load_model`)."""
        policy = model.policy
        size = sum(t.numel() * t.element_size() for t in policy.state_dict().values())
        limit = 4 * size + (1 << 20)  # Adam keeps two tensors a parameter; the rest is framing
        try:
            with zipfile.ZipFile(path) as archive:
                names = set(archive.namelist())
                if POLICY_ENTRY not in names:
                    raise RunDirError(
                        f"{path}: holds no {POLICY_ENTRY} (entries: "
                        f"{', '.join(sorted(names)[:8]) or 'none'}); not a model SB3 saved"
                    )
                weights = self._tensors(archive, POLICY_ENTRY, limit, path)
                optimizer = (
                    self._tensors(archive, OPTIMIZER_ENTRY, limit, path)
                    if OPTIMIZER_ENTRY in names
                    else None
                )
                data = (
                    self._entry(archive, "data", MAX_JSON_BYTES, path) if "data" in names else b""
                )
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as err:
            raise RunDirError(f"{path}: not a zip archive SB3 wrote ({err})") from None
        try:
            policy.load_state_dict(weights)
            if optimizer is not None:
                policy.optimizer.load_state_dict(optimizer)
        except (RuntimeError, ValueError, KeyError) as err:
            raise RunDirError(
                f"{path}: its saved state does not fit the policy config.json "
                f"describes ({_brief(err)})"
            ) from None
        _restore_scalars(model, data)
        policy.set_training_mode(False)

    def _entry(
        self, archive: zipfile.ZipFile, name: str, limit: int, path: Path | None = None
    ) -> bytes:
        """One entry of model.zip (or ``path``), at most ``limit`` bytes read (whatever its
        header claims)."""
        path = path or self.model_file
        with archive.open(name) as f:
            data = f.read(limit + 1)
        if len(data) > limit:
            raise RunDirError(
                f"{path}: its {name} is over {limit:,} bytes, far more than the policy "
                "config.json describes"
            )
        return data

    def _tensors(
        self, archive: zipfile.ZipFile, name: str, limit: int, path: Path | None = None
    ) -> dict[str, Any]:
        """A ``torch.save``d state dict from model.zip (or ``path``), read with
        ``weights_only=True``."""
        import torch

        path = path or self.model_file
        data = self._entry(archive, name, limit, path)
        try:
            with warnings.catch_warnings():  # torch's notes on odd pickles: we refuse them anyway
                warnings.simplefilter("ignore", UserWarning)
                state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except Exception as err:  # any parse failure of untrusted bytes: named, never run
            raise RunDirError(
                f"{path}: its {name} is not a plain tensor state dict ({_brief(err)})"
            ) from None
        if not isinstance(state, dict) or not all(isinstance(k, (str, int)) for k in state):
            raise RunDirError(f"{path}: its {name} is not a state dict")
        return state


def _restore_scalars(model: Any, data: bytes) -> None:
    """Set the model's plain attributes (numbers, flags) to their saved values from model.zip's
    ``data`` JSON — what SB3's load does for them — skipping anything else: pickled entries stay
    undecoded, and only attributes the model has, of the same type, are set."""
    try:
        saved = json.loads(data.decode("utf-8")) if data else {}
    except (UnicodeDecodeError, json.JSONDecodeError):
        return  # the weights are what matters; counters are labels
    if not isinstance(saved, dict):
        return
    for key, value in saved.items():
        current = model.__dict__.get(key)
        if isinstance(current, bool) or isinstance(value, bool):
            same = isinstance(current, bool) and isinstance(value, bool)
        elif isinstance(current, int):
            same = isinstance(value, int)
        else:
            same = isinstance(current, float) and finite(value)
        if same:
            model.__dict__[key] = type(current)(value)


def _brief(err: BaseException) -> str:
    """``Type: first line of the message``."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0]}" if text else type(err).__name__


def is_finished(run_dir: str | os.PathLike[str]) -> bool:
    """Whether ``run_dir`` holds a finished run (its ``done`` marker)."""
    return RunDir(run_dir).is_finished()


__all__ = [
    "RunDir",
    "RunDirError",
    "RunBusy",
    "NotARunFolder",
    "RunLock",
    "fs_error_line",
    "fills_the_disk",
    "is_finished",
    "read_metrics",
    "write_atomic",
]
