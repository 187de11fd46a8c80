"""Your own predictor: a class, a registration, and an evaluation over simulated rollouts.

Run it with ``python examples/custom_predictor.py``; see docs/custom_predictor.md.
"""

import numpy as np

from bevenv.predictor import PredictionInputs, Predictor, register_predictor
from bevenv.types import FUTURE_STEPS, NUM_MODES, STEP_SECONDS, Forecast


@register_predictor("braking")
class BrakingPredictor(Predictor):
    """Each agent keeps its heading; mode m brakes at DECELERATIONS[m] m/s^2 until it stops."""

    name = "braking"
    requires = frozenset({"history"})  # all this predictor is handed; vector_map etc. stay None
    DECELERATIONS = np.linspace(0.0, 5.0, NUM_MODES)

    def predict(self, inputs: PredictionInputs) -> Forecast:
        h = inputs.history  # every observed agent, ego frame (x right, y forward), row 0 the ego
        rows = np.array([list(h.track_ids).index(i) for i in inputs.target_ids], dtype=int)
        xy, velocity = h.xy[rows, -1], h.velocity[rows, -1]  # "now" is the last history step
        speed = np.linalg.norm(velocity, axis=-1, keepdims=True)  # (N, 1)
        direction = velocity / np.maximum(speed, 1e-6)
        t = np.arange(1, FUTURE_STEPS + 1) * STEP_SECONDS
        v = np.maximum(speed[:, None, :] - self.DECELERATIONS[None, :, None] * t, 0.0)  # (N, K, T)
        distance = np.cumsum(v * STEP_SECONDS, axis=-1)
        trajectories = xy[:, None, None] + distance[..., None] * direction[:, None, None]
        probabilities = np.full((len(rows), NUM_MODES), 1.0 / NUM_MODES)
        return Forecast(inputs.target_ids, trajectories.astype(np.float32), probabilities.astype(np.float32))


if __name__ == "__main__":
    from bevenv.eval.runner import evaluate
    from bevenv.eval.summary import format_table

    # constant_velocity is a built-in baseline: both see the same rollouts (a paired comparison).
    result = evaluate(["Roundabout"], ["braking", "constant_velocity"], episodes=3, steps=100, out="runs/custom_predictor")
    print(format_table(result.summary))
