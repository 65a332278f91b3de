"""The files of a chute run: ``checkpoint.h5`` (everything needed to continue the run) and
``result.h5`` (its :class:`ChuteResult`), HDF5 trees written atomically; a file that cannot
be read is a :class:`DamagedFileError`. Layouts: ``docs/dem.md``, "Checkpoint/restart"."""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from rheology.atomic import atomic_path

from .chute_params import ChuteParams
from .steady_state import ChuteStatus

__all__ = [
    "CHECKPOINT_NAME",
    "RESULT_NAME",
    "DamagedFileError",
    "ChuteResult",
    "write_checkpoint",
    "read_checkpoint",
    "write_result",
    "read_result",
]

CHECKPOINT_NAME = "checkpoint.h5"
RESULT_NAME = "result.h5"
# format identifiers stored in the files (kept when the code moved: old files stay readable)
_CHECKPOINT_FORMAT = "dem_reference.chute.checkpoint"
_RESULT_FORMAT = "dem_reference.chute.result"
_FORMAT_VERSION = 1


class DamagedFileError(ValueError):
    """A checkpoint or result file that cannot be read (truncated, or not written by this code)."""


def _write_tree(group: h5py.Group, tree: Mapping[str, Any]) -> None:
    for key, value in tree.items():
        key = str(key)
        if isinstance(value, Mapping):
            _write_tree(group.create_group(key), value)
        elif value is None:
            group.attrs[f"__none__{key}"] = True
        elif isinstance(value, str):
            group.attrs[f"__str__{key}"] = value
        elif isinstance(value, (tuple, list)) and not all(isinstance(v, (int, float, np.number)) for v in value):
            raise ValueError(f"cannot store {key!r}: lists must be numeric")
        else:
            array = np.asarray(value)
            if array.dtype == object:
                raise ValueError(f"cannot store {key!r} of type {type(value).__name__} in HDF5")
            dataset = group.create_dataset(key, data=array)
            if np.ndim(value) == 0 and not isinstance(value, np.ndarray):
                dataset.attrs["scalar_type"] = type(value).__name__


def _read_tree(group: h5py.Group) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, attr in group.attrs.items():
        if key.startswith("__none__"):
            out[key[8:]] = None
        elif key.startswith("__str__"):
            out[key[7:]] = str(attr)
    for key, item in group.items():
        if isinstance(item, h5py.Group):
            out[key] = _read_tree(item)
        else:
            value = item[()]
            kind = item.attrs.get("scalar_type")
            if kind is not None:
                kind = str(kind)
                if kind == "int":
                    value = int(value)
                elif kind == "float":
                    value = float(value)
                elif kind == "bool":
                    value = bool(value)
            out[key] = value
    return out


