"""The SITL benchmarks' own command line, without a SITL build (they skip the flights)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mavlink_bridge import messages as mm

ROOT = Path(__file__).resolve().parents[1]
BENCH_PX4 = ROOT / "benchmarks" / "bench_sitl_px4.py"


def _run(*args):
    env = dict(os.environ, PX4_SITL_BUILD="")
    return subprocess.run([sys.executable, str(BENCH_PX4), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


def test_without_a_build_the_px4_benchmark_says_so_in_one_line_and_exits_0():
    proc = _run("--px4-param", "EKF2_MAG_TYPE=1i", "--px4-param", "MPC_XY_VEL_P_ACC=4")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines() == [
        "bench_sitl_px4: skipped: set PX4_SITL_BUILD to a PX4 SITL build directory "
        "(PX4-Autopilot/build/px4_sitl_default)"]


@pytest.mark.parametrize("item", ["EKF2_MAG_TYPE=one", "=3", "EKF2_MAG_TYPE=1.5i", "MPC"])
def test_a_bad_px4_param_is_one_line_and_exit_2(item):
    proc = _run("--px4-param", item)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and item in lines[0] and "EKF2_MAG_TYPE=1i" in lines[0], proc.stderr


@pytest.mark.parametrize("value", ["-1", "11"])
def test_a_dropout_that_does_not_fit_the_hold_is_one_line_and_exit_2(value):
    proc = _run("--dropout-s", value)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--dropout-s {value}: want 0 to 10 s" in lines[0], proc.stderr


@pytest.mark.parametrize("value", [0, 1, -7, 2 ** 31 - 1, -2 ** 31])
def test_int32_bytewise_round_trips(value):
    assert mm.int32_from_bytewise(mm.int32_bytewise(value)) == value
