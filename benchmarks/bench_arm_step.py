"""Time one control step of SPMTLynxArm-v0: physics, rendering, depth noise and tracking.

Run: ``.venv/bin/python benchmarks/bench_arm_step.py [--steps N]``. Prints medians over the steps of
random episodes, for the TinyRenderer and, if its plugin loads, the EGL renderer. No asserts.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

import spmt_rl  # noqa: F401
from spmt_rl.envs.lynx_arm import SPMTLynxArmEnv


class _Timer:
    """Wraps callables and accumulates their run time per step while ``recording``."""

    def __init__(self):
        self.recording = False
        self.current: dict[str, float] = defaultdict(float)

    def wrap(self, name: str, fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            if self.recording:
                self.current[name] += time.perf_counter() - t0
            return out

        return wrapper


def bench(renderer: str, steps: int) -> dict[str, float] | None:
    try:
        env = SPMTLynxArmEnv(renderer=renderer)
    except RuntimeError as e:
        print(f"{renderer:>5}: not available ({e})")
        return None
    timer = _Timer()
    # time the pieces inside the real step by wrapping what step() calls
    env.servos.simulate = timer.wrap("physics", env.servos.simulate)
    env.vision.camera.capture = timer.wrap("render", env.vision.camera.capture)
    env.vision.depth_noise = timer.wrap("depth noise", env.vision.depth_noise)
    env.vision.tracker.locate = timer.wrap("tracking", env.vision.tracker.locate)
    rng = np.random.default_rng(0)
    times: dict[str, list] = defaultdict(list)
    try:
        t0 = time.perf_counter()
        env.reset(seed=0)
        reset_time = time.perf_counter() - t0
        for i in range(steps):
            if i % 9 == 8:  # new episode before the release at 5 s (it adds 1 s of settling physics)
                env.reset()
            # moderate random commands, so that the block stays in view
            action = np.clip(rng.normal(-0.2, 0.3, 4), -1, 1)
            timer.current.clear()
            timer.recording = True
            t0 = time.perf_counter()
            env.step(action)
            times["step (total)"].append(time.perf_counter() - t0)
            timer.recording = False
            for key, value in timer.current.items():
                times[key].append(value)
    finally:
        env.close()
    out = {k: float(np.median(v)) for k, v in times.items()}
    out["reset"] = reset_time
    print(f"{renderer:>5} ({env.renderer}), {steps} steps, median seconds per step:")
    for key in ("step (total)", "physics", "render", "depth noise", "tracking"):
        print(f"    {key:<14} {1000 * out[key]:8.1f} ms")
    print(f"    {'reset':<14} {1000 * out['reset']:8.1f} ms (first reset, includes building the scene)")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=27)
    args = parser.parse_args()
    print("SPMTLynxArm-v0 step timing: 640x480 Kinect frame, 120 physics substeps (0.5 s at 240 Hz)")
    for renderer in ("tiny", "egl"):
        bench(renderer, args.steps)


if __name__ == "__main__":
    main()
