"""DenseTNT's training step with the goal scorer's fused attention vs the unfused one, side by side.

The goal scorer attends from every goal candidate (about 1,400 per target) to the view's
nodes. ``candidate_attention`` runs it through PyTorch's fused scaled-dot-product attention;
the unfused path is HiVT's ``MaskedAttention.forward`` on the same weights. One model, one
process, the two paths alternating batch by batch on the same batches (forward and backward,
batch 16, gt-map setup, one thread); medians of seconds per step and their ratio.

    OMP_NUM_THREADS=1 python examples/densetnt_attention_speed.py data/pred_val
"""

import argparse
import statistics
import time

import torch

from bevenv.agents.predictors.densetnt import decoder
from bevenv.agents.predictors.densetnt.config import DenseTntConfig
from bevenv.agents.predictors.densetnt.data import training_scene, training_targets
from bevenv.agents.predictors.densetnt.model import DenseTntModel
from bevenv.agents.predictors.densetnt.train import batch_loss
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.agents.predictors.hivt.embedding import MaskedAttention
from bevenv.agents.predictors.hivt.scene import StackedScenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", help="a `bevenv generate --stride 1` dataset")
    parser.add_argument("--steps", type=int, default=12, help="timed batches per path (after 2 of warm-up)")
    parser.add_argument("--max-samples", type=int, default=800)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = DenseTntConfig(setup="gt-map")
    pool = [s for s in load_samples(args.data, setup="gt-map") if training_targets(s).any()][: args.max_samples]
    stacked = StackedScenes.of([training_scene(s, cfg) for s in pool])
    model = DenseTntModel(cfg)
    paths = {"fused": decoder.candidate_attention, "unfused": MaskedAttention.forward}
    gen = torch.Generator().manual_seed(0)
    times: dict[str, list[float]] = {name: [] for name in paths}
    for i in range(args.steps + 2):
        idx = torch.randint(0, len(stacked), (16,), generator=gen).tolist()
        for name in (list(paths) if i % 2 else list(paths)[::-1]):
            decoder.candidate_attention = paths[name]
            t0 = time.perf_counter()
            model.zero_grad()
            sum(batch_loss(model, stacked.batch(idx)).values()).backward()
            if i >= 2:
                times[name].append(time.perf_counter() - t0)
    decoder.candidate_attention = paths["fused"]
    med = {name: statistics.median(t) for name, t in times.items()}
    print(f"s per step (median of {args.steps}, batch 16): fused {med['fused']:.3f}, unfused {med['unfused']:.3f}; "
          f"fused is {med['unfused'] / med['fused']:.2f}x faster")


if __name__ == "__main__":
    main()
