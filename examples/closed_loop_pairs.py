"""The closed-loop table of docs/closed_loop.md from run folders' results.jsonl.

    python examples/closed_loop_pairs.py runs/cl50 runs/cl50_nr runs/cl50_learned

Prints one markdown row per scenario x planner x predictor x latency x agents (mean ± 95%
Student-t interval over episodes) and the paired differences the docs state (per (scenario,
seed), :func:`bevenv.eval.closed_loop.paired_difference`), per scenario and pooled: PDM with
each other stack (a learned one, a latency) against PDM with lane following on the GT map.
"""

from __future__ import annotations

import sys
from pathlib import Path

from bevenv.eval.closed_loop import episode_key, load_closed_loop_records, paired_difference, summarize_closed_loop
from bevenv.eval.runner import RESULTS_FILE, read_records

COLUMNS = ("score", "collision", "at_fault_collision", "progress", "ttc_within_bound", "comfortable",
           "drivable_area_compliance", "speed_limit_compliance")
METRICS = ("score", "at_fault_collision", "collision", "progress", "ttc_within_bound")
REFERENCE = {"planner": "reference"}
PDM_LF = {"planner": "pdm", "predictor": "lane_following"}
PDM_CV = {"planner": "pdm", "predictor": "constant_velocity"}
COMPARISONS = (("pdm + lane_following - reference", PDM_LF, REFERENCE),
               ("pdm: lane_following - constant_velocity", PDM_LF, PDM_CV))


def stack_name(predictor: str, latency: str) -> str:
    return predictor if latency == "none" else f"{predictor} @ {latency}"


def other_stacks(records: list[dict]) -> list[tuple[str, dict, dict]]:
    """PDM with each (predictor, latency) beyond the GT-map ones, minus PDM + lane following."""
    seen = dict.fromkeys((r["predictor"], r["latency"]) for r in records if r["planner"] == "pdm")
    return [(f"pdm: {stack_name(p, lat)} - lane_following", {"planner": "pdm", "predictor": p, "latency": lat},
             {**PDM_LF, "latency": "none"})
            for p, lat in seen if (p, lat) not in (("lane_following", "none"), ("constant_velocity", "none"))]


def cell(mean: float, ci: float) -> str:
    return f"{mean:.2f}" if ci != ci else f"{mean:.2f} ± {ci:.2f}"


def table(records: list[dict]) -> list[str]:
    rows: dict[tuple, dict] = {}
    for r in summarize_closed_loop(records):
        rows.setdefault((r.scenario, r.planner, stack_name(r.predictor, r.latency), r.agents), {})[r.metric] = r
    lines = ["| scenario | stack | agents | episodes | " + " | ".join(COLUMNS) + " |", "|" + "---|" * (len(COLUMNS) + 4)]
    for (scenario, planner, predictor, agents), by in rows.items():
        stack = planner if predictor == "-" else f"{planner} + {predictor}"
        cells = [cell(by[c].mean, by[c].ci95) for c in COLUMNS]
        lines.append(f"| {scenario} | {stack} | {agents} | {by['score'].n_episodes} | " + " | ".join(cells) + " |")
    return lines


def differences(records: list[dict]) -> list[str]:
    scenarios = list(dict.fromkeys(r["scenario"] for r in records))
    modes = list(dict.fromkeys(r.get("agents", "reactive") for r in records))
    lines = ["| difference | agents | scenario | pairs | " + " | ".join(METRICS) + " |", "|" + "---|" * (len(METRICS) + 4)]
    for name, a, b in (*COMPARISONS, *other_stacks(records)):
        for agents in modes:
            for scope in [*([s] for s in scenarios), scenarios]:
                diffs = [paired_difference(records, m, {**a, "agents": agents}, {**b, "agents": agents}, scope) for m in METRICS]
                if diffs[0].n_pairs:
                    where = scope[0] if len(scope) == 1 else "pooled"
                    lines.append(f"| {name} | {agents} | {where} | {diffs[0].n_pairs} | "
                                 + " | ".join(f"{d.mean:+.3f} ± {d.ci95:.3f}" for d in diffs) + " |")
    for scope in [*([s] for s in scenarios), scenarios]:
        diffs = [paired_difference(records, m, {**PDM_LF, "agents": "non_reactive"}, {**PDM_LF, "agents": "reactive"}, scope)
                 for m in METRICS]
        if diffs[0].n_pairs:
            where = scope[0] if len(scope) == 1 else "pooled"
            lines.append(f"| pdm + lane_following: non_reactive - reactive | both | {where} | {diffs[0].n_pairs} | "
                         + " | ".join(f"{d.mean:+.3f} ± {d.ci95:.3f}" for d in diffs) + " |")
    return lines


def main(folders: list[str]) -> None:
    """Records of every folder; an episode found in several (a split run's shared references) counts once,
    and only where every copy has the same metrics."""
    seen: dict = {}
    for folder in folders:
        found, _ = read_records(Path(folder) / RESULTS_FILE)
        steps = {r["max_steps"] for r in found}
        if len(steps) != 1:
            raise SystemExit(f"{folder} mixes episode lengths {sorted(steps)}")
        for r in load_closed_loop_records(Path(folder) / RESULTS_FILE, steps.pop(), found[0]["env_kwargs"],
                                          found[0].get("sequential", False)):
            key = episode_key(r)
            if key in seen:
                if seen[key]["metrics"] != r["metrics"] or seen[key].get("producer") != r.get("producer"):
                    raise SystemExit(f"{folder} and an earlier folder disagree on episode {key}")
                continue
            seen[key] = r
    records = list(seen.values())
    if len({r["max_steps"] for r in records}) != 1:
        raise SystemExit(f"{folders} hold different episode lengths")
    print("\n".join(table(records)), "\n")
    print("\n".join(differences(records)))


if __name__ == "__main__":
    main(sys.argv[1:])
