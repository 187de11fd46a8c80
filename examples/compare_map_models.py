"""The same paper-table rows on two map models, paired: does a retrained map model change the forecasts?

Reads the finished runs of ``bevenv paper-table`` (trains nothing) and prints, for every row
both map models have, A minus B in % with the table's paired bootstrap 95 % interval over
test episodes and training seeds (``prediction_report.compare``; "no difference" where it
holds 0), for minADE_6 / minFDE_6 / MR_6 and both protocols. See docs/prediction.md.

    python examples/compare_map_models.py streammapnet-clip4 streammapnet --out /work/runs/paper_table \\
        --train /work/data/pred_train --val /work/data/pred_val --test /work/data/pred_test
"""

import argparse

from bevenv.eval import prediction_table
from bevenv.eval.prediction_report import Side, compare, format_difference
from bevenv.eval.prediction_table import ALL_SCENARIOS, METRICS

ROWS = ("baseline", "unc", "bev", "bev-agent")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="map model A (a features/<name> folder in every split)")
    parser.add_argument("b", help="map model B")
    parser.add_argument("--seeds", type=int, default=3, help="the table's seeds per row (the finished ones are used)")
    table = argparse.ArgumentParser(add_help=False)
    prediction_table.add_paper_table_arguments(table)
    known, rest = parser.parse_known_args()
    args = table.parse_args(rest + ["--configs", f"{known.a},{known.b}", "--rows", ",".join(ROWS),
                                    "--seeds", str(known.seeds), "--curve-config", "off", "--report"])
    results = prediction_table.build(prediction_table.plan_from_args(args), progress=False, train=False)
    print(f"| row | protocol | seeds | {' | '.join(f'{m}: {known.a} vs {known.b}' for m in METRICS)} |")
    print("|---|---|---|" + "---|" * len(METRICS))
    for row in ROWS:
        a, b = results.get((1.0, known.a, row)), results.get((1.0, known.b, row))
        if not a or not b:
            continue
        seeds = min(len(a), len(b))
        for protocol in ("all", "ego"):
            cells = [format_difference(compare(Side(known.a, a[:seeds]), Side(known.b, b[:seeds]), protocol, ALL_SCENARIOS, m))
                     for m in METRICS]
            print(f"| {row} | {protocol} | {seeds} | {' | '.join(cells)} |")


if __name__ == "__main__":
    main()
