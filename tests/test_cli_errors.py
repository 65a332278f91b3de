"""What a new user meets first: clear one-line errors, strict JSON, quiet pipes, the version,
a first DEM run that can work (preset, compile notice, warnings, a sane progress bar)."""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from importlib import metadata
from pathlib import Path

import pytest

from solver.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["dem", "--theta-deg", "24", "--n-flow", "60", "--box", "4", "4", "--seed", "3",
        "--sample-interval", "0.01", "--steady-window", "0.04", "--drift-tolerance", "1e6",
        "--averaging-time", "0.1", "--max-time", "8", "--snapshot-interval", "0.01", "--threads", "1"]


def _errors(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_model_json_is_strict_json_with_null_for_what_is_not_finite(capsys):
    assert main(["model", "--theta-deg", "28", "--sigma-zz", "1.79e308", "--json"]) == 0
    out = capsys.readouterr().out
    assert "Infinity" not in out and "NaN" not in out
    result = json.loads(out, parse_constant=lambda name: pytest.fail(f"{name} is not JSON"))
    assert result["anisotropic"]["stress"][0][0] is None  # K σ_zz overflows
    assert result["anisotropic"]["inertial_number"] > 0  # the finite values stay
    parser = argparse.ArgumentParser()
    from rheology import cli

    cli.register(parser.add_subparsers())
    assert "null" in parser._subparsers._group_actions[0].choices["model"].format_help()


def test_output_into_a_closed_pipe_ends_quietly():
    process = subprocess.Popen([sys.executable, "-m", "solver.cli", "model", "--theta-deg", "28"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()  # like `| head` that has already exited
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 141 and "Traceback" not in err and "BrokenPipe" not in err


@pytest.mark.parametrize("argv", [["calibrate", "{d}"], ["compare", "{d}"], ["dem", "--initial", "{d}"]])
def test_a_directory_given_as_an_input_file_is_called_a_directory(tmp_path, capsys, argv):
    err = _errors(capsys, [a.format(d=tmp_path) for a in argv])
    assert f"{tmp_path} is a directory, not a file" in err


def test_inertial_number_of_something_that_is_not_a_number():
    from rheology import AnisotropicRheology, MuIRheology

    for model in (AnisotropicRheology(), MuIRheology()):
        for bad in (None, "0.5", [0.4, None], True):
            with pytest.raises(ValueError, match="must be a real number or an array of real numbers"):
                model.inertial_number(bad)
        with pytest.raises(ValueError, match="must be a real number"):
            model.friction(None)
        with pytest.raises(ValueError, match="contains NaN"):  # a number that is NaN is still NaN
            model.inertial_number(float("nan"))


def test_cg_widths_nan_is_refused_as_a_width(tmp_path, capsys):
    err = _errors(capsys, TINY + ["--cg-widths", "nan", "--output", str(tmp_path / "r")])
    assert "coarse-graining width w must be finite, got nan" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("workers", ["0", "-2"])
def test_workers_must_be_at_least_one(tmp_path, capsys, workers):
    err = _errors(capsys, ["dem", "--sweep-theta-deg", "2", "--workers", workers, "--output", str(tmp_path / "s")])
    assert f"--workers must be an integer >= 1, got {workers}" in err and not (tmp_path / "s").exists()


def test_an_unreachable_scheduler_is_a_quick_clear_error(tmp_path, capsys):
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    start = time.monotonic()
    err = _errors(capsys, ["dem", "--sweep-theta-deg", "2", "--n-flow", "60", "--box", "4", "4", "--no-progress",
                           "--scheduler", f"tcp://127.0.0.1:{port}", "--output", str(tmp_path / "s")])
    assert "cannot reach the Dask scheduler" in err
    assert time.monotonic() - start < 25  # was a 30 s timeout, then a traceback
    assert not (tmp_path / "s").exists()


def test_version_has_one_source(capsys):
    import dem_reference
    import rheology
    import solver

    installed = metadata.version("granular-chute")
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.strip() == f"chute {installed}"
    assert rheology.__version__ == solver.__version__ == dem_reference.__version__ == installed


def test_the_license_file_matches_the_metadata():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Permission is hereby granted" in text
    assert "MIT" in metadata.metadata("granular-chute")["License"]


def test_threads_help_says_what_the_default_is(capsys):
    with pytest.raises(SystemExit):
        main(["dem", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "1 below 1500 flowing particles" in help_text and "NUMBA_NUM_THREADS" in help_text


# ------------------------------------------------------------------------- a first DEM run


def test_preset_quick_fills_what_is_not_given():
    from dem_reference import cli
    from dem_reference.chute import never_steady_reason

    parser = argparse.ArgumentParser()
    cli.add_dem_arguments(parser)
    params = cli.params_from_args(parser.parse_args(["--preset", "quick"]))
    quick = cli.PRESETS["quick"]
    assert (params.theta_deg, params.n_flow, params.box) == (quick["theta_deg"], quick["n_flow"], quick["box"])
    assert params.steady_window == quick["steady_window"] and params.averaging_time == quick["averaging_time"]
    assert never_steady_reason(params, fall_time=10.0) is None
    args = parser.parse_args(["--preset", "quick", "--theta-deg", "25", "--max-time", "50"])
    params = cli.params_from_args(args)
    assert params.theta_deg == 25 and params.max_time == 50 and params.n_flow == quick["n_flow"]
    assert args.start == "flow-rule"
    plain = cli.params_from_args(parser.parse_args([]))
    assert (plain.theta_deg, plain.n_flow, plain.max_time) == (24.0, 2000, 2000.0)  # ChuteParams defaults


def test_flow_rule_start_cannot_be_combined_with_an_initial_file(tmp_path, capsys):
    data = tmp_path / "start.data"
    data.write_text("x")
    err = _errors(capsys, TINY + ["--start", "flow-rule", "--initial", str(data), "--output", str(tmp_path / "r")])
    assert "cannot be combined with --initial" in err


def test_settings_that_can_never_become_steady_are_warned_about(tmp_path, capsys):
    from dem_reference.chute import ChuteParams, run_chute

    code = main(["dem", "--n-flow", "20", "--box", "4", "4", "--max-time", "50", "--threads", "1", "--no-progress",
                 "--output", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 1
    assert err.startswith("chute dem: warning: max_time = 50 ends the run before the steady-state detector's first")
    assert "steady_window = 100" in err and "can never become steady" in err
    with pytest.warns(UserWarning, match="can never become steady"):
        run_chute(ChuteParams(n_flow=20, box=(4.0, 4.0), max_time=1.0, steady_window=4.0, n_threads=1),
                  progress=False)


def test_progress_bar_never_passes_its_end(tmp_path, capsys):
    assert main(TINY + ["--output", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    bars = [line for line in err.replace("\r", "\n").splitlines() if line.startswith("chute 24°")]
    assert bars and "t=4/4" in bars[-1]  # the averaging window's end, 4.1 + 0.1
    assert "<-" not in err and "clamping" not in err and "TqdmWarning" not in err


COMPILE = textwrap.dedent("""
    import numba
    from dem_reference.chute import announce_compilation

    @numba.njit(cache=True)
    def kernel(x):
        return 2 * x + 1

    with announce_compilation():
        kernel(1.0)
        kernel(2.0)
""")


def test_compiling_is_announced_once_and_loading_from_the_cache_is_not(tmp_path):
    script = tmp_path / "first_run.py"
    script.write_text(COMPILE)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    runs = [subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
            for _ in range(2)]
    assert runs[0].stderr.count("compiling the numba kernels") == 1, runs[0].stderr
    assert "compiling" not in runs[1].stderr and runs[1].returncode == 0


@pytest.mark.parametrize("command", ["compare", "calibrate"])
@pytest.mark.parametrize("option, value", [("--surface-velocity-weight", "-1"), ("--flow-rate-weight", "nan")])
def test_negative_or_nan_summary_weights_are_refused_before_any_work(tmp_path, capsys, command, option, value):
    profiles = [] if command == "compare" else [str(ROOT / "dem_reference" / "data" / "reference" / "reference_theta28.h5")]
    err = _errors(capsys, [command, *profiles, option, value, "--output", str(tmp_path / "out")])
    assert f"{option} must be a finite number >= 0, got {value}" in err and not (tmp_path / "out").exists()
