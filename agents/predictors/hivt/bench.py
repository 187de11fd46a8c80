"""``bevenv bench-train``: training throughput (samples/s) of this trainer beside the one it replaced.

The per-sample trainer of commit ``BASELINE_COMMIT`` (a padded dense model, one collate per
step) is checked out with ``git archive`` into a temporary folder and both run the same
``train_predictor`` call (same data, setup, batch size, steps, one thread) in fresh
processes, alternating, ``rounds`` times; samples/s is steps x batch over the time spent in
steps (the figure the training log reports), and the printed ratio is of the medians.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

BASELINE_COMMIT = "b07474dbbc8fb9c2bfcb00b5a732a6343a5cf116"  # the last per-sample trainer
REPO = Path(__file__).resolve().parents[3]

# runs in a fresh process, on the baseline's tree when given one (ahead of the editable
# install's finder, which would otherwise answer `import bevenv`); prints samples/s
_MEASURE = """
import json, sys, tempfile
a = json.loads(sys.argv[1])
if a["tree"]:
    sys.meta_path = [f for f in sys.meta_path if not type(f).__module__.startswith("__editable__")]
    sys.path.insert(0, a["tree"])
import bevenv
assert bevenv.__file__.startswith(a["tree"] or "")
from bevenv.agents.predictors.hivt.config import HivtConfig
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.agents.predictors.hivt.train import PredictorTrainOptions, train_predictor
samples = load_samples(a["data"], None, "gt-map", max_episodes=a["episodes"])
opts = PredictorTrainOptions(steps=a["steps"], batch_size=a["batch_size"], warmup=1, ckpt_every=10**9, log_every=10**9)
s = train_predictor(HivtConfig(setup="gt-map"), samples, tempfile.mkdtemp(), opts, progress=False)
print(json.dumps({"samples_per_second": s["steps"] * a["batch_size"] / (60 * s["train_minutes"])}))
"""


def baseline_tree(dst: Path, commit: str = BASELINE_COMMIT) -> Path:
    """The commit's package laid out as an importable ``bevenv`` (agents/ and eval/ inside it)."""
    blob = subprocess.run(["git", "-C", str(REPO), "archive", commit, "bevenv", "agents", "eval"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(dst, filter="data")
    for name in ("agents", "eval"):
        (dst / "bevenv" / name).symlink_to(dst / name)
    return dst


def _measure(args: dict, tree: Path | None) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", _MEASURE, json.dumps({**args, "tree": str(tree) if tree else ""})], env=env,
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["samples_per_second"]


def bench_train(data: str, steps: int = 60, batch_size: int = 16, rounds: int = 3, episodes: int | None = None,
                commit: str = BASELINE_COMMIT) -> dict:
    """{"baseline": [samples/s per round], "batched": [...], "speedup": ratio of the medians, ...}."""
    args = {"data": str(Path(data).resolve()), "steps": steps, "batch_size": batch_size, "episodes": episodes}
    with tempfile.TemporaryDirectory() as tmp:
        old = baseline_tree(Path(tmp), commit)
        runs = {"baseline": [], "batched": []}
        for _ in range(rounds):
            runs["baseline"].append(_measure(args, old))
            runs["batched"].append(_measure(args, None))
    med = {k: statistics.median(v) for k, v in runs.items()}
    return {**runs, "median": med, "speedup": med["batched"] / med["baseline"], "baseline_commit": commit,
            "steps": steps, "batch_size": batch_size, "data": data, "load_average": os.getloadavg()}
