"""bevenv's whole step, byte for byte: every observation array, the world state and the
reward of short episodes in the benchmark's configuration (ego driven by actions, default
cameras and image size), against digests written by the code before the step's speed-ups
(commit bf72fb7, highway-env 1.10). A speed-up that changes any traffic, image, map or
cue breaks it."""

import hashlib
import warnings

import numpy as np
import pytest

from bevenv.env import BevEnv


def _leaves(tree, prefix=""):
    for key in sorted(tree):
        value = tree[key]
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}/")
        else:
            yield f"{prefix}{key}", np.asarray(value)


def step_digest(scenario: str, seed: int, steps: int, **options) -> str:
    """sha256 over every step's observation and world-state arrays (names, dtypes, shapes,
    bytes) and its reward and end flags; actions drawn from the seed (lane changes too)."""
    env = BevEnv(scenario, **options)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=seed)
        for _ in range(steps):
            for name, value in [*_leaves(obs), *_leaves(info["world_state"], "world_state/")]:
                h.update(f"{name}{value.dtype}{value.shape}".encode())
                h.update(np.ascontiguousarray(value).tobytes())
            obs, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            h.update(np.array([reward, terminated, truncated], np.float64).tobytes())
            if terminated or truncated:
                break
    env.close()
    return h.hexdigest()[:16]


BEFORE_SPEEDUPS = {
    ("Highway", ()): "e6d31de44370cbe2",
    ("Intersection", ()): "9994827952db2227",
    ("Town", (("vehicle_mix", "mixed"),)): "171e0634549a2f42",
}


@pytest.mark.parametrize("scenario, options", list(BEFORE_SPEEDUPS))
def test_the_step_is_unchanged_by_its_speedups(scenario, options):
    assert step_digest(scenario, 1, 30, **dict(options)) == BEFORE_SPEEDUPS[scenario, options]
