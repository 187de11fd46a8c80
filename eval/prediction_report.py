"""The prediction table's markdown: rows, paired comparisons with intervals, targets, learning curve.

Every number comes from the per-episode records of :mod:`bevenv.eval.prediction_table`. A
row's value is the agent-weighted mean over the test episodes, averaged over its seeds
(± the std over seeds). Every comparison "A vs B" is the paired bootstrap of
:func:`bevenv.eval.stats.paired_bootstrap` (episodes resampled within each scenario, seeds
by index, the same draws for A and B); a difference whose 95 % interval holds 0 is printed
"no difference" and never bold.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Sequence

import numpy as np

from .prediction_table import ALL_SCENARIOS, METRICS, ROWS, TABLE_ROWS, TablePlan, not_run
from .stats import BootstrapDifference, bootstrap_mean, paired_bootstrap

REFERENCE_LABELS = {"constant_velocity": "constant velocity", "lane_following": "lane following (GT map)"}
PAPER_BEV_VS_BASELINE = {"maptr": -16.8, "streammapnet": -10.0}  # % minFDE_6, HiVT on nuScenes (the paper's anchor)
# % minFDE_6, DenseTNT on nuScenes (the paper's anchors): strategy 2 with MapTR, strategy 3 with StreamMapNet
PAPER_DENSETNT_VS_BASELINE = {("maptr", "densetnt-bev-vertices"): -29.0, ("streammapnet", "densetnt-bev-agents"): -20.0}
DENSETNT_PAIRS = (("densetnt-bev-vertices", "densetnt-baseline"), ("densetnt-bev-agents", "densetnt-baseline"),
                  ("densetnt-unc", "densetnt-baseline"))
GT_ROWS = {"hivt": "gt-map", "densetnt": "densetnt-gt-map"}  # each predictor's rows are compared with its own gt-map
TEMPORAL_MAP_MODELS = ("maptr", "streammapnet")
HEADLINE = "minFDE_6"
METHOD_LINK = "prediction.md#the-paper-table-how-it-is-built"


@dataclass(frozen=True)
class Side:
    """One side of a comparison: a row's records over seeds (a reference has one)."""

    label: str
    records: list[dict]


def _entries(record: dict, protocol: str, scenario: str) -> list[dict]:
    return [e for e in record["episodes"][protocol] if scenario == ALL_SCENARIOS or e["scenario"] == scenario]


def episode_matrix(records: list[dict], protocol: str, scenario: str, metric: str):
    """Per seed, the metric summed per episode: (sums (S, E), counts (E,), scenarios (E,)).
    Every seed must have scored the same episodes and agents."""
    first = _entries(records[0], protocol, scenario)
    names, counts = [e["episode"] for e in first], np.array([e["n"] for e in first], np.float64)
    sums = []
    for record in records:
        entries = _entries(record, protocol, scenario)
        if [e["episode"] for e in entries] != names or [e["n"] for e in entries] != counts.tolist():
            raise ValueError(f"records of {record.get('row')} seed {record.get('seed')} scored other episodes or agents "
                             "than their first seed's: were they scored on another test split?")
        sums.append([e[metric] for e in entries])
    return np.array(sums, np.float64), counts, np.array([e["scenario"] for e in first])


def seed_means(records: list[dict], protocol: str, scenario: str, metric: str) -> np.ndarray:
    sums, counts, _ = episode_matrix(records, protocol, scenario, metric)
    return sums.sum(1) / counts.sum() if counts.sum() else np.full(len(records), np.nan)


def compare(a: Side, b: Side, protocol: str, scenario: str, metric: str) -> BootstrapDifference:
    a_sums, counts, strata = episode_matrix(a.records, protocol, scenario, metric)
    b_sums, b_counts, _ = episode_matrix(b.records, protocol, scenario, metric)
    if not np.array_equal(counts, b_counts):
        raise ValueError(f"{a.label} and {b.label} were scored on different agents: no paired comparison")
    # seeds pair by index, over the seeds both sides have; a one-seed side (a reference) pairs with every seed
    several = [len(x) for x in (a_sums, b_sums) if len(x) > 1]
    a_sums, b_sums = (x[:min(several)] if several else x for x in (a_sums, b_sums))
    return paired_bootstrap(a_sums, b_sums, counts, strata)


