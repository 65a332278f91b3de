"""Sweeps over (θ, N): serial, local processes and a Dask LocalCluster give identical results."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dem_reference.chute import ChuteParams
from dem_reference.sweep import SweepTask, run_sweep, sweep_tasks
from rheology.profiles import Profiles

# Tiny runs (a few hundred steps after the inserted particles have fallen onto the base, about
# 4 time units): the detector is made permissive (huge drift tolerance, tiny arrest threshold,
# gentle slopes so that E is not rising) so that the runs are declared steady just after the
# fall and averaged over 0.5 time units. This tests the machinery, not physics.
TINY = ChuteParams(n_flow=60, box=(4.0, 4.0), seed=3, sample_interval=0.05, steady_window=2.0,
                   drift_tolerance=1e6, averaging_time=0.5, max_time=10.0,
                   snapshot_interval=0.01, arrest_kinetic_energy=1e-12,
                   insertion_volume_fraction=0.35)
THETAS = (2.0, 4.0)
N_FLOWS = (50, 60)


def _tasks(directory):
    return sweep_tasks(THETAS, N_FLOWS, TINY, directory, checkpoint_every=None)


def _read_all(outcomes):
    out = {}
    for outcome in outcomes:
        assert outcome.status == "steady", outcome
        profiles = Profiles.read(outcome.profiles_path)
        out[outcome.name] = profiles
    return out


def _assert_same(a, b):
    # Exact: every run is the same code (numba's cached machine code, the same numpy) on the
    # same CPU and the same inputs, whichever process runs it; the files store float64 values.
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].names == b[name].names
        for set_name in a[name].names:
            left, right = a[name][set_name], b[name][set_name]
            assert left.keys() == right.keys()
            for field in left.keys():
                np.testing.assert_array_equal(left[field], right[field], err_msg=f"{name}/{field}")
        for key in ("theta_deg", "n_flow", "seed", "status", "n_snapshots", "steady_time"):
            assert a[name].provenance[key] == b[name].provenance[key]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    directory = tmp_path_factory.mktemp("serial")
    outcomes = run_sweep(_tasks(directory), workers=1, progress=False)
    return outcomes, _read_all(outcomes)


def test_sweep_covers_the_product_and_runs_differ(serial):
    outcomes, profiles = serial
    assert [(o.theta_deg, o.n_flow) for o in outcomes] == [(t, n) for t in THETAS for n in N_FLOWS]
    # mass: ∫ρ dz = N m/(lx ly) for each run (different N give different profiles); at
    # w = 0.05 the trapezoid rule on a grid as coarse as the kernel (c = 2 dz) is off by up to
    # ±4.9e-3 for one particle, depending on its offset from the grid (seen for these runs:
    # 8.6e-4), at w = 1 the kernel of the lowest particles reaches below the grid's z_min = -1
    # (a ~0.2% deficit)
    for outcome in outcomes:
        for width, tolerance in ((0.05, 5e-3), (1.0, 1e-2)):
            profile = profiles[outcome.name].width(width)
            mass = np.trapezoid(profile["density"], profile["z"])
            assert mass == pytest.approx(outcome.n_flow / 16.0, rel=tolerance)


def test_dask_local_cluster_equals_serial(serial, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, reference = serial
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  memory_limit="1GiB", dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        outcomes = run_sweep(_tasks(tmp_path), scheduler=client, progress=False)
    _assert_same(reference, _read_all(outcomes))


def test_process_pool_equals_serial_and_resume_reuses_results(serial, tmp_path):
    _, reference = serial
    outcomes = run_sweep(_tasks(tmp_path), workers=2, progress=False)
    _assert_same(reference, _read_all(outcomes))
    again = run_sweep(_tasks(tmp_path), workers=1, progress=False)  # finished: from checkpoints
    assert [o.wall_time for o in again] == [o.wall_time for o in outcomes]
    _assert_same(reference, _read_all(again))


def test_bad_sweeps(tmp_path):
    tasks = _tasks(tmp_path)
    with pytest.raises(ValueError, match="workers"):
        run_sweep(tasks, workers=0, progress=False)
    with pytest.raises(ValueError, match="unique"):
        run_sweep([tasks[0], tasks[0]], progress=False)
    with pytest.raises(ValueError, match="empty sweep"):
        sweep_tasks([], [60], TINY, tmp_path)
    with pytest.raises(ValueError, match="threads_per_task"):
        SweepTask(TINY, "x", str(tmp_path), threads_per_task=0)
    with pytest.raises(ValueError, match="name"):
        SweepTask(TINY, "a/b", str(tmp_path))


def test_cli_rejects_particle_numbers_without_inclinations(capsys):
    from solver.cli import main

    assert main(["dem", "--sweep-n-flow", "600", "--no-progress"]) == 2
    assert "--sweep-n-flow needs --sweep-theta-deg" in capsys.readouterr().err


def test_cli_rejects_reference_runs_without_reference(capsys):
    from solver.cli import main

    assert main(["dem", "--reference-runs", "reference_theta28", "--no-progress"]) == 2
    assert "--reference-runs needs --reference" in capsys.readouterr().err


def test_reference_run_selection():
    from dem_reference.reference import reference_runs, select_runs

    everything = reference_runs()
    names = [run.name for run in everything]
    assert len(set(names)) == len(names)
    assert select_runs(None) == everything
    picked = select_runs([names[-1], names[0]])
    assert [run.name for run in picked] == [names[0], names[-1]]  # dataset order
    with pytest.raises(ValueError, match="unknown reference run.*reference_theta99.*the reference runs are"):
        select_runs(["reference_theta99"])
    with pytest.raises(ValueError, match="no run names"):
        select_runs([])
    # every run is a single-thread run with the dataset's seed: that is what makes the
    # shipped files reproducible bit for bit
    assert all(run.params.n_threads == 1 and run.params.seed == 2013 for run in everything)
    # the thin runs are ensembles of consecutive seeds, the others single realizations
    from dem_reference.reference import THIN_N_FLOW, THIN_REALIZATIONS

    for run in everything:
        count = THIN_REALIZATIONS if run.params.n_flow < THIN_N_FLOW else 1
        assert run.seeds == tuple(range(2013, 2013 + count)), run.name
        names = [name for name, _ in run.realizations()]
        assert names == ([run.name] if count == 1 else [f"{run.name}_seed{s}" for s in run.seeds])
        assert [params.seed for _, params in run.realizations()] == list(run.seeds)
    with pytest.raises(ValueError, match="distinct and start with params.seed = 2013"):
        dataclasses.replace(everything[0], seeds=(2014, 2015))


def test_reference_seed_gives_the_same_runs_with_another_seed(tmp_path, monkeypatch, capsys):
    import dem_reference.sweep as sweep
    from dem_reference.reference import run_reference, select_runs
    from solver.cli import main

    captured = []

    class Captured(Exception):
        pass

    def capture(tasks, **kwargs):
        captured.extend(tasks)
        raise Captured

    monkeypatch.setattr(sweep, "run_sweep", capture)
    with pytest.raises(Captured):
        run_reference(tmp_path / "ref", tmp_path / "work", only=["reference_theta28", "reference_theta24_n1200"],
                      seed=3000)
    (defined_tall, defined_28) = select_runs(["reference_theta24_n1200", "reference_theta28"])
    assert len(defined_tall.seeds) == 1 and len(defined_28.seeds) == 3
    # a single realization takes the seed, an ensemble of three the seed and the next two
    assert [task.name for task in captured] == ["reference_theta24_n1200"] + [
        f"reference_theta28_seed{seed}" for seed in (3000, 3001, 3002)]
    expected = [dataclasses.replace(defined_tall.params, seed=3000)] + [
        dataclasses.replace(defined_28.params, seed=seed) for seed in (3000, 3001, 3002)]
    assert [task.params for task in captured] == expected

    assert main(["dem", "--reference-seed", "2014", "--no-progress"]) == 2
    assert "--reference-seed needs --reference" in capsys.readouterr().err
    target = tmp_path / "never"
    assert main(["dem", "--reference", "--reference-runs", "reference_theta28", "--reference-seed", "-1",
                 "--reference-dir", str(target), "--output", str(tmp_path / "w2"), "--no-progress"]) == 2
    assert "--reference-seed" in capsys.readouterr().err and not target.exists()


def test_an_ensemble_run_is_one_coarse_graining_over_its_realizations(tmp_path, monkeypatch):
    """A reference run of two realizations: its file is the sum of theirs — density and
    momentum the snapshot-weighted means of the realizations' (sum rule), the velocity their
    ratio — with the seeds, snapshots and windows of both in its provenance."""
    from dem_reference import reference
    from dem_reference.reference import ReferenceRun, run_reference

    params = dataclasses.replace(TINY, theta_deg=2.0, n_threads=1)
    run = ReferenceRun("reference_theta2", params, seeds=(3, 4))
    monkeypatch.setattr(reference, "reference_runs", lambda: (run,))
    (outcome,) = run_reference(tmp_path / "ref", tmp_path / "work", progress=False)
    assert outcome.name == "reference_theta2" and outcome.status == "steady", outcome
    merged = Profiles.read(outcome.profiles_path)
    parts = [Profiles.read(tmp_path / "work" / f"reference_theta2_seed{seed}.h5") for seed in (3, 4)]
    counts = np.array([part.provenance["n_snapshots"] for part in parts], dtype=float)
    prov = merged.provenance
    assert list(prov["seeds"]) == [3, 4] and prov["n_accumulations"] == 2 and prov["seed"] == 3
    assert prov["n_snapshots"] == counts.sum() == outcome.n_snapshots
    assert prov["averaging_window"] == pytest.approx(sum(p.provenance["averaging_window"] for p in parts))
    assert prov["realization_u_mean"].shape == (2,) and prov["realization_u_error"] > 0
    for width in (0.05, 1.0):
        density = [np.asarray(part.width(width)["density"]) for part in parts]
        momentum = [np.asarray(part.width(width)["momentum_density"]) for part in parts]
        expected_density = (counts[0] * density[0] + counts[1] * density[1]) / counts.sum()
        expected_momentum = (counts[0] * momentum[0] + counts[1] * momentum[1]) / counts.sum()
        got = merged.width(width)
        # sums regrouped: within a few eps of the largest value
        np.testing.assert_allclose(got["density"], expected_density, rtol=0,
                                   atol=1e-12 * expected_density.max())
        occupied = expected_density > 1e-6 * expected_density.max()
        np.testing.assert_allclose(np.asarray(got["velocity"])[occupied],
                                   expected_momentum[occupied] / expected_density[occupied, None],
                                   rtol=1e-9, atol=1e-12)
    # the statistical comparison of two ensembles uses the realizations' spread
    velocity, error = reference._window_velocity(merged)
    assert error == prov["realization_u_error"]
    assert velocity == pytest.approx(prov["realization_u_mean"].mean(), rel=1e-12)


def test_every_shipped_file_is_a_run_of_the_current_definition():
    """The shipped profiles were made with the parameters ``chute dem --reference`` runs now
    (a change of the definition without a regeneration fails here), and the thin runs average
    over the longer window."""
    from dem_reference.chute import ChuteParams
    from dem_reference.reference import (AVERAGING_TIME, THIN_AVERAGING_TIME, THIN_N_FLOW, reference_files,
                                         reference_runs)
    from rheology.profiles import Profiles

    shipped = {path.stem: path for path in reference_files()}
    runs = {run.name: run for run in reference_runs()}
    definition = {name: run.params for name, run in runs.items()}
    assert sorted(shipped) == sorted(definition)
    for name, params in definition.items():
        provenance = Profiles.read(shipped[name]).provenance
        assert ChuteParams.from_dict(provenance["chute_params"]) == params, name
        window = THIN_AVERAGING_TIME if params.n_flow < THIN_N_FLOW else AVERAGING_TIME
        assert params.averaging_time == window
        seeds = runs[name].seeds
        # an ensemble's window is the sum of its realizations' windows
        assert provenance["averaging_window"] == pytest.approx(len(seeds) * window, rel=1e-3), name
        assert list(np.atleast_1d(provenance.get("seeds", provenance["seed"]))) == list(seeds), name
        assert provenance.get("n_accumulations", 1) == len(seeds), name
