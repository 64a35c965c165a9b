"""Package layout: what the wheel installs."""

import subprocess
import sys
import zipfile

import spmt_rl


def test_subpackages_install_under_spmt_rl(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
        + ["-w", str(tmp_path), "."],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"spmt_rl", f"spmt_rl-{spmt_rl.__version__}.dist-info"}
    assert "spmt_rl/envs/cartpole.py" in names and "spmt_rl/agents/__init__.py" in names
    assert "spmt_rl/experiments/cli.py" in names and "spmt_rl/experiments/presets.py" in names
    assert "spmt_rl/envs/assets/lynx_al5d.urdf" in names  # package data for the arm
    entry_points = zipfile.ZipFile(wheel).read(f"spmt_rl-{spmt_rl.__version__}.dist-info/entry_points.txt").decode()
    assert "spmt-rl = spmt_rl.experiments.cli:main" in entry_points
