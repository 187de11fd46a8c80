"""The paper's prediction table, in simulation: every map model x every row, trained to convergence.

A *row* is a predictor setup (:data:`ROWS`): ``none`` (history only), ``gt-map`` (the
privileged map), and per map model ``baseline``, ``unc``, ``bev`` and ``bev-agent`` (``bev``
over windows in each agent's frame). The DenseTNT-style predictor's rows (:data:`DENSETNT_ROWS`,
``densetnt-<setup>``: gt-map, baseline, unc, bev-vertices = strategy 2, bev-agents = strategy 3,
the latter for StreamMapNet only) are built when asked for (``--predictors hivt,densetnt``).
Each (map model, row, seed) *run* trains its predictor on the training split with the
convergence rule of ``train-predictor`` (until the validation minFDE_6 stops improving; the
best checkpoint by validation, never by test) and scores it on the held-out split, on exactly the same frames and agents as the training-free
references (constant velocity, lane following on the GT map). The learning curve adds runs
on nested fractions of the training episodes (the same episodes for every row).

Scores are kept per test episode (sums of each per-agent metric and the agent count, per
protocol), so every comparison can carry a paired bootstrap interval over episodes and seeds
(:mod:`bevenv.eval.stats`; the tables: :mod:`bevenv.eval.prediction_report`).

Runs live in ``<out>/<map model or no-map-model>/<row>/seed<k>/`` (learning-curve runs under
``<out>/curve/<fraction>/``) with their checkpoints, ``producer.json`` and ``scores.json``.
A run with scores is not redone, so an interrupted build resumes; parallel builders claim
runs by a lock file. Every record names what produced it (the predictor code, the data and
feature manifests, the training options: :func:`run_producer`); a folder holding another
producer's run is refused, naming what changed, unless ``overwrite`` retrains it.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import shlex
import shutil
import sys
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field, replace
from fractions import Fraction
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..atomic import write_json_atomic
from ..predictor import Predictor, make_predictor, validate_forecast
from .backend import Backend, Job, Progress, Resources, as_backend
from .forecasting import PROTOCOLS
from .metrics import open_loop_metrics
from ..agents.predictors.densetnt.config import DenseTntConfig
from ..agents.predictors.hivt.config import FEATURE_SETUPS, MAX_EPOCHS, PATIENCE, HivtConfig
from .provenance import component_fingerprint, differences, file_sha256, producer

METRICS = ("minADE_6", "minFDE_6", "MR_6")
SCENARIO_LABELS = {"TownTest": "Town", "TownVal": "Town"}
ALL_SCENARIOS = "all scenarios"
REFERENCES = ("constant_velocity", "lane_following")  # training-free, scored with the GT map
NO_MAP_MODEL = "no-map-model"  # the folder of the rows that read no map model's output


PREDICTORS = ("hivt", "densetnt")


@dataclass(frozen=True)
class Row:
    """A table row: the predictor, its setup and the config fields it changes; ``map_models``
    the only map models it is run for (empty: every one)."""

    name: str
    setup: str
    overrides: tuple[tuple[str, object], ...] = ()
    predictor: str = "hivt"
    map_models: tuple[str, ...] = ()

    @property
    def needs_map_model(self) -> bool:
        return self.setup in FEATURE_SETUPS if self.predictor == "hivt" else self.setup != "gt-map"

    def runs_for(self, config: str) -> bool:
        return not self.map_models or config in self.map_models


ROWS = {r.name: r for r in (Row("gt-map", "gt-map"), Row("none", "none"), Row("baseline", "baseline"), Row("bev", "bev"),
                            Row("unc", "unc"), Row("bev-agent", "bev", (("bev_frame", "agent"),)))}  # training priority
# strategy 3 replaces the agents by attention over a temporal BEV: only StreamMapNet's is one (the paper's Table 2)
DENSETNT_ROWS = {r.name: r for r in (Row(f"densetnt-{setup}", setup, predictor="densetnt",
                                         map_models=("streammapnet",) if setup == "bev-agents" else ())
                                     for setup in ("gt-map", "baseline", "bev-vertices", "bev-agents", "unc"))}
TABLE_ROWS = {**ROWS, **DENSETNT_ROWS}
CURVE_ROWS = ("gt-map", "baseline", "bev")
CURVE_FRACTIONS = (1 / 16, 1 / 4, 1 / 2)  # and 1: the table's own runs


def check_rows(names) -> tuple[str, ...]:
    unknown = [n for n in names if n not in TABLE_ROWS]
    if unknown:
        raise ValueError(f"unknown table rows {unknown}; accepted: {list(TABLE_ROWS)}")
    return tuple(names)


def rows_of(predictors, rows=None) -> tuple[str, ...]:
    """The rows of ``--predictors`` (``rows``: a choice among them; default every one of theirs)."""
    unknown = [p for p in predictors if p not in PREDICTORS]
    if unknown:
        raise ValueError(f"unknown table predictors {unknown}; accepted: {list(PREDICTORS)}")
    if rows is None:
        return tuple(name for name, row in TABLE_ROWS.items() if row.predictor in predictors)
    other = [n for n in check_rows(rows) if TABLE_ROWS[n].predictor not in predictors]
    if other:
        raise ValueError(f"rows {other} are another predictor's than --predictors {','.join(predictors)}: add it there")
    return tuple(rows)


@dataclass(frozen=True)
class TablePlan:
    train: str
    val: str | None  # the split the convergence rule watches (None: train a fixed budget)
    test: str
    configs: tuple[str, ...]  # map models
    rows: tuple[str, ...]
    seeds: int
    out: str
    options: dict = field(default_factory=dict)  # PredictorTrainOptions fields (seed and threads are per run)
    threads: int = 1
    curve_config: str | None = None  # the map model of the learning curve (None: no curve)
    curve_fractions: tuple[float, ...] = CURVE_FRACTIONS
    curve_rows: tuple[str, ...] = CURVE_ROWS
    curve_seeds: int = 1

    def __post_init__(self):
        check_rows(self.rows)
        check_rows(self.curve_rows)
        if self.seeds < 1 or self.curve_seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds} (curve {self.curve_seeds})")
        bad = [f for f in self.curve_fractions if not 0 < f < 1]
        if bad:
            raise ValueError(f"learning-curve fractions must lie in (0, 1) (1 is the table itself), got {bad}")


@dataclass(frozen=True, order=True)
class Run:
    config: str | None  # map model; None for the rows that need none
    row: str
    seed: int
    fraction: float = 1.0  # of the training episodes


def fraction_label(fraction: float) -> str:
    f = Fraction(fraction).limit_denominator(1000)
    return "all" if f == 1 else f"{f.numerator}-{f.denominator}"


def plan_runs(plan: TablePlan) -> list[Run]:
    """Every run, the rows in :data:`TABLE_ROWS` order (the order they are trained), then the curve."""
    runs = []
    for name in (n for n in TABLE_ROWS if n in plan.rows):
        row = TABLE_ROWS[name]
        configs = [c for c in plan.configs if row.runs_for(c)] if row.needs_map_model else [None]
        runs += [Run(c, name, s) for c in configs for s in range(plan.seeds)]
    if plan.curve_config is not None:
        for f in sorted(plan.curve_fractions, reverse=True):
            for name in (n for n in ROWS if n in plan.curve_rows):
                config = plan.curve_config if ROWS[name].needs_map_model else None
                runs += [Run(config, name, s, f) for s in range(plan.curve_seeds)]
    return runs


def not_run(plan: TablePlan) -> list[str]:
    """A note for each (map model, row) of the plan left out because the row is only for other map models."""
    return [f"{config} {name}: not run ({name} is for {', '.join(TABLE_ROWS[name].map_models)} only: "
            "the map model with a temporal BEV)"
            for name in plan.rows for config in plan.configs
            if TABLE_ROWS[name].needs_map_model and not TABLE_ROWS[name].runs_for(config)]


def run_dir_of(plan: TablePlan, run: Run) -> Path:
    base = Path(plan.out) if run.fraction == 1 else Path(plan.out) / "curve" / fraction_label(run.fraction)
    return base / (run.config or NO_MAP_MODEL) / run.row / f"seed{run.seed}"


def describe_run(run: Run) -> str:
    curve = "" if run.fraction == 1 else f" ({fraction_label(run.fraction)} of the training data)"
    return f"{run.config or NO_MAP_MODEL} {run.row} seed {run.seed}{curve}"


# ---------------------------------------------------------------------- scoring
def scenario_label(name: str) -> str:
    return SCENARIO_LABELS.get(name, name)


def score_episodes(predictor: Predictor, samples, gt_maps=None, progress: bool = False, desc: str = "score") -> dict:
    """Run ``predictor`` on every sample; per test episode and protocol, each metric summed
    over the scored agents -> ``{protocol: [{"episode", "scenario", "n", metric: sum}]}``
    (episodes in name order). ``gt_maps`` (one per sample) replaces the sample's map."""
    sums: dict[tuple[str, str], dict] = {}
    for i, smp in enumerate(tqdm(samples, desc=desc, unit="scene", disable=not progress, leave=False)):
        if not smp.scored_mask.any():
            continue
        inputs = smp.inputs(predictor.requires, gt_maps[i] if gt_maps is not None else None)
        forecast = validate_forecast(predictor.predict(inputs), predictor.name, inputs.target_ids)
        truth = smp.future[smp.scored_mask]
        metrics = open_loop_metrics(forecast.trajectories, forecast.probabilities, truth, ks=(6,), horizons_s=())
        is_ego = smp.agents["track_ids"][smp.scored_mask] == smp.agents["track_ids"][0]
        for protocol in PROTOCOLS:
            keep = is_ego if protocol == "ego" else np.ones_like(is_ego)
            entry = sums.setdefault((protocol, smp.episode), {"episode": smp.episode, "scenario": scenario_label(smp.scenario),
                                                             "n": 0, **{m: 0.0 for m in METRICS}})
            entry["n"] += int(keep.sum())
            for m in METRICS:
                entry[m] += float(np.sum(metrics[m][keep]))
    return {p: [sums[k] for k in sorted(sums) if k[0] == p] for p in PROTOCOLS}


