"""The paper's prediction table, in simulation: every map model x every map setup.

For each (map-model config, setup, seed) the HiVT-style predictor is trained on the
prediction training split (``bevenv train-predictor``'s code path) and scored on the
held-out split, on exactly the same frames and agents as the training-free rows (constant
velocity, and lane following on the GT map). Runs live in ``<out>/<config>/<setup>/seed<k>/``
with their ``checkpoint.pt`` and ``scores.json``; a run with scores is not redone, so an
interrupted build resumes, and several processes may build disjoint ``--configs`` at once.

The table reports minADE_6 / minFDE_6 / MR_6 (mean over agents; mean +/- std over seeds
where there are several) with the % change against ``baseline`` of the same map model, for
the ``all`` and ``ego`` protocols, and minFDE_6 per scenario.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from ..predictor import Predictor, make_predictor, validate_forecast
from .backend import Backend, Job, Progress, Resources, as_backend
from .forecasting import PROTOCOLS
from .metrics import open_loop_metrics

METRICS = ("minADE_6", "minFDE_6", "MR_6")
PAPER_ANCHOR = {"baseline": (0.4234, 0.8900, 0.0955), "bev": (0.3617, 0.7401, 0.0720)}  # nuScenes, HiVT + MapTR
SCENARIO_LABELS = {"TownTest": "Town"}
PREREQUISITES = (
    "bevenv generate --scenarios Roundabout,Intersection,Town --episodes 30 --split train --steps 100 --stride 1 --out data/pred_train",
    "bevenv generate --scenarios Roundabout,Intersection,TownTest --episodes 8 --split test --steps 100 --stride 1 --out data/pred_test",
    "for m in maptr maptrv2 maptrv2-cl streammapnet; do bevenv cache-features --checkpoint checkpoints/$m.pt --data data/pred_test,data/pred_train; done",
)


def _write_json(path: Path, obj) -> None:
    """Atomically (several table builders may share a folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def scenario_label(name: str) -> str:
    return SCENARIO_LABELS.get(name, name)


def score_samples(predictor: Predictor, samples, gt_maps=None, progress: bool = False, desc: str = "score") -> dict:
    """Run ``predictor`` on every sample; per-agent metrics pooled by (scenario, protocol).

    Returns ``{scenario: {protocol: {metric: [values]}}}`` with an ``"all scenarios"`` entry.
    ``gt_maps`` (one per sample) replaces the sample's map, for privileged baselines.
    """
    out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for i, smp in enumerate(tqdm(samples, desc=desc, unit="scene", disable=not progress, leave=False)):
        if not smp.scored_mask.any():
            continue
        inputs = smp.inputs(predictor.requires, gt_maps[i] if gt_maps is not None else None)
        forecast = validate_forecast(predictor.predict(inputs), predictor.name, inputs.target_ids)
        truth = smp.future[smp.scored_mask]
        metrics = open_loop_metrics(forecast.trajectories, forecast.probabilities, truth, ks=(6,), horizons_s=())
        is_ego = smp.agents["track_ids"][smp.scored_mask] == smp.agents["track_ids"][0]
        for scenario in (scenario_label(smp.scenario), "all scenarios"):
            for protocol in PROTOCOLS:
                keep = is_ego if protocol == "ego" else np.ones_like(is_ego)
                bucket = out.setdefault(scenario, {}).setdefault(protocol, {})
                for m in METRICS:
                    bucket.setdefault(m, []).extend(metrics[m][keep].tolist())
    return out


def means(scores: dict) -> dict:
    """Per-agent lists -> {scenario: {protocol: {metric: mean, "n": agents}}}."""
    return {s: {p: {**{m: float(np.mean(v)) for m, v in d.items()}, "n": len(next(iter(d.values())))}
                for p, d in by_p.items() if d and len(next(iter(d.values())))}
            for s, by_p in scores.items()}


@dataclass(frozen=True)
class TablePlan:
    train: str
    test: str
    configs: tuple[str, ...]
    setups: tuple[str, ...]
    seeds: int  # for the headline configs' rows
    headline: tuple[str, ...]  # the configs whose rows get ``seeds`` seeds (the others get one)
    steps: int
    max_minutes: float | None
    out: str
    threads: int = 1

    def seeds_for(self, config: str) -> range:
        return range(self.seeds if config in self.headline else 1)


def _features(root: str, config: str) -> Path:
    path = Path(root) / "features" / config
    if not path.exists():
        raise ValueError(f"{path} is missing: run `bevenv cache-features --checkpoint checkpoints/{config}.pt --data {root}`")
    return path


def run_dir_of(plan: TablePlan, config: str | None, setup: str, seed: int) -> Path:
    return Path(plan.out) / (config or "gt") / setup / f"seed{seed}"


def _alive(pid_text: str) -> bool:
    try:
        pid = int(pid_text)
        os.kill(pid, 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # someone else's live process
        return True
    return pid > 0


@contextmanager
def _claim(run_dir: Path):
    """A lock file naming this process, so parallel builders never train the same run; a
    lock whose process is gone (a crash) is taken over."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / "running.lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _alive(lock.read_text()):
                yield False
                return
            lock.unlink(missing_ok=True)
            continue
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        try:
            yield True
        finally:
            lock.unlink(missing_ok=True)
        return
    yield False


def _train_and_score(plan: TablePlan, config: str | None, setup: str, seed: int, run_dir: Path, progress: bool) -> dict:
    """Train (resuming a checkpoint in ``run_dir``) and score one run; returns its record."""
    from ..agents.predictors.hivt.config import HivtConfig
    from ..agents.predictors.hivt.data import load_samples
    from ..agents.predictors.hivt.predictor import HivtPredictor
    from ..agents.predictors.hivt.train import PredictorTrainOptions, train_predictor

    features = lambda root: None if setup == "gt-map" else _features(root, config)
    train = load_samples(plan.train, features(plan.train), setup, progress=progress)
    cfg = HivtConfig(setup=setup)
    if setup == "bev":
        bev = next(s.bev for s in train)
        cfg = replace(cfg, bev_channels=int(bev.shape[0]), bev_size=(int(bev.shape[1]), int(bev.shape[2])))
    opts = PredictorTrainOptions(steps=plan.steps, max_minutes=plan.max_minutes, seed=seed, threads=plan.threads)
    summary = train_predictor(cfg, train, run_dir, opts, perception=config, progress=progress,
                              command=f"(bevenv paper-table) {config} {setup} seed {seed}")
    if summary["interrupted"]:
        raise SystemExit(f"paper-table: training of {run_dir} was stopped; run the command again to resume it")
    del train
    test = load_samples(plan.test, features(plan.test), setup)
    scores = means(score_samples(HivtPredictor(run_dir / "checkpoint.pt"), test, progress=progress, desc=f"{config} {setup}"))
    return {"config": config, "setup": setup, "seed": seed, "train": summary, "scores": scores}


def run_reference(plan: TablePlan, progress: bool) -> dict:
    """Constant velocity and lane following (GT map) on the test frames."""
    from ..agents.predictors.hivt.data import gt_maps, load_samples

    path = Path(plan.out) / "reference_scores.json"
    if path.exists():
        return json.loads(path.read_text())
    test = load_samples(plan.test, None, "gt-map")
    maps = gt_maps(plan.test, test)
    record = {name: means(score_samples(make_predictor(name), test, maps, progress, desc=name))
              for name in ("constant_velocity", "lane_following")}
    _write_json(path, record)
    return record


RUN_RESOURCES = Resources(cpus=1, memory_mb=4096)  # CPUs: the plan's threads; the trainer runs on CPU only


def _run_in_worker(run: tuple[str | None, str, int], shared) -> dict:
    plan = shared["plan"]
    return _train_and_score(plan, *run, run_dir_of(plan, *run), shared["progress"])


def describe_run(run: tuple[str | None, str, int]) -> str:
    config, setup, seed = run
    return f"{config or 'gt'} {setup} seed {seed}"


def build(plan: TablePlan, progress: bool = True, train: bool = True, workers: int = 1,
          backend: str | Backend = "local", ray_address: str | None = None) -> dict:
    """Every run of the plan (trained unless done; with ``train=False`` only the finished
    ones) -> {(config, setup): [records over seeds]}.

    One task per training run on ``backend``; the worker trains in the run's folder (on a
    cluster: a filesystem every node mounts, as for the datasets), resuming its checkpoint
    after a crash, and this process claims each run and writes its ``scores.json``."""
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    runs = [(None, "gt-map", 0)] if "gt-map" in plan.setups else []  # needs no map model: one run
    runs += [(c, setup, s) for c in plan.configs for setup in plan.setups if setup != "gt-map"
             for s in plan.seeds_for(c)]
    scores_of = lambda run: run_dir_of(plan, *run) / "scores.json"
    records = {run: json.loads(scores_of(run).read_text()) for run in runs if scores_of(run).exists()}
    busy = [run for run in runs if run not in records and not train]
    with ExitStack() as claims:
        mine = []
        for run in runs:
            if run not in records and train:
                (mine if claims.enter_context(_claim(run_dir_of(plan, *run))) else busy).append(run)
        in_process = backend == "local" and workers == 1
        job = Job(_run_in_worker, {"plan": plan, "progress": progress and in_process},
                  resources=replace(RUN_RESOURCES, cpus=plan.threads), describe=describe_run)
        bar = Progress(len(runs), "paper-table", "run", progress, initial=len(runs) - len(mine))
        with executor:
            for run, record in bar.results(executor.run(job, mine)):
                _write_json(scores_of(run), record)
                records[run] = record
        bar.close()
    if busy:
        print(f"paper-table: not finished (left out of the table): {', '.join(map(describe_run, busy))}", file=sys.stderr)
    bar.raise_failures()
    results: dict = {}
    for run in runs:  # the plan's order, whatever order the runs finished in
        if run in records:
            results.setdefault(run[:2], []).append(records[run])
    return results


# ---------------------------------------------------------------------- the table
def _stat(records: list[dict], scenario: str, protocol: str, metric: str) -> tuple[float, float, int]:
    vals = [r["scores"][scenario][protocol][metric] for r in records if protocol in r["scores"].get(scenario, {})]
    if not vals:
        return float("nan"), float("nan"), 0
    return float(np.mean(vals)), float(np.std(vals)) if len(vals) > 1 else float("nan"), len(vals)


def _cell(mean: float, std: float) -> str:
    return f"{mean:.3f}" if np.isnan(std) else f"{mean:.3f} ± {std:.3f}"


def _change(value: float, base: float) -> str:
    return "" if np.isnan(value) or np.isnan(base) or base == 0 else f" ({100 * (value - base) / base:+.1f}%)"


def format_table(results: dict, reference: dict, protocol: str, scenario: str = "all scenarios") -> str:
    header = f"| map model | setup | seeds | {' | '.join(METRICS)} |\n|---|---|---|" + "---|" * len(METRICS)
    lines = [header]
    for name, label in (("constant_velocity", "constant velocity"), ("lane_following", "lane following (GT map)")):
        row = reference[name].get(scenario, {}).get(protocol)
        if row:
            lines.append(f"| — | {label} | — | " + " | ".join(f"{row[m]:.3f}" for m in METRICS) + " |")
    for (config, setup), records in results.items():
        base = results.get((config, "baseline"))
        cells = []
        for m in METRICS:
            mean, std, _ = _stat(records, scenario, protocol, m)
            ref = _stat(base, scenario, protocol, m)[0] if base and setup != "baseline" and config else float("nan")
            cells.append(_cell(mean, std) + _change(mean, ref))
        lines.append(f"| {config or '—'} | {setup} | {len(records)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_per_scenario(results: dict, reference: dict, scenarios: Sequence[str], protocol: str = "all") -> str:
    lines = [f"| map model | setup | {' | '.join(scenarios)} |", "|---|---|" + "---|" * len(scenarios)]
    for name in ("constant_velocity", "lane_following"):
        vals = [reference[name].get(s, {}).get(protocol, {}).get("minFDE_6", float("nan")) for s in scenarios]
        lines.append(f"| — | {name} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    for (config, setup), records in results.items():
        vals = [_stat(records, s, protocol, "minFDE_6")[0] for s in scenarios]
        lines.append(f"| {config or '—'} | {setup} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    return "\n".join(lines)


def target_checks(results: dict, reference: dict, scenarios: Sequence[str]) -> list[str]:
    """The issue's targets, each line saying met or missed with the numbers."""
    lines = []
    for (config, setup), records in results.items():
        for s in scenarios:
            ours, cv = _stat(records, s, "all", "minFDE_6")[0], reference["constant_velocity"][s]["all"]["minFDE_6"]
            ok = "met" if ours < cv else "MISSED"
            lines.append(f"- {config or 'gt'} {setup} vs constant velocity, {s} minFDE_6 (all): {ours:.3f} vs {cv:.3f} — {ok}")
    for config in ("maptr", "streammapnet"):
        if (config, "bev") in results and (config, "baseline") in results:
            bev = _stat(results[(config, "bev")], "all scenarios", "all", "minFDE_6")[0]
            base = _stat(results[(config, "baseline")], "all scenarios", "all", "minFDE_6")[0]
            ok = "met" if bev < base else "MISSED"
            lines.append(f"- {config} (temporal encoder) bev vs baseline, minFDE_6 (all): {bev:.3f} vs {base:.3f} — {ok}")
    return lines


def write_markdown(results: dict, reference: dict, plan: TablePlan, path: str | Path, command: str) -> Path:
    scenarios = sorted(s for s in reference["constant_velocity"] if s != "all scenarios")
    base, bev = PAPER_ANCHOR["baseline"], PAPER_ANCHOR["bev"]
    text = [
        "# The paper's prediction table, in simulation",
        "",
        "Built by one command (resumable; the runs and their checkpoints are in "
        f"`{plan.out}/`), after the prediction datasets and each map model's features exist:",
        "",
        "```bash",
        *PREREQUISITES,
        command,
        "```",
        "",
        f"HiVT-style predictor (embedding 64), trained {plan.steps} steps of batch 16"
        + (f" or {plan.max_minutes:g} CPU minutes, whichever came first," if plan.max_minutes else ",")
        + f" on `{plan.train}`, scored on the held-out `{plan.test}` (the same frames and agents for every row:"
        " full 2 s history, full 3 s future, inside the 60 m x 30 m perception range). K = 6; MR at 2 m."
        f" {', '.join(f'`{h}`' for h in plan.headline)} rows: mean ± std over {plan.seeds} training seeds; others one seed.",
        "(%) is the change against `baseline` of the same map model (negative is better).",
        "What the numbers say, and the runtime claim: [prediction.md](prediction.md#results-2-core-cpu-2026-12-14).",
        "",
        f"Paper anchor (nuScenes, HiVT + MapTR, minADE/minFDE/MR): baseline {base[0]:.4f} / {base[1]:.4f} / {base[2]:.4f},"
        f" BEV {bev[0]:.4f} / {bev[1]:.4f} / {bev[2]:.4f} ({100 * (bev[1] - base[1]) / base[1]:+.1f}% minFDE).",
        "",
        "## All agents (`all` protocol)",
        "",
        format_table(results, reference, "all"),
        "",
        "## The ego only (`ego` protocol)",
        "",
        format_table(results, reference, "ego"),
        "",
        "## minFDE_6 per scenario (`all` protocol)",
        "",
        format_per_scenario(results, reference, scenarios),
        "",
        "## Targets",
        "",
        *target_checks(results, reference, scenarios),
        "",
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(text))
    return path


def command_line() -> str:
    """The command that builds this table: this one, less the flags that only report or quieten."""
    return "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a not in ("--report", "--quiet"))
