"""DenseTNT's first measurement: gt-map predictors scored as ``bevenv paper-table`` scores its rows.

Every predictor runs on the same held-out frames and agents (full 2 s history, full 3 s
future, inside the perception range), each given the GT map; minADE_6 / minFDE_6 / MR_6
per scenario (the paper-table's ``score_samples``), with constant velocity and lane
following as the training-free rows. See docs/densetnt.md.

    python examples/densetnt_gt_map.py --predictors densetnt:runs/densetnt/gt-map.pt,hivt:runs/hivt/gt-map.pt
"""

import argparse
import json
from pathlib import Path

from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.eval.prediction_table import METRICS, means, score_samples
from bevenv.eval.provenance import component_fingerprint
from bevenv.predictor import make_predictor

REFERENCES = ("constant_velocity", "lane_following")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test", default="data/pred_test")
    parser.add_argument("--predictors", required=True, help="comma-separated predictor specs (densetnt:PATH, hivt:PATH)")
    parser.add_argument("--out", default="runs/densetnt/gt_map_scores.json")
    args = parser.parse_args()
    samples = load_samples(args.test, None, "gt-map")  # each sample's map is its GT map
    record = {}
    for spec in [*REFERENCES, *args.predictors.split(",")]:
        predictor = make_predictor(spec)
        record[spec] = {"fingerprint": component_fingerprint(spec, predictor),
                        "scores": means(score_samples(predictor, samples, desc=spec))}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1))
    scenarios = sorted(record["lane_following"]["scores"])
    print(f"| predictor | scenario | agents | {' | '.join(METRICS)} |\n|---|---|---|" + "---|" * len(METRICS))
    for spec, rec in record.items():
        for s in scenarios:
            row = rec["scores"][s]["all"]
            print(f"| {spec} | {s} | {row['n']} | " + " | ".join(f"{row[m]:.3f}" for m in METRICS) + " |")
    for spec in args.predictors.split(","):
        for s in scenarios:
            ours, lane = (record[k]["scores"][s]["all"]["minFDE_6"] for k in (spec, "lane_following"))
            print(f"- {spec} vs lane following (GT map), {s} minFDE_6: {ours:.3f} vs {lane:.3f} — {'met' if ours < lane else 'MISSED'}")
    print(f"scores: {args.out}")


if __name__ == "__main__":
    main()