def training_subset(samples: list, fraction: float, seed: int = 0) -> list:
    """The samples of a fixed ``fraction`` of the training episodes, per scenario (at least
    one each): a seeded order of the episodes, so smaller fractions are subsets of larger."""
    if fraction == 1:
        return samples
    by_scenario: dict[str, list[str]] = {}
    for name in sorted({s.episode for s in samples}):
        by_scenario.setdefault(next(s.scenario for s in samples if s.episode == name), []).append(name)
    keep = set()
    for scenario, names in sorted(by_scenario.items()):
        order = np.random.default_rng(seed).permutation(len(names))
        keep |= {names[i] for i in order[:max(1, math.ceil(fraction * len(names)))]}
    return [s for s in samples if s.episode in keep]


# ---------------------------------------------------------------------- what produced a run
def _features(root: str, config: str) -> Path:
    path = Path(root) / "features" / config
    if not path.exists():
        raise ValueError(f"{path} is missing: run `bevenv cache-features --checkpoint checkpoints/{config}.pt --data {root}`")
    return path


def _manifest_sha(folder: str | Path) -> str:
    path = Path(folder) / "manifest.json"
    if not path.exists():
        raise ValueError(f"{path} is missing: {folder} is not a `bevenv generate` dataset or feature cache")
    return file_sha256(path)