@contextlib.contextmanager
def _opened(path, what: str, file_format: str, remedy: str):
    """A run file opened for reading. Missing: ``FileNotFoundError``; of another format:
    ``ValueError``; unreadable, here or while the block reads it (truncated, a dataset
    missing): one :class:`DamagedFileError` line that ends with ``remedy``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with h5py.File(path, "r") as handle:
            if handle.attrs.get("format") != file_format:
                raise ValueError(f"{path} is not a chute {what} (format attribute {handle.attrs.get('format')!r})")
            if int(handle.attrs["version"]) != _FORMAT_VERSION:
                raise ValueError(f"{path}: {what} version {handle.attrs['version']} is not supported")
            yield handle
    except (OSError, KeyError, json.JSONDecodeError) as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise DamagedFileError(f"{what} {path} is damaged ({reason}); {remedy}") from None


def _atomic_h5(path: Path, fill) -> None:
    """Write an HDF5 file via a temporary file in the same directory and ``os.replace``."""
    with atomic_path(path, make_parents=True, fsync=True) as tmp:
        with h5py.File(tmp, "w") as handle:
            fill(handle)
            handle.flush()


def write_checkpoint(path, checkpoint: Mapping[str, Any]) -> None:
    """Write a checkpoint atomically (the old file stays intact until the new one is complete).

    Layout: root attrs ``format``, ``version``, ``params`` (JSON), ``phase``, ``rng_state``
    (JSON), ``status``/``message`` once finished; groups ``engine`` (the engine's
    ``get_state()``), ``setup`` (base positions, arrest check time), ``detector``
    (the sample history), ``run`` (step counters, averaging window, snapshot count,
    accumulated wall time, rejected averaging windows), ``accumulators/<k>`` (each
    accumulator's ``get_state()``) and, in the averaging phase, ``window_start_accumulators/<k>``
    (their states when the window began, to which a rejected window returns them).
    """

    def fill(handle):
        handle.attrs["format"] = _CHECKPOINT_FORMAT
        handle.attrs["version"] = _FORMAT_VERSION
        handle.attrs["params"] = checkpoint["params"].to_json()
        handle.attrs["phase"] = checkpoint["phase"]
        handle.attrs["rng_state"] = json.dumps(checkpoint["rng_state"])
        handle.attrs["accumulator_types"] = json.dumps(checkpoint["accumulator_types"])
        for group in ("engine", "setup", "detector", "run"):
            _write_tree(handle.create_group(group), checkpoint[group])
        accumulators = handle.create_group("accumulators")
        for k, state in enumerate(checkpoint["accumulators"]):
            _write_tree(accumulators.create_group(str(k)), state)
        if checkpoint.get("window_start_accumulators") is not None:
            window_start = handle.create_group("window_start_accumulators")
            for k, state in enumerate(checkpoint["window_start_accumulators"]):
                _write_tree(window_start.create_group(str(k)), state)

    _atomic_h5(Path(path), fill)


def read_checkpoint(path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`write_checkpoint`."""
    with _opened(path, "checkpoint", _CHECKPOINT_FORMAT, "delete it to start the run over, or restore a copy") \
            as handle:
        out = {
            "params": ChuteParams.from_json(str(handle.attrs["params"])),
            "phase": str(handle.attrs["phase"]),
            "rng_state": json.loads(str(handle.attrs["rng_state"])),
            "accumulator_types": json.loads(str(handle.attrs["accumulator_types"])),
        }
        for group in ("engine", "setup", "detector", "run"):
            out[group] = _read_tree(handle[group])
        acc = handle["accumulators"]
        out["accumulators"] = [_read_tree(acc[str(k)]) for k in range(len(acc))]
        if "window_start_accumulators" in handle:
            start = handle["window_start_accumulators"]
            out["window_start_accumulators"] = [_read_tree(start[str(k)]) for k in range(len(start))]
    return out


# ---------------------------------------------------------------------------------------
# Result.
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChuteResult:
    """Outcome of :func:`run_chute`.

    Attributes
    ----------
    status : ChuteStatus
    message : str
        Why the run ended with this status.
    steady_time : float or None
        Time at which the steady state was detected.
    averaging_window : (float, float) or None
        (t_start, t_end) of the averaging window (only after a steady detection).
    n_snapshots : int
        Snapshots handed to each accumulator.
    time, kinetic_energy, mean_velocity_x, mean_height, contacts_per_particle : ndarray (n_samples,)
        Detector samples: time, m⟨|v|²⟩/2 per flowing particle, ⟨v_x⟩, ⟨z⟩, and
        (2 M_flow-flow + M_base)/N.
    final_positions, final_velocities, final_angular_velocities : ndarray (N, 3)
    base_positions : ndarray (N_b, 3)
    final_state : dict
        The engine's ``get_state()`` at the end (feed to ``DEMSystem.set_state``).
    drifts : dict
        Relative drifts used for the final classification.
    wall_time : float
        Seconds of wall time (summed over resumed segments).
    steps_per_second : float
        Time steps per wall-clock second.
    params : ChuteParams
    """

    status: ChuteStatus
    message: str
    steady_time: float | None
    averaging_window: tuple[float, float] | None
    n_snapshots: int
    time: np.ndarray
    kinetic_energy: np.ndarray
    mean_velocity_x: np.ndarray
    mean_height: np.ndarray
    contacts_per_particle: np.ndarray
    final_positions: np.ndarray
    final_velocities: np.ndarray
    final_angular_velocities: np.ndarray
    base_positions: np.ndarray
    final_state: dict = field(repr=False)
    drifts: dict = field(default_factory=dict)
    wall_time: float = 0.0
    steps_per_second: float = 0.0
    params: ChuteParams = field(default_factory=ChuteParams)

    @property
    def is_steady(self) -> bool:
        return self.status == ChuteStatus.STEADY


_RESULT_ARRAYS = (
    "time", "kinetic_energy", "mean_velocity_x", "mean_height", "contacts_per_particle",
    "final_positions", "final_velocities", "final_angular_velocities", "base_positions",
)


def write_result(path, result: ChuteResult) -> None:
    """Write a :class:`ChuteResult` to HDF5 atomically (arrays as datasets, the rest as attrs)."""

    def fill(handle):
        handle.attrs["format"] = _RESULT_FORMAT
        handle.attrs["version"] = _FORMAT_VERSION
        handle.attrs["status"] = result.status.value
        handle.attrs["message"] = result.message
        handle.attrs["steady_time"] = np.nan if result.steady_time is None else result.steady_time
        window = (np.nan, np.nan) if result.averaging_window is None else result.averaging_window
        handle.attrs["averaging_window"] = np.asarray(window, dtype=np.float64)
        handle.attrs["n_snapshots"] = result.n_snapshots
        handle.attrs["wall_time"] = result.wall_time
        handle.attrs["steps_per_second"] = result.steps_per_second
        handle.attrs["params"] = result.params.to_json()
        handle.attrs["drifts"] = json.dumps({k: (list(v) if isinstance(v, tuple) else v) for k, v in result.drifts.items()})
        for name in _RESULT_ARRAYS:
            handle.create_dataset(name, data=getattr(result, name))
        _write_tree(handle.create_group("final_state"), result.final_state)

    _atomic_h5(Path(path), fill)


def read_result(path) -> ChuteResult:
    """Read a :class:`ChuteResult` written by :func:`write_result`."""
    with _opened(path, "result file", _RESULT_FORMAT, "delete it and the checkpoint to run again") as handle:
        steady_time = float(handle.attrs["steady_time"])
        window = tuple(float(v) for v in handle.attrs["averaging_window"])
        drifts = json.loads(str(handle.attrs["drifts"]))
        if "window" in drifts:
            drifts["window"] = tuple(drifts["window"])
        return ChuteResult(
            status=ChuteStatus(str(handle.attrs["status"])),
            message=str(handle.attrs["message"]),
            steady_time=None if math.isnan(steady_time) else steady_time,
            averaging_window=None if math.isnan(window[0]) else window,
            n_snapshots=int(handle.attrs["n_snapshots"]),
            **{name: handle[name][()] for name in _RESULT_ARRAYS},
            final_state=_read_tree(handle["final_state"]),
            drifts=drifts,
            wall_time=float(handle.attrs["wall_time"]),
            steps_per_second=float(handle.attrs["steps_per_second"]),
            params=ChuteParams.from_json(str(handle.attrs["params"])),
        )


