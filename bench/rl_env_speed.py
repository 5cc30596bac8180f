"""Steps per second of the ``Sylvan/ForestSurvey-v0`` environment (issue 20: >= 20 steps/s on 2 cores).

Random discrete actions (seeded), episodes reset as they end (the resets' cost is in the figure), each case
timed ``--repeats`` times after a warm-up that builds the worlds it can keep; the median is printed:

* ``render_1env``: one environment at its defaults: depth only from the renderer's z-buffer, world seeds
  from the full range 40000-40999, a new world (built, ~1 s) every ``episodes_per_world`` = 16 episodes;
* ``render_1env_new_world``: the same with a new world every episode (``episodes_per_world=1``);
* ``render_1env_cached``: the same on ``--cached-seeds`` seeds the environment keeps built (no builds: the
  stepping rate alone);
* ``render_async2``: the defaults on ``gymnasium.make_vec(..., num_envs=2, vectorization_mode="async")`` (two
  worker processes), steps summed over both;
* ``stereo_1env``: the defaults with ``depth_source="stereo"`` (the pair rendered at 320 x 240 and matched).

Moving worlds (walking animals, the default). torch is not used here; ``OMP_NUM_THREADS=1``.

    .venv/bin/python bench/rl_env_speed.py [--steps 200] [--repeats 3] [--cases render_1env,...]

Prints one line per case: ``case=NAME steps_per_s=F runs=[...] resets=N`` (``resets`` of the last run).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

from mission.simulated.rl import ENV_ID  # noqa: E402

FULL_SEEDS = (40000, 41000)
CASES = ("render_1env", "render_1env_new_world", "render_1env_cached", "render_async2", "stereo_1env")


def _settings(case: str, cached_seeds: int) -> dict:
    settings = {"world_seeds": FULL_SEEDS, "worlds_cached": 4}
    if case.endswith("_cached"):
        settings.update(world_seeds=(40000, 40000 + cached_seeds), worlds_cached=max(4, cached_seeds))
    if case.endswith("_new_world"):
        settings["episodes_per_world"] = 1
    if case.startswith("stereo"):
        settings["depth_source"] = "stereo"
    return settings


def run_single(settings: dict, steps: int, seed: int) -> tuple[float, int]:
    env = gymnasium.make(ENV_ID, **settings)
    rng = np.random.default_rng(seed)
    try:
        if settings["world_seeds"] != FULL_SEEDS:  # warm-up: build the worlds the environment keeps
            for k in range(settings["worlds_cached"]):
                env.reset(options={"world_seed": settings["world_seeds"][0] + k})
        env.reset(seed=seed)
        resets = 0
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
            if terminated or truncated:
                env.reset()
                resets += 1
        return steps / (time.perf_counter() - start), resets
    finally:
        env.close()


def run_async(settings: dict, steps: int, seed: int) -> tuple[float, int]:
    """``steps`` vector steps of 2 envs (autoreset: the vector env resets an ended episode on its next
    step, which then returns the reset's observation: counted as a step, as a trainer sees it)."""
    envs = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="async", **settings)
    rng = np.random.default_rng(seed)
    try:
        if settings["world_seeds"] != FULL_SEEDS:
            for k in range(settings["worlds_cached"]):
                seeds = settings["world_seeds"][0] + k
                envs.reset_async(options={"world_seed": seeds})
                envs.reset_wait(timeout=120)
        envs.reset_async(seed=seed)
        envs.reset_wait(timeout=120)
        resets = 0
        start = time.perf_counter()
        for _ in range(steps):
            envs.step_async(rng.integers(3, size=2))
            _, _, terminated, truncated, _ = envs.step_wait(timeout=120)
            resets += int(np.sum(terminated | truncated))
        return 2 * steps / (time.perf_counter() - start), resets
    finally:
        envs.close(terminate=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="steps per run (vector steps for async)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cached-seeds", type=int, default=4, help="world seeds of the *_cached cases")
    parser.add_argument("--cases", default=",".join(CASES))
    args = parser.parse_args()
    for case in args.cases.split(","):
        if case not in CASES:
            raise SystemExit(f"unknown case {case!r}; known: {', '.join(CASES)}")
        settings = _settings(case, args.cached_seeds)
        run = run_async if "async" in case else run_single
        rates, resets = [], 0
        for repeat in range(args.repeats):
            rate, resets = run(settings, args.steps, seed=repeat)
            rates.append(rate)
        runs = ", ".join(f"{r:.1f}" for r in rates)
        print(
            f"case={case} steps_per_s={statistics.median(rates):.1f} runs=[{runs}] resets={resets}",
            flush=True,
        )


if __name__ == "__main__":
    main()