def _roots(plan: TablePlan) -> dict[str, str]:
    return {k: v for k, v in (("train", plan.train), ("val", plan.val), ("test", plan.test)) if v is not None}


def run_producer(plan: TablePlan, run: Run) -> dict:
    """The fingerprint of a run: bevenv, the predictor's code, the row, the data and feature
    manifests, the training options and the share of the training data."""
    row = TABLE_ROWS[run.row]
    data = {k: _manifest_sha(v) for k, v in _roots(plan).items()}
    if row.needs_map_model:
        data.update({f"{k} features": _manifest_sha(_features(v, run.config)) for k, v in _roots(plan).items()})
    return producer({"row": row.name, "setup": row.setup, **dict(row.overrides), **_model_fingerprint(row.predictor)},
                    data=data, options=dict(plan.options), threads=plan.threads, fraction=run.fraction,
                    scorer=file_sha256(inspect.getsourcefile(open_loop_metrics)))


def _model_fingerprint(predictor: str) -> dict:
    from ..agents.predictors.hivt.model import HivtModel

    hivt = component_fingerprint("hivt", HivtModel(HivtConfig()))
    if predictor == "hivt":
        return hivt
    from ..agents.predictors.densetnt.model import DenseTntModel

    # DenseTNT trains and validates with HiVT's package (loop, scenes, agent-BEV attention): its code counts too
    return {**component_fingerprint("densetnt", DenseTntModel(DenseTntConfig())), "hivt_source_sha256": hivt["source_sha256"]}