def format_difference(d: BootstrapDifference) -> str:
    p = d.percent
    text = f"{p.value:+.1f}% [{p.low:+.1f}, {p.high:+.1f}]"
    return f"no difference ({text})" if d.holds_zero else f"**{text}**"


def _mean_std(values: np.ndarray) -> str:
    if len(values) == 1 or np.isnan(values).all():
        return f"{float(values[0]):.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def _epochs(records: list[dict]) -> str:
    """Per seed, epochs run / the best epoch (by validation), an asterisk where it stopped early."""
    def one(train: dict) -> str:
        if "epochs" not in train:
            return f"{train.get('steps', '?')} steps"
        best = "—" if train.get("best_epoch") is None else f"{train['best_epoch']:.1f}"
        return f"{train['epochs']:.1f}/{best}{'*' if train.get('stopped_early') else ''}"
    return ", ".join(one(r.get("train", {})) for r in records)


def table_sides(results: dict, references: dict, fraction: float = 1.0) -> list[tuple[str, str, Side]]:
    """(map model, row, side) of the table's rows: the references, then every trained row."""
    out = [("—", REFERENCE_LABELS[name], Side(REFERENCE_LABELS[name], [references[name]])) for name in REFERENCE_LABELS]
    for (f, config, row), records in results.items():
        if f == fraction:
            out.append((config or "—", row, Side(f"{config} {row}" if config else row, records)))
    return out


