"""The ``device`` argument: every tensor of the agent on the configured device, checkpoints that load
anywhere, and a clear error where a resume could not be exact."""

import numpy as np
import pytest
import torch

import spmt_rl  # noqa: F401  (registers the environments)

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def test_explicit_cpu_equals_the_default(small_agent):
    a = small_agent().learn(2)
    b = small_agent(device="cpu").learn(2)
    for r1, r2 in zip(a.rollouts, b.rollouts, strict=True):
        for k in r1:
            np.testing.assert_array_equal(r1[k], r2[k])
    assert b.device == torch.device("cpu") and b.model.device == torch.device("cpu")


def test_checkpoint_records_the_device_and_refuses_a_mismatched_resume(small_agent, tmp_path):
    from spmt_rl.agents import SPMTPILCO
    from spmt_rl.agents.checkpoint import read_state, write_state

    agent = small_agent().learn(2)
    agent.save(tmp_path / "a.pt")
    state = read_state(tmp_path / "a.pt")
    assert state["device"] == "cpu"
    state["device"] = "cuda"
    write_state(state, tmp_path / "b.pt")
    with pytest.raises(ValueError, match="same kind of device"):
        SPMTPILCO.load(tmp_path / "b.pt", agent.env)


@CUDA
def test_an_agent_learns_on_cuda_and_predicts_what_the_cpu_predicts(small_agent, tmp_path):
    from spmt_rl.agents import SPMTPILCO

    gpu = small_agent(tmp_path, device="cuda").learn(2)
    f = gpu.model.factors()
    assert f.support.is_cuda and f.beta.is_cuda and gpu.target_cov.is_cuda
    assert all(p.is_cuda for p in gpu.policy.parameters())
    loaded = SPMTPILCO.load(tmp_path / "checkpoint.pt", gpu.env, device="cuda", progress=False)
    cpu = SPMTPILCO.from_config(gpu.env, gpu.config, device="cpu", progress=False)
    cpu.rollouts = gpu.rollouts
    cpu.model.load_state_dict({k: v if not torch.is_tensor(v) else v.cpu()
                               for k, v in gpu.model.state_dict().items()})  # fmt: skip
    cpu.policy.load_state_dict({k: v.cpu() for k, v in gpu.policy.state_dict().items()})
    a, b, c = (x.predict_trajectory([0.3, -1.0]) for x in (gpu, loaded, cpu))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_allclose(a[k], c[k], rtol=1e-8, atol=1e-10)
    obs, _ = gpu.env.reset(seed=1, options={"target": 0.2})
    np.testing.assert_allclose(gpu.predict(obs)[0], cpu.predict(obs)[0], rtol=1e-6)