def reference_producer(plan: TablePlan) -> dict:
    predictors = {name: component_fingerprint(name, make_predictor(name)) for name in REFERENCES}
    return producer(predictors, data={"test": _manifest_sha(plan.test)},
                    scorer=file_sha256(inspect.getsourcefile(open_loop_metrics)))


def _stale(path: Path, expected: dict) -> list[str]:
    """What changed since the record at ``path`` was made ([] if it is ours or absent)."""
    if not path.exists():
        return []
    found = json.loads(path.read_text()).get("producer")
    return [] if found == expected else differences(found, expected)


def refuse_stale(stale: dict[str, list[str]]) -> None:
    if stale:
        what = "; ".join(f"{name} ({', '.join(changes[:4])}{', ...' if len(changes) > 4 else ''})" for name, changes in stale.items())
        raise ValueError(f"paper-table: runs made by another producer than this build's: {what}. "
                         "Rerun with --overwrite to train them again, or use another --out")


# ---------------------------------------------------------------------- training and scoring runs
def row_config(row: Row, train_samples: list):
    """The predictor config of a row, sized to the samples' BEV grid where it reads one."""
    from ..agents.predictors.hivt.cli import with_bev_grid

    cfg = (DenseTntConfig if row.predictor == "densetnt" else HivtConfig)(setup=row.setup, **dict(row.overrides))
    return with_bev_grid(cfg, train_samples) if cfg.uses_bev else cfg


def _trainer(predictor: str):
    """(load samples, train, the predictor that scores a checkpoint) of a table predictor."""
    if predictor == "densetnt":
        from ..agents.predictors.densetnt.data import load_setup_samples
        from ..agents.predictors.densetnt.predictor import DenseTntPredictor
        from ..agents.predictors.densetnt.train import train_densetnt

        return load_setup_samples, train_densetnt, DenseTntPredictor
    from ..agents.predictors.hivt.data import load_samples
    from ..agents.predictors.hivt.predictor import HivtPredictor
    from ..agents.predictors.hivt.train import train_predictor

    return load_samples, train_predictor, HivtPredictor


def _train_and_score(plan: TablePlan, run: Run, run_dir: Path, progress: bool) -> dict:
    """Train (resuming what ``run_dir`` holds) and score one run; returns its record."""
    from ..agents.predictors.hivt.train import PredictorTrainOptions

    row = TABLE_ROWS[run.row]
    load_samples, train_predictor, scoring_predictor = _trainer(row.predictor)
    features = lambda root: _features(root, run.config) if row.needs_map_model else None
    train = training_subset(load_samples(plan.train, features(plan.train), row.setup, progress=progress), run.fraction)
    val = load_samples(plan.val, features(plan.val), row.setup) if plan.val else None
    options = PredictorTrainOptions(**{**plan.options, "seed": run.seed, "threads": plan.threads})
    summary = train_predictor(row_config(row, train), train, run_dir, options, val_samples=val, perception=run.config,
                              progress=progress, command=f"(bevenv paper-table) {describe_run(run)}")
    if summary["interrupted"]:
        raise SystemExit(f"paper-table: training of {run_dir} was stopped; run the command again to resume it")
    del train, val
    checkpoint = Path(summary.get("best_checkpoint") or run_dir / "checkpoint.pt")
    test = load_samples(plan.test, features(plan.test), row.setup)
    episodes = score_episodes(scoring_predictor(checkpoint), test, progress=progress, desc=describe_run(run))
    return {**asdict(run), "setup": row.setup, "train": summary, "checkpoint": str(checkpoint),
            "checkpoint_sha256": file_sha256(checkpoint), "episodes": episodes}


def run_reference(plan: TablePlan, progress: bool, overwrite: bool = False) -> dict:
    """Constant velocity and lane following (GT map) on the test frames: {name: record}."""
    from ..agents.predictors.hivt.data import gt_maps, load_samples

    path = Path(plan.out) / "reference_scores.json"
    expected = reference_producer(plan)
    stale = _stale(path, expected)
    if stale and not overwrite:
        refuse_stale({"the references": stale})
    if path.exists() and not stale:
        return json.loads(path.read_text())["records"]
    Path(plan.out).mkdir(parents=True, exist_ok=True)
    test = load_samples(plan.test, None, "gt-map")
    maps = gt_maps(plan.test, test)
    records = {name: {"row": name, "seed": 0, "episodes": score_episodes(make_predictor(name), test, maps, progress, desc=name)}
               for name in REFERENCES}
    write_json_atomic(path, {"producer": expected, "records": records})
    return records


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


