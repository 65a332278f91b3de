"""The shipped reference DEM dataset: its definition, where it lives, how to regenerate it.

The dataset is a set of steady chute flows of this project's own DEM with the paper's
contact parameters (Sec. II: k_n = 2·10^5, γ_n = 50, k_t = 2/7 k_n, γ_t = γ_n, μ_c = 0.5,
Δt = t_c/50), coarse grained at w = 0.05 and w = 1 (Δz = 0.05) and stored as small HDF5
profile files (``rheology.profiles`` schema) in ``dem_reference/data/reference/``, and the
DEM's stopping heights h_stop(θ) (:data:`STOPPING_FILE`). It is what ``chute compare`` uses
when it is given no files. ``chute dem --reference --reference-dir
dem_reference/data/reference`` regenerates it (:func:`run_reference`; without
``--reference-dir`` the files go to ``./chute-reference``): the runs are deterministic for
their seeds with one numba thread per run, so a regeneration on the same CPU reproduces the
data of this definition bit for bit (of the attributes, the ``created`` and wall-time ones
and the content digest over them differ);
on another CPU the chaotic trajectories differ and the files agree statistically
(:func:`compare_datasets`; ``run_reference(seed=...)`` gives another trajectory of the same
runs on any machine). Each file's provenance attributes record its settings
(``docs/validation.md``).

The runs (:func:`reference_runs`; measurements in ``docs/validation.md``), all in a 10 × 5
box: N = 2000 flowing particles (h ≈ 36 d) at 21°, 22° and 23°; N = 1200 (h ≈ 22 d) at 24°;
N = 600 (h ≈ 11.5 d, the size of the paper's N = 2000 runs in its 20 × 10 box) at 26°,
26.5°, 27.5° and 28°; and a thickness series (:data:`THICKNESS_SERIES`) at 22°, 24° and 26°.
By Eq 2 (θ1_stop = 17.6°, θ2_stop = 32.3°, A = 3.84) θ_stop ≈ 21.8° at h = 10.8, ≈ 20.0° at
h = 22 and ≈ 19.1° at h = 36, and flows accelerate above θ_acc ≈ 29°: the dataset spans
21°–28°, each inclination at a height that flows steadily there (in this box, thin flows
less than ~4° above θ_stop keep slowing down for hundreds of time units). The compute budget
(two runs in parallel with one numba thread each on a 2-core machine) sets the rest:

- the start is the seeded random insertion with a Bagnold-shaped down-slope velocity whose
  depth average is the flow rule ū = β √(g h cos θ) h/h_stop(θ), with h_stop from Eq 2 and
  β = ``FLOW_RULE_BETA`` = 0.15: it only shortens the transient;
- every run flows for ``RUN_IN_TIME`` = 300 time units before the steady-state detector
  looks (``dem_reference.chute``: relative drifts of kinetic energy and mean velocity below
  max(5%, ``DRIFT_SIGNIFICANCE`` = 3 standard errors), the errors corrected for
  autocorrelation) at a ``STEADY_WINDOW`` = 200 time-unit window (250 for the other runs
  with N ≥ 1000, 300 for the N = 2000 runs), waiting at most ``MAX_TIME`` = 2000;
- the averaging window is ``AVERAGING_TIME`` = 200 time units with a snapshot every
  ``SNAPSHOT_INTERVAL`` = 0.05 — shorter than the paper's 500 time units at every t_c/2,
  which the noise of the profiles reflects — and ``THIN_AVERAGING_TIME`` = 1000 time units
  for the runs with N < ``THIN_N_FLOW`` = 1000 (h ≲ 18 d), whose mean velocity wanders over
  hundreds of time units (they wait at most ``THIN_MAX_TIME`` = 3500); a window whose
  drifts fail the detector's test is rejected and the detector looks again
  (``dem_reference.chute``), so a slow fluctuation of a thin flow delays its profiles instead
  of losing them; stationarity over the window is also recorded from block averages of the
  mean velocity (first half vs second half, provenance attributes ``stationarity_*``);
- each run with N < ``THIN_N_FLOW`` is an ensemble of ``THIN_REALIZATIONS`` = 3
  realizations, seeds 2013, 2014 and 2015 (three rough bases and insertions): thin layers on
  different bases of this small box differ in flow rate and profile by more than a window's
  statistical error, so one base would be a sample, not the flow. The realizations' final
  coarse-graining sums are added (``CoarseGraining.add_state``), which is one coarse graining
  over the snapshots of all three; their work directories are ``<name>_seed<seed>``, and the
  file's ``seeds``, ``n_accumulations`` and ``realization_*`` attributes record them.

Stopping heights: at each inclination of :data:`STOPPING_N_FLOWS`, layers of four sizes, each
with every seed of :data:`STOPPING_SEEDS`, run with the detector off for
``STOPPING_MAX_TIME`` = 800 or until arrested; h_stop is bracketed between the arrested and
the flowing layers (:mod:`dem_reference.stopping`).

Shipped files keep the fields the calibration and the comparison use plus the contact and
kinetic stress, traction, granular temperature and coordination number
(:data:`REFERENCE_FIELDS`; 0.29–0.74 MB per file, 8.1 MB in all); the fabric, the reduced
kinetic stress (Eq 34: already inside ``stress``), the objective descriptors and the raw
moments are dropped — they are in the full-size profiles that ``chute dem --reference``
leaves in its work directory, and the descriptors are recomputed from the tensors by
``rheology.tensors.decompose``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

__all__ = [
    "REFERENCE_BOX",
    "REFERENCE_N_FLOW",
    "REFERENCE_THETAS_DEG",
    "AVERAGING_TIME",
    "THIN_N_FLOW",
    "THIN_AVERAGING_TIME",
    "THIN_MAX_TIME",
    "THIN_REALIZATIONS",
    "RUN_IN_TIME",
    "DRIFT_SIGNIFICANCE",
    "THICKNESS_SERIES",
    "SNAPSHOT_INTERVAL",
    "REFERENCE_FIELDS",
    "ReferenceRun",
    "REFERENCE_RUNS",
    "select_runs",
    "reference_directory",
    "reference_files",
    "run_reference",
    "slim_profiles",
    "stopping_height",
    "stopping_angle_deg",
    "start_velocity_scale",
    "stationarity",
    "ensemble_stationarity",
    "STOPPING_N_FLOWS",
    "STOPPING_SEEDS",
    "STOPPING_MAX_TIME",
    "STOPPING_FILE",
    "STOPPING_RUN_NAME",
    "stopping_tasks",
    "run_stopping_heights",
    "reference_stopping_heights",
    "RegenerationCheck",
    "compare_datasets",
]

REFERENCE_BOX = (10.0, 5.0)
REFERENCE_N_FLOW = 600
REFERENCE_THETAS_DEG = (26.0, 26.5, 27.5, 28.0)
#: Averaging window after the steady detection (time units; paper: 500).
AVERAGING_TIME = 200.0
#: Runs with fewer flowing particles than this (h ≲ 18 d) average over ``THIN_AVERAGING_TIME``:
#: their mean velocity wanders over hundreds of time units, and they are cheap.
#: ``THIN_MAX_TIME`` leaves room for one rejected window.
THIN_N_FLOW = 1000
THIN_AVERAGING_TIME = 1000.0
THIN_MAX_TIME = 3500.0
#: Realizations (seeds ``SEED``, ``SEED + 1``, ...: other rough bases and insertions) whose
#: coarse-graining sums make up each run with N < ``THIN_N_FLOW``: the profiles of thin layers
#: on different bases differ by more than one window's statistical error.
THIN_REALIZATIONS = 3
#: Time between coarse-grained snapshots (paper: t_c/2 = 0.0025).
SNAPSHOT_INTERVAL = 0.05
#: Every run flows at least this long before the detector looks (ChuteParams.run_in_time):
#: thin flows relax for hundreds of time units, and a window that catches the end of that
#: relaxation in one trajectory misses it in another.
RUN_IN_TIME = 300.0
#: Detector window (time units) and the longest wait for a steady state.
STEADY_WINDOW = 200.0
MAX_TIME = 2000.0
#: Drifts within this many standard errors count as noise (ChuteParams.drift_significance).
#: Thin flows in this box fluctuate by ±15 % over ~100 time units; with four 2σ tests a
#: stationary flow failed one in about five windows, with 3σ one in about a hundred, while a
#: run still relaxing (drifts of 4σ and more over a window) is caught.
DRIFT_SIGNIFICANCE = 3.0
#: β of the flow rule ū = β √(g h cos θ) h/h_stop(θ) that sets the initial mean velocity.
FLOW_RULE_BETA = 0.15
#: Taller runs at lower inclinations (h ≈ 23 d, θ_stop(23) ≈ 20.0°): longer detector window.
TALL_N_FLOW = 1200
TALL_THETAS_DEG = (24.0,)
TALL_STEADY_WINDOW = 250.0
#: Deep runs near the stopping angle (h ≈ 36 d, θ_stop(36) ≈ 19.1°): slower, longer transients.
DEEP_N_FLOW = 2000
DEEP_THETAS_DEG = (21.0, 22.0, 23.0)
DEEP_STEADY_WINDOW = 300.0
#: Thickness series (h/h_stop from about 1.5 to 5 with the runs above) at 22°, 24° and 26°:
#: inclination -> numbers of flowing particles (h ≈ N/57 d in the 10 × 5 box); a layer at 26°
#: thicker than that keeps accelerating for longer than a run's time budget.
THICKNESS_SERIES = {
    22.0: (1030, 1375),
    24.0: (430, 575, 860, 1720),
    26.0: (345, 460, 1030),
}
#: Detector window of the series runs from this N on (as for the tall runs).
SERIES_TALL_N_FLOW = 1000
#: Eq 2 of the paper.
THETA1_STOP_DEG, THETA2_STOP_DEG, A_STOP = 17.6, 32.3, 3.84
#: Volume fraction used for the flow height h in the start-up estimate.
START_VOLUME_FRACTION = 0.55
#: Seed of every reference run (base and insertion).
SEED = 2013

#: Stopping-height brackets (:mod:`dem_reference.stopping`): per inclination the numbers of
#: flowing particles tried (10 × 5 box, h ≈ N/57 d), each with every seed of
#: ``STOPPING_SEEDS``, and how long a layer must keep moving to count as flowing.
STOPPING_N_FLOWS = {
    22.0: (640, 720, 820, 1000),
    24.0: (260, 300, 350, 400),
    26.0: (190, 220, 250, 300),
}
STOPPING_SEEDS = (2013, 2014)
STOPPING_MAX_TIME = 800.0
#: File of the bracketed stopping heights in the reference directory.
STOPPING_FILE = "stopping_heights.json"
#: Name that selects the stopping-height brackets in ``--reference-runs``.
STOPPING_RUN_NAME = "stopping_heights"

#: Fields kept in the shipped files (the full set stays in the run's work directory).
REFERENCE_FIELDS = (
    "z", "density", "volume_fraction", "velocity",
    "stress", "contact_stress", "kinetic_stress", "traction",
    "granular_temperature", "coordination_number", "shear_rate", "inertial_number",
)


@dataclass(frozen=True)
class ReferenceRun:
    """One run of the reference dataset.

    Attributes
    ----------
    name : str
        File stem of its profiles.
    params : ChuteParams
        The run (of its first realization: ``params.seed == seeds[0]``).
    seeds : tuple of int
        Seeds (base and insertion) of its realizations; default ``(params.seed,)``. With
        several, the file holds the ensemble average: the realizations' coarse-graining sums
        added (``CoarseGraining.add_state``).
    """

    name: str
    params: object
    seeds: tuple = ()

    def __post_init__(self):
        seeds = tuple(int(seed) for seed in self.seeds) or (int(self.params.seed),)
        if seeds[0] != self.params.seed or len(set(seeds)) != len(seeds):
            raise ValueError(f"ReferenceRun {self.name}: seeds {seeds} must be distinct and start "
                             f"with params.seed = {self.params.seed}")
        object.__setattr__(self, "seeds", seeds)

    def realizations(self) -> tuple[tuple[str, object], ...]:
        """(work name, ChuteParams) of each realization: the run's own name for a single one,
        ``<name>_seed<seed>`` for each of several."""
        if len(self.seeds) == 1:
            return ((self.name, self.params),)
        return tuple((f"{self.name}_seed{seed}", dataclasses.replace(self.params, seed=seed))
                     for seed in self.seeds)

    def reseeded(self, seed: int) -> "ReferenceRun":
        """The same run with the seeds ``seed``, ``seed + 1``, ... (as many as it has)."""
        seeds = tuple(int(seed) + k for k in range(len(self.seeds)))
        return dataclasses.replace(self, params=dataclasses.replace(self.params, seed=seeds[0]),
                                   seeds=seeds)


def _params(theta_deg: float, n_flow: int = REFERENCE_N_FLOW, steady_window: float = STEADY_WINDOW):
    from .chute import ChuteParams

    thin = n_flow < THIN_N_FLOW
    return ChuteParams(theta_deg=theta_deg, n_flow=n_flow, box=REFERENCE_BOX, seed=SEED,
                       max_time=THIN_MAX_TIME if thin else MAX_TIME,
                       averaging_time=THIN_AVERAGING_TIME if thin else AVERAGING_TIME,
                       snapshot_interval=SNAPSHOT_INTERVAL, steady_window=steady_window,
                       run_in_time=RUN_IN_TIME, drift_significance=DRIFT_SIGNIFICANCE, n_threads=1)


def reference_runs() -> tuple[ReferenceRun, ...]:
    """The definition of the dataset (built lazily: ChuteParams imports the DEM package),
    largest runs first, so that parallel workers finish together."""
    runs = [(DEEP_N_FLOW, theta, DEEP_STEADY_WINDOW, f"_n{DEEP_N_FLOW}") for theta in DEEP_THETAS_DEG]
    runs += [(TALL_N_FLOW, theta, TALL_STEADY_WINDOW, f"_n{TALL_N_FLOW}") for theta in TALL_THETAS_DEG]
    runs += [(REFERENCE_N_FLOW, theta, STEADY_WINDOW, "") for theta in REFERENCE_THETAS_DEG]
    runs += [(n_flow, theta, TALL_STEADY_WINDOW if n_flow >= SERIES_TALL_N_FLOW else STEADY_WINDOW,
              f"_n{n_flow}") for theta, n_flows in THICKNESS_SERIES.items() for n_flow in n_flows]
    runs.sort(key=lambda run: -run[0])
    return tuple(ReferenceRun(f"reference_theta{theta:g}{suffix}", _params(theta, n_flow, window),
                              tuple(SEED + k for k in range(THIN_REALIZATIONS if n_flow < THIN_N_FLOW else 1)))
                 for n_flow, theta, window, suffix in runs)


def stopping_tasks(work_directory: str | os.PathLike, progress: bool = False):
    """The layers of the stopping-height brackets (:data:`STOPPING_N_FLOWS`), as tasks.

    Every layer starts like a reference run (seeded base and insertion, flow-rule velocity) and
    runs with the detector off for ``STOPPING_MAX_TIME`` or until it is arrested.
    """
    from .chute import ChuteParams
    from .stopping import StoppingTask

    directory = os.fspath(Path(work_directory) / "stopping")
    tasks = []
    for theta, n_flows in STOPPING_N_FLOWS.items():
        for n_flow in n_flows:
            for seed in STOPPING_SEEDS:
                params = ChuteParams(theta_deg=theta, n_flow=n_flow, box=REFERENCE_BOX, seed=seed,
                                     max_time=STOPPING_MAX_TIME, averaging_time=AVERAGING_TIME,
                                     snapshot_interval=SNAPSHOT_INTERVAL, detect_steady=False,
                                     n_threads=1)
                tasks.append(StoppingTask(params, f"stopping_theta{theta:g}_n{n_flow}_seed{seed}", directory,
                                          velocity_scale=start_velocity_scale(params),
                                          progress=progress))
    # thickest layers first, so that parallel workers finish together
    return sorted(tasks, key=lambda t: -t.params.n_flow)


def run_stopping_heights(directory: str | os.PathLike = "chute-reference",
                         work_directory: str | os.PathLike = "chute-reference-work",
                         workers: int = 1, scheduler=None, progress: bool = True):
    """Run the stopping-height brackets and write :data:`STOPPING_FILE` into ``directory``
    (default ``./chute-reference``; :func:`reference_directory` updates the shipped file).

    Returns
    -------
    list of StoppingHeight
        One per inclination of :data:`STOPPING_N_FLOWS`.
    """
    import json

    from rheology.atomic import atomic_write_text

    from .stopping import bracket_stopping_height, run_stopping_task
    from .sweep import run_sweep

    target = Path(directory)
    outcomes = run_sweep(stopping_tasks(work_directory, progress=progress and workers == 1),
                         workers=workers, scheduler=scheduler, progress=progress,
                         runner=run_stopping_task)
    heights = [bracket_stopping_height([o for o in outcomes if o.theta_deg == theta])
               for theta in STOPPING_N_FLOWS]
    target.mkdir(parents=True, exist_ok=True)
    document = {"protocol": "dem_reference.stopping", "box": list(REFERENCE_BOX),
                "max_time": STOPPING_MAX_TIME, "seeds": list(STOPPING_SEEDS),
                "regenerate": "chute dem --reference",
                "stopping_heights": [h.to_dict() for h in heights]}
    atomic_write_text(target / STOPPING_FILE, json.dumps(document, indent=1) + "\n")
    return heights


def reference_stopping_heights(directory: str | os.PathLike | None = None, name: str | None = None):
    """The stopping heights (:data:`STOPPING_FILE`, or ``name``) of ``directory`` (default: the
    shipped ones), one StoppingHeight per inclination.

    Raises
    ------
    FileNotFoundError
        If the file is missing: regenerate it with ``chute dem --reference``.
    """
    import json

    from .stopping import StoppingHeight

    path = (reference_directory() if directory is None else Path(directory)) / (name or STOPPING_FILE)
    if not path.is_file():
        raise FileNotFoundError(f"no stopping heights ({STOPPING_FILE}) in {path.parent}; "
                                "regenerate them with `chute dem --reference`")
    document = json.loads(path.read_text())
    return [StoppingHeight.from_dict(h) for h in document["stopping_heights"]]


def select_runs(names: Sequence[str] | None = None) -> tuple[ReferenceRun, ...]:
    """The reference runs named in ``names`` (file stems), all of them if None.

    Raises
    ------
    ValueError
        If a name is not a reference run (the message lists the valid names).
    """
    runs = reference_runs()
    if names is None:
        return runs
    known = {run.name: run for run in runs}
    unknown = [name for name in names if name not in known]
    if unknown:
        raise ValueError(f"unknown reference run(s) {', '.join(unknown)}; "
                         f"the reference runs are {', '.join(known)}")
    if not names:
        raise ValueError("select_runs: no run names given (None selects all)")
    return tuple(run for run in runs if run.name in set(names))


def __getattr__(name):  # REFERENCE_RUNS without importing the DEM at module import
    if name == "REFERENCE_RUNS":
        return reference_runs()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def stopping_height(theta_deg: float) -> float:
    """h_stop(θ) (d) from Eq 2: the inverse of tan θ_stop(h); inf at or below θ1_stop."""
    t1 = math.tan(math.radians(THETA1_STOP_DEG))
    t2 = math.tan(math.radians(THETA2_STOP_DEG))
    t = math.tan(math.radians(theta_deg))
    if t <= t1:
        return math.inf
    return A_STOP * ((t2 - t1) / (t - t1) - 1.0)


def stopping_angle_deg(height: float) -> float:
    """θ_stop(h) in degrees, Eq 2."""
    t1 = math.tan(math.radians(THETA1_STOP_DEG))
    t2 = math.tan(math.radians(THETA2_STOP_DEG))
    return math.degrees(math.atan(t1 + (t2 - t1) / (height / A_STOP + 1.0)))


def start_velocity_scale(params) -> float:
    """Factor on the μ(I) Bagnold start profile that gives the flow-rule mean velocity.

    Bagnold depth average: 0.4 I √(ν cos θ) h^{3/2} (μ(I) with the paper's Eq 41); flow rule:
    β √(h cos θ) h/h_stop(θ) (g = 1).
    """
    from rheology import MuIRheology

    lx, ly = params.box
    nu = START_VOLUME_FRACTION
    h = params.n_flow * math.pi / 6.0 / (nu * lx * ly)
    cos = math.cos(params.theta)
    inertial = float(MuIRheology().inertial_number(math.tan(params.theta)))
    bagnold = 0.4 * inertial * math.sqrt(nu * cos) * h * math.sqrt(h)
    rule = FLOW_RULE_BETA * math.sqrt(h * cos) * h / stopping_height(params.theta_deg)
    return rule / bagnold if bagnold > 0 else 0.0


def stationarity(result) -> dict[str, float]:
    """Block-average check of the averaging window from the run's detector samples.

    The mean velocity u(t) over the averaging window is split into two halves; returns their
    means, the standard error of the difference from block averages (blocks of 20 time units,
    longer than the correlation time) and the difference in units of that error.
    """
    import numpy as np

    t0, t1 = result.averaging_window
    inside = (result.time >= t0) & (result.time <= t1)
    t, u = result.time[inside], result.mean_velocity_x[inside]
    middle = 0.5 * (t0 + t1)
    halves = [u[t < middle], u[t >= middle]]
    block = 20.0
    errors = []
    for part, (a, b) in zip(halves, ((t0, middle), (middle, t1))):
        tt = t[(t >= a) & (t < b)] if b != t1 else t[(t >= a) & (t <= b)]
        index = ((tt - a) // block).astype(int)
        means = np.array([part[index == k].mean() for k in np.unique(index)])
        errors.append(means.std(ddof=1) / math.sqrt(means.size) if means.size > 1 else math.nan)
    difference = float(halves[1].mean() - halves[0].mean())
    error = float(math.hypot(*errors))
    return {"stationarity_u_first_half": float(halves[0].mean()),
            "stationarity_u_second_half": float(halves[1].mean()),
            "stationarity_difference_error": error,
            "stationarity_difference_sigma": difference / error if error > 0 else math.nan}


def reference_directory() -> Path:
    """``dem_reference/data/reference`` inside the installed package."""
    from importlib import resources

    return Path(str(resources.files("dem_reference") / "data" / "reference"))


def reference_files(directory: str | os.PathLike | None = None) -> list[Path]:
    """The shipped reference profile files, sorted by inclination.

    Raises
    ------
    FileNotFoundError
        If the directory holds no ``reference_theta*.h5`` (the dataset was not shipped or
        not generated yet): regenerate it with ``chute dem --reference``.
    """
    folder = reference_directory() if directory is None else Path(directory)
    def inclination(path: Path) -> float:
        try:
            return float(path.stem.removeprefix("reference_theta").split("_")[0])
        except ValueError:
            return math.inf

    files = sorted(folder.glob("reference_theta*.h5"), key=lambda p: (inclination(p), p.name))
    if not files:
        raise FileNotFoundError(
            f"no reference profiles (reference_theta*.h5) in {folder}; regenerate the dataset "
            "with `chute dem --reference --workers 2 --reference-dir dem_reference/data/reference` "
            "(a long computation: docs/validation.md)")
    return files


def slim_profiles(profiles, fields: Sequence[str] = REFERENCE_FIELDS):
    """A copy of ``profiles`` keeping only ``fields`` (those present) in every set."""
    from rheology.profiles import Profiles, ProfileSet

    sets = []
    for profile_set in profiles:
        kept = {k: profile_set[k] for k in fields if k in profile_set}
        sets.append(ProfileSet(kept, width=profile_set.width, name=profile_set.name,
                               units={k: profile_set.units_of(k) for k in kept}))
    return Profiles(sets, provenance=profiles.provenance, source=profiles.source)


def run_reference(directory: str | os.PathLike = "chute-reference",
                  work_directory: str | os.PathLike = "chute-reference-work",
                  workers: int = 1, scheduler=None, progress: bool = True,
                  only: Sequence[str] | None = None, seed: int | None = None):
    """Run the reference dataset and write its profile files.

    Every realization of every run (:attr:`ReferenceRun.realizations`) is one task of the
    sweep; a run of several realizations gets its profiles from their summed coarse-graining
    states (the final accumulator of each realization's checkpoint,
    ``CoarseGraining.add_state``): one coarse graining over the snapshots of all of them.

    Parameters
    ----------
    directory : path
        Where the slim profile files go (default ``./chute-reference``); pass
        :func:`reference_directory` to update the files shipped in the package.
    work_directory : path
        Checkpoints and full-size profiles of the realizations (resumable: rerun the same
        command).
    workers : int
        Local processes (2 on the project's 2-core machines).
    scheduler : str or distributed.Client, optional
        Dask scheduler instead of local processes.
    progress : bool
    only : sequence of str, optional
        Names (file stems, e.g. ``reference_theta22_n2000``) of the runs to regenerate;
        default all. The runs are independent, so a subset gives the same files as a full
        regeneration.
    seed : int, optional
        Seed of the first realization of every run instead of :data:`SEED` (a run of k
        realizations takes ``seed``, ..., ``seed + k − 1``): other trajectories of the same
        flows, which :func:`compare_datasets` compares with the shipped files within their
        statistical errors on any machine.

    Returns
    -------
    list of SweepOutcome
        One per run (of a run of several realizations: steady if all of them are, times and
        snapshots summed); runs that did not become steady produce no file.
    """
    from .sweep import SweepTask, run_sweep

    runs = select_runs(only)  # before anything is made
    if seed is not None:
        from rheology.base import check_number

        check_number("seed", seed, low=0, integer=True)
        runs = [run.reseeded(seed) for run in runs]
    target = Path(directory)
    target.mkdir(parents=True, exist_ok=True)
    tasks = [SweepTask(params, name, os.fspath(work_directory), threads_per_task=1,
                       checkpoint_every=25.0, progress=progress and workers == 1,
                       bagnold_velocity_scale=start_velocity_scale(params),
                       extra_provenance={"dataset": "dem_reference.reference",
                                         "regenerate": "chute dem --reference"})
             for run in runs for name, params in run.realizations()]
    outcomes = {o.name: o for o in run_sweep(tasks, workers=workers, scheduler=scheduler, progress=progress)}
    tasks_of = {task.name: task for task in tasks}
    finished = []
    for run in runs:
        parts = [outcomes[name] for name, _ in run.realizations()]
        path = target / f"{run.name}.h5"
        if all(part.profiles_path is not None for part in parts):
            profiles = _run_profiles(run, [tasks_of[part.name] for part in parts], Path(work_directory))
            profiles.write(path)
            os.chmod(path, 0o644)
        else:
            path = None
        finished.append(_run_outcome(run, parts, path))
    return finished


def _run_profiles(run: ReferenceRun, tasks, work_directory: Path):
    """The slim profiles of a run from its realizations' tasks (all steady)."""
    import numpy as np

    from rheology.profiles import Profiles

    from .checkpoint import read_checkpoint
    from .chute import read_result
    from .profiles_run import make_coarse_graining
    from .sweep import checkpointed_state

    results = [read_result(work_directory / task.name / "result.h5") for task in tasks]
    first = Profiles.read(tasks[0].profiles_path)
    if len(tasks) == 1:
        profiles = slim_profiles(first)
        profiles.provenance.update(stationarity(results[0]))
        return profiles
    merged = make_coarse_graining(run.params, widths=tasks[0].widths, dz=tasks[0].dz)
    for task in tasks:
        stored = read_checkpoint(work_directory / task.name / "checkpoint.h5")
        merged.add_state(checkpointed_state(stored["accumulators"][0]))
    windows = [stationarity(result) for result in results]
    provenance = {**first.provenance, **merged.provenance(), **ensemble_stationarity(windows),
                  "run_name": run.name, "label": run.name,
                  "seeds": np.array(run.seeds, dtype=np.int64),
                  "realization_steady_times": np.array([r.steady_time for r in results]),
                  "status_message": "; ".join(f"seed {s}: {r.message}" for s, r in zip(run.seeds, results)),
                  "wall_time_s": float(sum(r.wall_time for r in results))}
    return slim_profiles(merged.profiles(provenance=provenance))


def _run_outcome(run: ReferenceRun, parts, path):
    """The SweepOutcome of a run from those of its realizations."""
    if len(parts) == 1:
        return dataclasses.replace(parts[0], profiles_path=None if path is None else str(path))
    unsteady = [part for part in parts if part.status != "steady"]
    status = unsteady[0].status if unsteady else "steady"
    message = "; ".join(f"seed {seed}: {part.message}" for seed, part in zip(run.seeds, parts))
    return dataclasses.replace(parts[0], name=run.name, status=status, message=message,
                               profiles_path=None if path is None else str(path),
                               n_snapshots=sum(part.n_snapshots for part in parts),
                               wall_time=sum(part.wall_time for part in parts))


def ensemble_stationarity(windows: Sequence[Mapping[str, float]]) -> dict:
    """The block-average check (:func:`stationarity`) of an ensemble of realizations.

    Returns the means of the realizations' half-window velocities and the error of the mean
    difference (errors added in quadrature, over the number of realizations), with each
    realization's window mean (``realization_u_mean``) and the standard error of their mean
    from their spread (``realization_u_error``), which, unlike the temporal error, includes
    the differences between the realizations' bases.
    """
    import numpy as np

    if len(windows) < 2:
        raise ValueError("ensemble_stationarity needs at least two realizations")
    n = len(windows)
    first = float(np.mean([w["stationarity_u_first_half"] for w in windows]))
    second = float(np.mean([w["stationarity_u_second_half"] for w in windows]))
    error = math.sqrt(sum(w["stationarity_difference_error"] ** 2 for w in windows)) / n
    means = np.array([0.5 * (w["stationarity_u_first_half"] + w["stationarity_u_second_half"]) for w in windows])
    return {"stationarity_u_first_half": first, "stationarity_u_second_half": second,
            "stationarity_difference_error": error,
            "stationarity_difference_sigma": (second - first) / error if error > 0 else math.nan,
            "realization_u_mean": means,
            "realization_u_error": float(means.std(ddof=1) / math.sqrt(n))}


@dataclass(frozen=True)
class RegenerationCheck:
    """Two versions of the reference dataset compared within their statistical errors.

    Attributes
    ----------
    runs : tuple of dict
        Per run found in both: ``name``, ``u_a``, ``u_b`` (mean down-slope velocity of the
        averaging window), ``error`` (√(σ_a² + σ_b²), σ from the block averages of the
        stationarity check: half the error of the difference of the window's two halves) and
        ``sigma`` = (u_b − u_a)/error.
    coefficients : tuple of dict
        Per calibrated coefficient: ``name``, ``a``, ``b`` with their standard errors and
        ``sigma`` = (b − a)/√(σ_a² + σ_b²).
    missing : tuple of str
        Runs present in only one of the two.
    """

    runs: tuple
    coefficients: tuple
    missing: tuple

    def worst(self) -> float:
        """Largest |sigma| over runs and coefficients."""
        values = [abs(r["sigma"]) for r in self.runs] + [abs(c["sigma"]) for c in self.coefficients]
        return max(values) if values else 0.0

    def format_table(self) -> str:
        lines = ["run                          u (a)     u (b)   error  (b-a)/error"]
        lines += [f"{r['name']:26s} {r['u_a']:9.4f} {r['u_b']:9.4f} {r['error']:7.4f} {r['sigma']:+8.2f}"
                  for r in self.runs]
        lines.append("coefficient                  a              b          (b-a)/error")
        lines += [f"{c['name']:14s} {c['a']:10.4g} ± {c['a_error']:<8.2g} {c['b']:10.4g} ± {c['b_error']:<8.2g} "
                  f"{c['sigma']:+8.2f}" for c in self.coefficients]
        if self.missing:
            lines.append("in one dataset only: " + ", ".join(self.missing))
        return "\n".join(lines)


def _window_velocity(profiles) -> tuple[float, float]:
    """Mean velocity of a run's window(s) and its error: from the realizations' spread for an
    ensemble, else half the error of the window halves' difference."""
    prov = profiles.provenance
    first, second = prov["stationarity_u_first_half"], prov["stationarity_u_second_half"]
    if "realization_u_error" in prov:
        return 0.5 * (float(first) + float(second)), float(prov["realization_u_error"])
    return 0.5 * (float(first) + float(second)), 0.5 * float(prov["stationarity_difference_error"])


def compare_datasets(directory_a, directory_b, width: float = 1.0) -> RegenerationCheck:
    """Compare two reference datasets (e.g. the shipped files and a regeneration on another
    machine, whose chaotic trajectories differ) run by run and through their calibrations.

    Runs are matched by file name; each dataset is calibrated on its own files
    (:func:`rheology.calibration.calibrate`, width ``width``).
    """
    from rheology.calibration import calibrate
    from rheology.profiles import Profiles

    files_a = {p.name: p for p in reference_files(directory_a)}
    files_b = {p.name: p for p in reference_files(directory_b)}
    common = sorted(set(files_a) & set(files_b))
    missing = tuple(sorted(set(files_a) ^ set(files_b)))
    if not common:
        raise ValueError(f"no reference run is in both {directory_a} and {directory_b}")
    runs = []
    for name in common:
        (ua, ea), (ub, eb) = (_window_velocity(Profiles.read(f[name])) for f in (files_a, files_b))
        error = math.hypot(ea, eb)
        runs.append({"name": Path(name).stem, "u_a": ua, "u_b": ub, "error": error,
                     "sigma": (ub - ua) / error if error > 0 else math.inf})
    cal_a, cal_b = (calibrate([files[n] for n in common], width=width) for files in (files_a, files_b))
    coefficients = []
    for (name, a, a_err, _, _), (_, b, b_err, _, _) in zip(cal_a.coefficient_table(), cal_b.coefficient_table()):
        error = math.hypot(a_err, b_err)
        coefficients.append({"name": name, "a": a, "a_error": a_err, "b": b, "b_error": b_err,
                             "sigma": (b - a) / error if error > 0 else 0.0})
    return RegenerationCheck(tuple(runs), tuple(coefficients), missing)
