"""The package as a user installs it: a wheel, in a fresh virtual environment outside the
repository, runs the main job with the scenarios and policies it ships."""

from __future__ import annotations

import os
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_wheel_runs_the_main_job_outside_the_repository(tmp_path):
    wheels = tmp_path / "wheels"
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         str(ROOT), "-w", str(wheels)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = wheels.glob("marl_harvest-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "marl_harvest/data/scenarios/tree_2arm.toml" in names
    assert "marl_harvest/data/policies/tree_2arm_multi.pt" in names
    assert "marl_harvest/data/layouts/foxglove_layout.json" in names
    assert not [n for n in names if n.startswith(("tests/", "logs/"))]

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    # The dependencies come from this interpreter's site-packages (a path in a .pth file:
    # its own .pth files, such as an editable install's finder, are not processed), the
    # package itself from the wheel.
    (purelib,) = (env_dir / "lib").glob("python3*/site-packages")
    (purelib / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q",
         str(wheel)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run(
        [str(py), "-c", "import marl_harvest; print(marl_harvest.__file__)"],
        cwd=work, capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert str(purelib) in where.stdout, where.stdout + where.stderr
    run = subprocess.run(
        [str(env_dir / "bin" / "marl-harvest"), "run", "--backend", "analytic"],
        cwd=work, capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "tree_2arm_multi.pt" in run.stdout and "valid" in run.stdout
    assert "planning on the calibrated model" in run.stdout  # the wheel ships the twin
    assert list((work / "logs").glob("run_tree_2arm_calibrated_s0.mcap"))
