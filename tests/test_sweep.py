"""``spmt-rl sweep``: Hydra sweeps of the tiny preset through the local and the submitit launcher, a sweep
killed mid-way and started again, and ``spmt-rl report`` on the result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("hydra")
pytest.importorskip("hydra_plugins.hydra_joblib_launcher")

# fast evaluation: 2 rollouts per training target and per test target
FAST = ["experiment=cartpole-tiny", "rollouts=2", "generalisation_rollouts=2"]


def sweep(sweep_dir: Path, *overrides: str, check: bool = True, **popen) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "spmt_rl.experiments", "sweep", "-m", *FAST, f"hydra.sweep.dir={sweep_dir}",
           *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, check=check, timeout=600, **popen)


def runs(sweep_dir: Path) -> dict[str, Path]:
    return {p.parent.name: p.parent for p in sweep_dir.glob("*/job.json")}


def hparams_tags(run: Path) -> set[str]:
    """The summary tags of a run's one HParams entry (``run/hparams``)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    (events,) = (run / "hparams").glob("events.out.tfevents.*")
    return {v.tag for ev in EventFileLoader(str(events)).Load() for v in ev.summary.value}


def test_a_2x2_sweep_through_the_local_launcher(tmp_path):
    sweep(tmp_path, "seed=0,1", "experiment.agent.num_basis=5,10", "hydra.launcher.n_jobs=2")
    names = sorted(runs(tmp_path))
    assert names == [f"cartpole-tiny-experiment.agent.num_basis={k}-seed{s}" for k in (10, 5) for s in (0, 1)]
    for name, d in runs(tmp_path).items():
        job = json.loads((d / "job.json").read_text())
        assert job["status"] == "finished" and job["trials"] == 3
        res = json.loads((d / "results.json").read_text())
        assert res["seed"] == int(name[-1]) and res["config"]["num_basis"] == int(name.split("=")[1].split("-")[0])
        # one torch thread and one process per job, as the sweep's config sets them
        assert res["config"]["threads"] == 1 and res["config"]["search_workers"] == 1
        assert (d / ".hydra" / "config.yaml").exists()
        assert hparams_tags(d) >= {"_hparams_/experiment", "_hparams_/session_start_info", "hparams/mean_cost_covered"}
    # report pools by configuration: two experiments of two seeds each
    rep = subprocess.run([sys.executable, "-m", "spmt_rl.experiments", "report", str(tmp_path)], capture_output=True,
                         text=True, check=True, timeout=300)  # fmt: skip
    pooled = [ln for ln in rep.stdout.splitlines() if ln.startswith("cartpole-tiny ")]
    assert len(pooled) == 2 and all(" 0,1 " in ln for ln in pooled), rep.stdout
    assert {"num_basis=5" in ln for ln in pooled} == {True, False}
    assert all(ln.rstrip().split()[-2].endswith("/2") and ln.rstrip().split()[-1].endswith("/2") for ln in pooled)
    # started again: nothing is redone
    again = sweep(tmp_path, "seed=0,1", "experiment.agent.num_basis=5,10", "hydra.launcher.n_jobs=2")
    assert again.stdout.count("finished earlier") + again.stderr.count("finished earlier") >= 4, again.stderr[-2000:]


@pytest.mark.slow  # the Slurm launcher's local executor: the same job path as the local launcher above
def test_a_sweep_through_submitits_local_executor(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    sweep(tmp_path, "seed=3", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10")
    (name,) = runs(tmp_path)
    assert name == "cartpole-tiny-seed3"
    res = json.loads((tmp_path / name / "results.json").read_text())
    assert res["seed"] == 3 and res["trials"] == 3


def test_a_killed_sweep_started_again_skips_the_finished_job_and_resumes_the_killed_one(tmp_path):
    args = [sys.executable, "-m", "spmt_rl.experiments", "sweep", "-m", *FAST, f"hydra.sweep.dir={tmp_path}",
            "seed=0,1", "experiment.trials=6", "hydra.launcher.n_jobs=1"]  # one job after the other
    first, second = (tmp_path / f"cartpole-tiny-experiment.trials=6-seed{s}" for s in (0, 1))
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 500
        while not ((first / "job.json").exists() and (second / "checkpoint.pt").exists()):
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not (second / "job.json").exists(), "the second job finished before the kill; make it longer"
    finished = (first / "job.json").read_text(), (first / "checkpoint.pt").stat().st_mtime_ns
    sweep(tmp_path, "seed=0,1", "experiment.trials=6", "hydra.launcher.n_jobs=1")
    assert ((first / "job.json").read_text(), (first / "checkpoint.pt").stat().st_mtime_ns) == finished
    log = (second / "sweep.log").read_text()
    assert "resuming" in log
    job = json.loads((second / "job.json").read_text())
    assert job["status"] == "finished" and job["trials"] == 6


@pytest.mark.slow
def test_a_failing_job_is_logged_at_once_in_its_own_log_and_the_others_run(tmp_path):
    """Hydra keeps a job's exception until the sweep ends; the job's log must say it when it happens."""
    out = sweep(tmp_path, "seed=0", "experiment.agent.num_basis=0,5", "hydra.launcher.n_jobs=1", check=False)
    assert out.returncode != 0  # the sweep still fails at its end
    bad, good = (tmp_path / f"cartpole-tiny-experiment.agent.num_basis={k}-seed0" for k in (0, 5))
    log = (bad / "sweep.log").read_text()
    assert f"job {bad.name} failed" in log and "Traceback" in log
    assert "num_basis must be a positive integer, got 0" in log
    assert not (bad / "job.json").exists()
    assert json.loads((good / "job.json").read_text())["status"] == "finished"
