"""Package layout and the env spec's input checks."""

import subprocess
import sys
import zipfile

import numpy as np
import pytest

import spmt_rl
from spmt_rl.envs.cartpole import cartpole_spec
from spmt_rl.spec import GoalEnvSpec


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
    assert "spmt_rl/envs/assets/lynx_al5d.urdf" in names  # package data for the arm


def _spec_kwargs(**over):
    spec = cartpole_spec()
    kw = {f: getattr(spec, f) for f in spec.__dataclass_fields__}
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(angle_names=("phi",)), "angle_names"),
        (dict(state_names=("x", "x", "a", "theta")), "duplicates"),
        (dict(action_bound=[0.0]), "action_bound"),
        (dict(target_embedding=np.zeros((3, 1))), "target_embedding"),
        (dict(cost_weight=-np.eye(6)), "positive semi-definite"),
        (dict(cost_width=0.0), "cost_width"),
        (dict(start_cov=np.full((4, 4), np.nan)), "finite"),
        (dict(target_low=[2.0]), "target_low"),
    ],
)
def test_spec_rejects_bad_fields(over, match):
    with pytest.raises(ValueError, match=match):
        GoalEnvSpec(**_spec_kwargs(**over))


def test_spec_is_immutable_and_validates_targets():
    spec = cartpole_spec()
    with pytest.raises(ValueError):
        spec.cost_weight[0, 0] = 2.0  # read-only array
    with pytest.raises(ValueError, match="element"):
        spec.check_target([0.0, 1.0])
    np.testing.assert_array_equal(spec.check_target(0.5), [0.5])
    assert spec.index("cos(theta)") == 5
    with pytest.raises(ValueError, match="unknown dimension"):
        spec.index("psi")
