"""The closed-loop table of docs/closed_loop.md from run folders' results.jsonl.

    python examples/closed_loop_pairs.py runs/cl50 runs/cl50_nr runs/cl50_learned
    python examples/closed_loop_pairs.py runs/cl_new --before runs/cl50,runs/cl50b   # new code - old code

Prints one markdown row per scenario x planner x predictor x latency x agents (mean ± 95%
Student-t interval over episodes) and the paired differences the docs state (per (scenario,
seed), :func:`bevenv.eval.closed_loop.paired_difference`), per scenario and pooled: PDM with
each other stack (a learned one, a latency) against PDM with lane following on the GT map.
With ``--before``, the same stacks of two versions of the code instead: after - before, paired.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bevenv.argtypes import comma_list
from bevenv.eval.closed_loop import episode_key, load_closed_loop_records, paired_difference, summarize_closed_loop
from bevenv.eval.runner import RESULTS_FILE, read_records

COLUMNS = ("score", "collision", "at_fault_collision", "progress", "ttc_within_bound", "comfortable",
           "drivable_area_compliance", "speed_limit_compliance")
METRICS = ("score", "at_fault_collision", "collision", "progress", "ttc_within_bound")
BEFORE_AFTER_METRICS = ("score", "drivable_area_compliance", "progress", "at_fault_collision", "ttc_within_bound")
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


def read_folders(folders: list[str]) -> list[dict]:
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
    return records


def before_after(before: list[dict], after: list[dict]) -> list[str]:
    """``after - before`` for every stack both runs hold (two versions of the code), paired by
    (scenario, seed), per scenario and pooled; ``drivable fails`` counts the paired episodes
    that fail drivable-area compliance, before -> after."""
    stack = lambda r: (r["planner"], r["predictor"], r["latency"], r.get("agents", "reactive"))
    episodes = lambda recs, s: {(r["scenario"], r["seed"]): r for r in recs if stack(r) == s}
    tagged = [{**r, "code": "before"} for r in before] + [{**r, "code": "after"} for r in after]
    lines = ["| stack | agents | scenario | pairs | drivable fails | " + " | ".join(BEFORE_AFTER_METRICS) + " |",
             "|" + "---|" * (len(BEFORE_AFTER_METRICS) + 5)]
    for s in dict.fromkeys(map(stack, after)):
        old, new = episodes(before, s), episodes(after, s)
        scenarios = list(dict.fromkeys(k[0] for k in new if k in old))
        select = dict(zip(("planner", "predictor", "latency", "agents"), s))
        for scope in [*([x] for x in scenarios), *([scenarios] if len(scenarios) > 1 else [])]:
            paired = [k for k in new if k in old and k[0] in scope]
            fails = [sum(side[k]["metrics"]["drivable_area_compliance"] < 1 for k in paired) for side in (old, new)]
            diffs = [paired_difference(tagged, m, {**select, "code": "after"}, {**select, "code": "before"}, scope)
                     for m in BEFORE_AFTER_METRICS]
            name = s[0] if s[1] == "-" else f"{s[0]} + {stack_name(s[1], s[2])}"
            lines.append(f"| {name} | {s[3]} | {scope[0] if len(scope) == 1 else 'pooled'} | {len(paired)} | "
                         f"{fails[0]} -> {fails[1]} | " + " | ".join(f"{d.mean:+.3f} ± {d.ci95:.3f}" for d in diffs) + " |")
    return lines


def main(folders: list[str], before: list[str] | None = None) -> None:
    records = read_folders(folders)
    if before:
        print("\n".join(before_after(read_folders(before), records)))
        return
    print("\n".join(table(records)), "\n")
    print("\n".join(differences(records)))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="run folders (results.jsonl)")
    parser.add_argument("--before", type=comma_list, default=None,
                        help="run folders of an earlier version of the code (comma-separated): print after - before")
    args = parser.parse_args()
    main(args.folders, args.before)