def format_rows(results: dict, references: dict, protocol: str) -> str:
    lines = [f"| map model | row | seeds | epochs run/best per seed | {' | '.join(METRICS)} |",
             "|---|---|---|---|" + "---|" * len(METRICS)]
    for config, row, side in table_sides(results, references):
        trained = row in TABLE_ROWS
        cells = [_mean_std(seed_means(side.records, protocol, ALL_SCENARIOS, m)) for m in METRICS]
        lines.append(f"| {config} | {row} | {len(side.records) if trained else '—'} | {_epochs(side.records) if trained else '—'} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparisons(results: dict, references: dict) -> list[tuple[Side, Side]]:
    """Every "A vs B" the table states: each map-model row vs that model's ``baseline``,
    ``bev`` vs ``unc``, ``bev-agent`` vs ``bev``, DenseTNT's strategies 2 and 3 (and ``unc``) vs its
    ``baseline``, and every row vs its predictor's ``gt-map`` (the references vs each ``gt-map``)."""
    sides = {(config, row): side for config, row, side in table_sides(results, references)}
    pairs = []
    configs = sorted({c for c, _ in sides if c != "—"}, key=[c for c, _ in sides].index)
    for config in configs:
        for a, b in (("unc", "baseline"), ("bev", "baseline"), ("bev-agent", "baseline"), ("bev", "unc"), ("bev-agent", "bev"),
                     *DENSETNT_PAIRS):
            if (config, a) in sides and (config, b) in sides:
                pairs.append((sides[(config, a)], sides[(config, b)]))
    for predictor, gt_row in GT_ROWS.items():
        gt = sides.get(("—", gt_row))
        if gt is not None:
            pairs += [(side, gt) for (config, row), side in sides.items()
                      if row != gt_row and (row not in TABLE_ROWS or TABLE_ROWS[row].predictor == predictor)]
    return pairs


def format_comparisons(results: dict, references: dict, protocol: str, scenario: str = ALL_SCENARIOS) -> str:
    lines = [f"| A | vs B | {' | '.join(METRICS)} |", "|---|---|" + "---|" * len(METRICS)]
    for a, b in comparisons(results, references):
        cells = [format_difference(compare(a, b, protocol, scenario, m)) for m in METRICS]
        lines.append(f"| {a.label} | {b.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def scenarios_of(references: dict) -> list[str]:
    return sorted({e["scenario"] for e in references["constant_velocity"]["episodes"]["all"]})


def format_per_scenario(results: dict, references: dict, scenarios: Sequence[str], protocol: str = "all") -> str:
    lines = [f"| map model | row | {' | '.join(scenarios)} |", "|---|---|" + "---|" * len(scenarios)]
    for config, row, side in table_sides(results, references):
        vals = [float(np.mean(seed_means(side.records, protocol, s, HEADLINE))) for s in scenarios]
        lines.append(f"| {config} | {row} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    return "\n".join(lines)


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _vs_lane_following(sides: dict, gt_row: str, scenarios: Sequence[str], target: str, met) -> list[str]:
    """``gt_row`` against lane following, a line per scenario; ``met(difference)`` says whether ``target`` is."""
    gt, lane = sides.get(("—", gt_row)), sides[("—", REFERENCE_LABELS["lane_following"])]
    if gt is None:
        return []
    return [f"- {gt_row} vs lane following, {s} minFDE_6: {format_difference(d)} ({target}) — {_verdict(met(d))}"
            for s in scenarios for d in [compare(gt, lane, "all", s, HEADLINE)]]


def validation_minfde(records: list[dict]) -> float | None:
    """Mean over seeds of each run's best validation minFDE_6 (what picks a row, never the test
    split); None unless every seed has one."""
    vals = [r.get("train", {}).get("best_val_minFDE6") for r in records]
    return None if not vals or any(v is None for v in vals) else float(np.mean(vals))


def target_checks(results: dict, references: dict, scenarios: Sequence[str]) -> list[str]:
    """The issue's targets, each line saying met or missed with the numbers and intervals."""
    sides = {(config, row): side for config, row, side in table_sides(results, references)}
    lines = _vs_lane_following(sides, "gt-map", scenarios, "target <= -25%", lambda d: d.percent.value <= -25)
    gt = sides.get(("—", "gt-map"))
    if gt is not None:
        camera = [side for (config, row), side in sides.items() if row in ROWS and ROWS[row].needs_map_model]  # HiVT's
        chosen = [(val, side) for side in camera if (val := validation_minfde(side.records)) is not None]
        if chosen:
            val, best = min(chosen, key=lambda t: t[0])
            d = compare(best, gt, "all", ALL_SCENARIOS, HEADLINE)
            lines.append(f"- best camera-only row by validation ({best.label}, val minFDE_6 {val:.3f}) vs gt-map, "
                         f"minFDE_6: {format_difference(d)} (target <= +10%) — {_verdict(d.percent.value <= 10)}")
        elif camera:
            lines.append("- best camera-only row: not chosen (no run has validation scores; it is chosen on "
                         "validation, never on test)")
        if ("—", "none") in sides:
            d = compare(sides[("—", "none")], gt, "all", ALL_SCENARIOS, HEADLINE)
            lines.append(f"- none vs gt-map, minFDE_6: {format_difference(d)} (target: worse, interval above 0) — "
                         f"{_verdict(d.absolute.low > 0)}")
    for config in TEMPORAL_MAP_MODELS:
        if (config, "bev") in sides and (config, "baseline") in sides:
            d = compare(sides[(config, "bev")], sides[(config, "baseline")], "all", ALL_SCENARIOS, HEADLINE)
            lines.append(f"- {config} bev vs baseline, minFDE_6: {format_difference(d)} "
                         f"(the paper's anchor: {PAPER_BEV_VS_BASELINE[config]:+.1f}%)")
    return lines + densetnt_target_checks(sides, scenarios)


def densetnt_target_checks(sides: dict, scenarios: Sequence[str]) -> list[str]:
    """DenseTNT's targets: its gt-map beats lane following on every scenario; strategies 2 and 3 vs baseline."""
    lines = _vs_lane_following(sides, "densetnt-gt-map", scenarios, "target: better, interval below 0",
                               lambda d: d.absolute.high < 0)
    configs = sorted({c for c, _ in sides if c != "—"})
    for config in configs:
        for strategy, label in (("densetnt-bev-vertices", "strategy 2"), ("densetnt-bev-agents", "strategy 3")):
            if (config, strategy) in sides and (config, "densetnt-baseline") in sides:
                d = compare(sides[(config, strategy)], sides[(config, "densetnt-baseline")], "all", ALL_SCENARIOS, HEADLINE)
                anchor = PAPER_DENSETNT_VS_BASELINE.get((config, strategy))
                lines.append(f"- {config} {strategy} ({label}) vs densetnt-baseline, minFDE_6: {format_difference(d)}"
                             + (f" (the paper's anchor: {anchor:+.1f}%)" if anchor is not None else ""))
    return lines


# ---------------------------------------------------------------------- the learning curve
def curve_points(results: dict, plan: TablePlan) -> dict[str, list[tuple[float, int, "object"]]]:
    """{row: [(fraction, training samples, interval of test minFDE_6)]} for the curve's rows."""
    out: dict[str, list] = {}
    for (fraction, config, row), records in sorted(results.items(), key=lambda kv: kv[0][0]):
        if row not in plan.curve_rows or (ROWS[row].needs_map_model and config != plan.curve_config):
            continue
        sums, counts, strata = episode_matrix(records, "all", ALL_SCENARIOS, HEADLINE)
        samples = int(np.mean([r["train"].get("num_samples", 0) for r in records]))
        out.setdefault(row, []).append((fraction, samples, bootstrap_mean(sums, counts, strata)))
    return out


def format_curve(points: dict) -> str:
    fractions = sorted({f for pts in points.values() for f, _, _ in pts})
    share = lambda f: "all" if f == 1 else str(Fraction(f).limit_denominator(1000))
    lines = [f"| row | {' | '.join(share(f) for f in fractions)} |", "|---|" + "---|" * len(fractions)]
    for row, pts in points.items():
        by_f = {f: (n, m) for f, n, m in pts}
        cells = [f"{by_f[f][1].value:.3f} [{by_f[f][1].low:.3f}, {by_f[f][1].high:.3f}] ({by_f[f][0]} samples)"
                 if f in by_f else "—" for f in fractions]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _predictors_text(plan: TablePlan) -> str:
    """The predictors of the plan's rows, as the page's opening names them."""
    hivt = "HiVT-style predictor (embedding 64)"
    if not any(TABLE_ROWS[r].predictor == "densetnt" for r in plan.rows):
        return hivt
    return (f"{hivt} and DenseTNT-style predictor (hidden 64; rows `densetnt-*`, see"
            " [densetnt.md](densetnt.md)) each")


def _options_text(plan: TablePlan) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(plan.options.items())) or "the trainer's defaults"


def write_markdown(results: dict, references: dict, plan: TablePlan, path: str | Path, command: str,
                   figure: str | None = None, convergence: str = "") -> Path:
    """The whole page; ``convergence`` is the sentence stating the training rule."""
    scenarios = scenarios_of(references)
    where = f"`{plan.out}/`"
    text = [
        "# The paper's prediction table, in simulation",
        "",
        f"Built by `make table` (resumable; the runs, their checkpoints and per-episode scores are in {where}), i.e.:",
        "",
        "```bash",
        command,
        "```",
        "",
        f"{_predictors_text(plan)} trained on `{plan.train}`"
        + (f", validated on `{plan.val}`" if plan.val else "") + f", scored on the held-out `{plan.test}`"
        " (the same frames and agents for every row: full 2 s history, full 3 s future, inside the 60 m x 30 m"
        f" perception range). K = 6; MR at 2 m. {plan.seeds} training seed(s) per row: mean ± std over seeds.",
        "",
        f"**Training rule, the same for every row**: {convergence or 'a fixed budget'} (options: {_options_text(plan)}).",
        *[f"Not run: {note}." for note in not_run(plan)],
        "The epochs column gives, per seed, the epochs run / the epoch of the best validation checkpoint"
        " (the one scored); `*` marks a run the patience stopped.",
        "",
        "**Comparisons**: % change of A against B (negative: A is better) with its paired bootstrap 95 % interval"
        " over test episodes (resampled within each scenario) and training seeds (resampled by index, the same"
        " draws for A and B). Bold: the interval excludes 0; **no difference**: it holds 0.",
        f"How the rows, the rule and the statistics are made: [prediction.md]({METHOD_LINK}).",
        "",
        *[line for title, protocol in (("All agents", "all"), ("The ego only", "ego"))
          for line in (f"## {title} (`{protocol}` protocol)", "", format_rows(results, references, protocol), "",
                       format_comparisons(results, references, protocol), "")],
        "## minFDE_6 per scenario (`all` protocol)",
        "",
        format_per_scenario(results, references, scenarios),
        "",
        "## Targets",
        "",
        *target_checks(results, references, scenarios),
        "",
    ]
    if plan.curve_config is not None:
        points = curve_points(results, plan)
        text += ["## Learning curve", "",
                 f"Test minFDE_6 (`all`) against the share of training episodes (nested, per scenario), `{plan.curve_config}`"
                 f" for the rows that read a map model; {plan.curve_seeds} seed(s) below the full set; [95 % interval].",
                 "", format_curve(points), ""]
        if figure:
            text += [f"![learning curve]({figure})", ""]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(text))
    return path