RUN_RESOURCES = Resources(cpus=1, memory_mb=4096)  # CPUs: the plan's threads; the trainer runs on CPU only


def _run_in_worker(run: Run, shared) -> dict:
    plan = shared["plan"]
    return _train_and_score(plan, run, run_dir_of(plan, run), shared["progress"])


def _stale_runs(plan: TablePlan, runs: list[Run], producers: dict[Run, dict]) -> dict[Run, list[str]]:
    """Runs whose folder (scores, or a training begun) was made by another producer."""
    out = {}
    for run in runs:
        folder = run_dir_of(plan, run)
        changes = _stale(folder / "scores.json", producers[run]) or _stale(folder / "producer.json", producers[run])
        if changes:
            out[run] = changes
    return out


def build(plan: TablePlan, progress: bool = True, train: bool = True, workers: int = 1,
          backend: str | Backend = "local", ray_address: str | None = None, overwrite: bool = False) -> dict:
    """Every run of the plan (trained unless done; with ``train=False`` only the finished
    ones) -> {(fraction, config, row): [records over seeds]}, in the plan's order.

    One task per training run on ``backend``; the worker trains in the run's folder (on a
    cluster: a filesystem every node mounts, as for the datasets), resuming its checkpoint
    after a crash, and this process claims each run and writes its ``scores.json``."""
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    runs = plan_runs(plan)
    producers = {run: run_producer(plan, run) for run in runs}
    stale = _stale_runs(plan, runs, producers)
    if stale and (not overwrite or not train):
        refuse_stale({describe_run(r): c for r, c in stale.items()})
    for run in stale:  # overwrite: this build's own output folders, trained again
        shutil.rmtree(run_dir_of(plan, run))
    scores_of = lambda run: run_dir_of(plan, run) / "scores.json"
    records = {run: json.loads(scores_of(run).read_text()) for run in runs if scores_of(run).exists()}
    busy = [run for run in runs if run not in records and not train]
    with ExitStack() as claims:
        mine = []
        for run in runs:
            if run not in records and train:
                (mine if claims.enter_context(_claim(run_dir_of(plan, run))) else busy).append(run)
        for run in mine:
            write_json_atomic(run_dir_of(plan, run) / "producer.json", {"producer": producers[run]})
        in_process = backend == "local" and workers == 1
        job = Job(_run_in_worker, {"plan": plan, "progress": progress and in_process},
                  resources=replace(RUN_RESOURCES, cpus=plan.threads), describe=describe_run)
        bar = Progress(len(runs), "paper-table", "run", progress, initial=len(runs) - len(mine))
        with executor:
            for run, record in bar.results(executor.run(job, mine)):
                record = {**record, "producer": producers[run]}
                write_json_atomic(scores_of(run), record)
                records[run] = record
        bar.close()
    if busy:
        print(f"paper-table: not finished (left out of the table): {', '.join(map(describe_run, busy))}", file=sys.stderr)
    bar.raise_failures()
    results: dict = {}
    for run in runs:
        if run in records:
            results.setdefault((run.fraction, run.config, run.row), []).append(records[run])
    return results


def command_line() -> str:
    """The command that builds this table: this one, less the flags that only report or quieten."""
    return "bevenv " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a not in ("--report", "--quiet", "--overwrite"))


# ---------------------------------------------------------------------- the command
def add_paper_table_arguments(table) -> None:
    from ..argtypes import comma_list
    from .backend import add_backend_arguments

    table.add_argument("--train", default="data/pred_train", help="prediction training split (with features/<config>/)")
    table.add_argument("--val", default="data/pred_val", help="validation split the convergence rule watches (with features/<config>/)")
    table.add_argument("--test", default="data/pred_test", help="held-out split (with features/<config>/)")
    table.add_argument("--configs", type=comma_list, default=["maptr", "maptrv2", "maptrv2-cl", "streammapnet"],
                       help="map models (each needs features/<config>/ in every split)")
    table.add_argument("--predictors", type=comma_list, default=["hivt"],
                       help=f"the predictors whose rows are built, of {', '.join(PREDICTORS)} (densetnt: its rows "
                            f"{', '.join(DENSETNT_ROWS)}; densetnt-bev-agents for streammapnet only)")
    table.add_argument("--rows", type=comma_list, default=None,
                       help=f"table rows (default: every row of --predictors), of {', '.join(TABLE_ROWS)}")
    table.add_argument("--seeds", type=int, default=3, help="training seeds per row")
    table.add_argument("--curve-config", default=None,
                       help="map model of the learning curve (default: the first of --configs; 'off' for no curve)")
    table.add_argument("--curve-fractions", type=comma_list, default=["1/16", "1/4", "1/2"],
                       help="shares of the training episodes below the whole (the whole is the table's own runs)")
    table.add_argument("--curve-seeds", type=int, default=1, help="training seeds per learning-curve point below the whole")
    table.add_argument("--max-epochs", type=float, default=MAX_EPOCHS, help="epochs per run at most (the cosine schedule's length)")
    table.add_argument("--patience", type=int, default=PATIENCE,
                       help="stop a run after this many validations (one per epoch) without a new best validation minFDE_6")
    table.add_argument("--max-minutes", type=float, default=None, help="CPU minutes per run at most (a guard; default none)")
    table.add_argument("--threads", type=int, default=1)
    table.add_argument("--out", default="runs/paper_table")
    table.add_argument("--doc", default="docs/prediction_table.md", help="write the markdown table here")
    table.add_argument("--figure", default="docs/figures/learning_curve.png", help="the learning-curve figure")
    table.add_argument("--report", action="store_true", help="train nothing: the table of the runs finished so far")
    table.add_argument("--overwrite", action="store_true", help="train again the runs another producer made")
    table.add_argument("--quiet", action="store_true")
    table.add_argument("--workers", type=int, default=1, help="training runs at once (each of --threads threads)")
    add_backend_arguments(table)


def _fraction(text: str) -> float:
    try:
        return float(Fraction(text))
    except (ValueError, ZeroDivisionError):
        raise ValueError(f"--curve-fractions: {text!r} is not a fraction such as 1/4 or 0.25") from None


def training_rule(args) -> tuple[dict, str]:
    """The trainer's options every run shares, and the sentence stating the rule."""
    if not args.val:
        raise ValueError("paper-table trains every row to convergence on a validation split: pass --val")
    options = {"max_epochs": args.max_epochs, "patience": args.patience, "max_minutes": args.max_minutes}
    guard = f"; at most {args.max_minutes:g} CPU minutes" if args.max_minutes else ""
    return options, (f"batch 16, AdamW with warm-up and a cosine schedule over {args.max_epochs:g} epochs; validation"
                     f" minFDE_6 once per epoch; stopped once {args.patience} validation(s) in a row brought no new best"
                     f" (or after {args.max_epochs:g} epochs{guard}); the best checkpoint by validation is the one scored")


def plan_from_args(args) -> TablePlan:
    curve = None if args.curve_config == "off" or not (args.curve_config or args.configs) else (args.curve_config or args.configs[0])
    return TablePlan(train=args.train, val=args.val, test=args.test, configs=tuple(args.configs),
                     rows=rows_of(args.predictors, args.rows), seeds=args.seeds, out=args.out, options=training_rule(args)[0],
                     threads=args.threads,
                     curve_config=curve, curve_fractions=tuple(_fraction(f) for f in args.curve_fractions),
                     curve_seeds=args.curve_seeds)


def run_paper_table_command(args) -> int:
    """Build (or, with ``--report``, only read) every run, print the table, write the page and the figure."""
    from .figures import learning_curve_figure
    from .prediction_report import curve_points, format_comparisons, format_rows, write_markdown

    plan = plan_from_args(args)
    for note in not_run(plan):
        print(f"paper-table: {note}", file=sys.stderr)
    references = run_reference(plan, progress=not args.quiet, overwrite=args.overwrite)
    results = build(plan, progress=not args.quiet, train=not args.report, workers=args.workers, backend=args.backend,
                    ray_address=args.ray_address, overwrite=args.overwrite)
    print(format_rows(results, references, "all"))
    print(format_comparisons(results, references, "all"))
    figure = None
    if plan.curve_config is not None and args.figure:
        points = curve_points(results, plan)
        if points:
            figure = learning_curve_figure(points, args.figure, plan.curve_config)
            print(f"learning curve: {figure}")
    if args.doc:
        rel = None if figure is None else os.path.relpath(figure, Path(args.doc).parent)
        print(f"table written to {write_markdown(results, references, plan, args.doc, command_line(), rel, training_rule(args)[1])}")
    return 0
