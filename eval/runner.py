"""`cat-studio eval`: the paper's experiments reproduced in simulation.

Every stage is cached under `--out`, so a stopped run resumes where it stopped:

0. measured  experiments without episodes (calibration)      -> OUT/calibration/<hand>/
1. datasets  scripted-demonstrator demos (`eval.collect`)     -> OUT/data/<dataset>/*.h5
2. models    `crp.train` on them; policies' checkpoints
             picked by validation rollouts (`eval.selection`) -> OUT/models/<model>/best.pt
3. episodes  evaluation operators or policies over the scenes,
             in worker processes                             -> OUT/episodes.jsonl (one line each)
4. report    tables beside the paper's figures               -> OUT/report.md, OUT/results.json,
                                                                OUT/plots/*.png

What each experiment needs and reports (its scenes, datasets, models, episodes, table and
the paper's figures) is its own module in eval/experiments/; this module only runs the stages
for them. Every episode is keyed by (experiment, condition, seed); its seed fixes the scene and
the operator, so any line of episodes.jsonl can be re-run alone.

An experiment whose scene does not import, whose dataset could not be collected
or whose model could not be trained is not dropped: the report shows it as
"not available: <reason>" and every other experiment still runs. Demos, models and
episodes run on an engine (eval.engines): `--engine local` trains `--workers` models at a
time (one torch thread each) and runs demos and episodes in `--workers` processes; `--engine
ray` makes each of them a Ray task (`--ray-address` for a running cluster) with the same keys
and files, so either engine resumes the other's run. On a cluster, --out must be at the same
path on every node (shared storage: models read the demos, episodes the checkpoints; checked
before the run starts). Sizes: `full` (the paper's counts; hours), `smoke` (every table in
minutes, small models, wide intervals), `tiny` (the test suite's).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from eval.datasets import RECIPES_VERSION, Job, demo_jobs, get_recipe
from eval.engines import Engine, LocalEngine, Task, WorkerLost, check_flags, make_engine
from eval.experiments import EXPERIMENTS, EpisodeJob, ModelPlan, cli_names, expand_units, groups
from eval.selection import read_selection, select_checkpoint, selection_seeds, selection_train_args
from eval.sizes import SIZES, Sizes
from hands.errors import CatStudioError


class EvalError(CatStudioError):
    """An evaluation stage failed; the message names the stage and the cause."""


@dataclass(frozen=True)
class Config:
    """Reproduce the paper's experiments in simulation and write a report."""

    out: Path = Path("runs/eval")
    """output folder; rerunning with the same folder resumes"""
    smoke: bool = False
    """a small version of every experiment (minutes; wide intervals)"""
    size: Literal["full", "smoke", "tiny"] | None = None
    """explicit size (overrides --smoke)"""
    only: tuple[str, ...] = ()
    """experiments to run (default: all): calibration cup_stack board_wipe bottle_hold card_pick ablations,
    or single ablations: agg kl_teleop kl_policy horizon"""
    workers: int = 2
    """worker processes for collection, training and episodes (--engine ray: a private Ray's CPUs)"""
    engine: Literal["local", "ray"] = "local"
    """where demos, models and episodes run: local worker processes, or Ray tasks (.[cluster] extra)"""
    ray_address: str | None = None
    """a running Ray cluster: "auto" (the one `ray start` began on this machine) or HOST:PORT; none: a
    private Ray with --workers CPUs. Every node needs this checkout installed and --out at the same path"""
    ray_model_cpus: int = 1
    """--engine ray: CPUs (torch threads) each model training reserves on its node"""
    ray_model_gpus: float = 0.0
    """--engine ray: GPUs each model training reserves (> 0: it runs on a GPU node, on CUDA)"""
    seed: int = 0
    """base seed: dataset, training and trial seeds derive from it"""
    progress: bool = True

    def validate(self) -> None:
        """Parse-time checks (`hands.argcheck`), run by `cat-studio` before anything is collected."""
        from hands import argcheck as a

        a.out_dir(self, "out")
        a.one_of(self, "only", [*CLI_EXPERIMENTS, *(e for e in EXPERIMENTS if e not in CLI_EXPERIMENTS)])
        a.at_least(self, "workers", 1, 4 * (os.cpu_count() or 1))
        a.at_least(self, "seed", 0)
        check_flags(self)
        a.at_least(self, "ray_model_cpus", 1)
        a.at_least(self, "ray_model_gpus", 0)
        if self.engine == "local" and (self.ray_model_cpus != 1 or self.ray_model_gpus != 0):
            raise a.ConfigError("--ray-model-cpus/--ray-model-gpus need --engine ray")

    @property
    def sizes(self) -> Sizes:
        return SIZES[self.size or ("smoke" if self.smoke else "full")]


# --- what the experiments need ------------------------------------------------------------

CLI_EXPERIMENTS = cli_names()  # what --only runs by default


def models_for(experiments: tuple[str, ...]) -> list[ModelPlan]:
    """The models of the given experiments (CLI names), each once, in order."""
    want: dict[str, ModelPlan] = {}
    for unit in expand_units(experiments):
        for p in EXPERIMENTS[unit].models():
            want.setdefault(p.name, p)
    return list(want.values())


def unit_seeds(cfg: Config, unit: str) -> list[int]:
    """The trial seeds of experiment `unit` (the same for each of its conditions)."""
    return EXPERIMENTS[unit].trial_seeds(cfg.sizes, cfg.seed)


def scene_problem(name: str) -> str | None:
    """None when scene `name` imports; else why not (the report shows it)."""
    from scenes import SCENES, scene_class

    try:
        scene_class(name)
    except Exception as exc:  # noqa: BLE001 - any import failure makes the experiment unavailable
        where = SCENES.get(name, "not registered")
        return f"scene {name!r} ({where}) does not import: {type(exc).__name__}: {exc}"
    return None


DEMO_SEED_BASE = 1_000_000  # demo seeds: DEMO_SEED_BASE + 10_000 * base seed + i, disjoint from trials


def dataset_jobs(name: str, sizes: Sizes, seed: int) -> list[Job]:
    """The demos of dataset `name` an evaluation with base seed `seed` collects."""
    return demo_jobs(name, sizes, DEMO_SEED_BASE + seed * 10_000)


MAX_DEMO_FAILURE = 0.1  # a dataset with more failed demos than this share is not used


def build_datasets(
    cfg: Config, names: set[str], log, engine: Engine | None = None
) -> tuple[dict[str, Path], dict[str, str], list[str]]:
    """Collect the missing demos of each dataset.

    Returns (paths of usable datasets, {dataset: why it is not usable}, notes for the report).
    A dataset is not usable when more than MAX_DEMO_FAILURE of its demos fail; fewer failures
    are kept as a note (the demos that did not fail are used).
    """
    from eval.collect import collect

    paths, problems, notes = {}, {}, []
    for name in sorted(names):
        folder = cfg.out / "data" / name
        jobs = dataset_jobs(name, cfg.sizes, cfg.seed)
        todo = [j for j in jobs if not (folder / f"{j.name}.h5").exists()]
        if todo:
            log(f"dataset {name}: collecting {len(todo)} of {len(jobs)} demos")
            results = collect(todo, folder, progress=cfg.progress, engine=engine or LocalEngine(cfg.workers))
            errors = [r for r in results if r.get("error")]
            if errors:
                first = errors[0]
                msg = (
                    f"dataset {name}: {len(errors)} of {len(jobs)} demos failed; first: "
                    f"{first['task']} {first.get('object') or ''} seed {first['seed']}: {first['error']}"
                )
                log(msg)
                if len(errors) > MAX_DEMO_FAILURE * len(jobs) or len(errors) == len(jobs):
                    problems[name] = msg
                    continue
                notes.append(msg + " (the others are used)")
            flags = [bool(r.get("success")) for r in results if not r.get("error")]
            if flags:
                notes.append(
                    f"dataset {name}: demonstrator success {sum(flags)}/{len(flags)} in the demos collected "
                    "this run (every demo is kept for training)"
                )
        paths[name] = folder
    return paths, problems, notes


def dataset_frames(folder: Path) -> int:
    """Frames of every episode in `folder` (its HDF5 files' /action lengths)."""
    import h5py

    total = 0
    for path in sorted(Path(folder).glob("*.h5")):
        with h5py.File(path, "r") as f:
            total += int(f["action"].shape[0])
    return total


def budget_epochs(preset: str, frames: int, budget: int | None, eval_fraction: float = 0.2):
    """(epochs, kl_anneal_epochs) for a set of `frames` under a budget of `budget` samples seen:
    the preset's epochs, or fewer when they would exceed it (at least 1), with the KL annealing
    shortened in the same ratio. (None, None) without a budget: the preset decides."""
    from crp.train import PRESETS

    if budget is None:
        return None, None
    p = PRESETS[preset]
    per_epoch = max(1.0, frames * (1.0 - eval_fraction))
    epochs = int(min(p.epochs, max(1, round(budget / per_epoch))))
    if epochs == p.epochs:
        return None, None
    return epochs, max(1, round(p.kl_anneal_epochs * epochs / p.epochs))


def train_config(cfg: Config, plan: ModelPlan, data: Path, out: Path):
    """The crp.train config of `plan` on the demos in `data`, written to `out`."""
    from crp.train import Config as TrainConfig

    s = cfg.sizes
    epochs, anneal = s.epochs, None
    if epochs is None:
        epochs, anneal = budget_epochs(s.train_preset, dataset_frames(data), s.train_samples)
    extra = {}
    if s.model_scale == "tiny":
        extra = dict(
            feature_dim=16, d_model=16, n_layers=1, n_heads=2, ff_dim=32, latent_dim=4, conv_channels=8
        )
    return TrainConfig(
        data=(data,),
        layout=plan.layout,
        out=out,
        preset=s.train_preset,
        epochs=epochs,
        kl_anneal_epochs=anneal,
        kl_weight=plan.kl_weight,
        horizon=plan.horizon,
        motion_eps=0.01 if plan.layout.startswith("policy") else None,
        intent_from=get_recipe(plan.dataset).intent_from,
        **(selection_train_args(s) if selects(cfg, plan) else {}),
        seed=cfg.seed,
        resume=(out / "train_state.pt").exists(),
        progress=cfg.progress,
        **extra,
    )


def selects(cfg: Config, plan: ModelPlan) -> bool:
    """Whether `plan`'s checkpoint is picked by validation rollouts (eval.selection): a policy, at a
    size that does."""
    return cfg.sizes.select_trials > 0 and get_recipe(plan.dataset).policy


def _train_one(args: tuple) -> tuple[str, str | None, str | None]:
    """Train one model (in a worker), then pick a policy's checkpoint by validation rollouts when
    `select` = (dataset, seeds) is given; returns (name, checkpoint to use, error)."""
    from crp.train import train

    name, train_cfg, select = args
    out = Path(train_cfg.out)
    # decided here rather than when planned: a training that Ray runs again after its node died
    # continues what the first attempt saved (a fresh start would find that run and refuse)
    train_cfg = dataclasses.replace(train_cfg, resume=(out / "train_state.pt").exists())
    t0 = time.perf_counter()
    try:
        result = train(train_cfg)
    except Exception as exc:  # noqa: BLE001 - the experiments using it are reported unavailable
        return name, None, f"model {name}: training failed: {type(exc).__name__}: {exc}"
    chosen = result.best_path
    if select is not None:
        try:
            chosen = select_checkpoint(out, *select, run=run_job)
        except Exception as exc:  # noqa: BLE001 - as above
            return name, None, f"model {name}: checkpoint selection failed: {type(exc).__name__}: {exc}"
    (out / "done").write_text(f"{time.perf_counter() - t0:.1f} s\n")
    return name, str(chosen), None


def build_models(
    cfg: Config, plans: list[ModelPlan], data: dict[str, Path], log, engine: Engine | None = None
) -> tuple[dict[str, Path], dict[str, str]]:
    """Train the models not yet done on `engine` (default: `workers` local processes), one torch
    thread each when parallel (on Ray: --ray-model-cpus threads, and --ray-model-gpus GPUs: CUDA).

    Returns (checkpoints by model name, {model: why it could not be trained}).
    """
    engine = engine or LocalEngine(cfg.workers)
    paths, problems, todo = {}, {}, []
    threads = cfg.ray_model_cpus if engine.remote else 1
    for plan in plans:
        if plan.dataset not in data:
            problems[plan.name] = f"model {plan.name}: its dataset {plan.dataset!r} is not available"
            continue
        out = cfg.out / "models" / plan.name
        selecting = selects(cfg, plan)
        if (out / "best.pt").exists() and (out / "done").exists():
            chosen = read_selection(out) if selecting else None
            if not selecting or chosen is not None:
                paths[plan.name] = out / (chosen["selected"] if chosen else "best.pt")
                continue
        train_cfg = train_config(cfg, plan, data[plan.dataset], out)
        if engine.parallel:
            train_cfg = dataclasses.replace(train_cfg, threads=threads, progress=False)
        if engine.remote and cfg.ray_model_gpus > 0:  # no silent CPU training on a GPU request
            train_cfg = dataclasses.replace(train_cfg, device="cuda")
        select = (plan.dataset, selection_seeds(cfg.seed, cfg.sizes.select_trials)) if selecting else None
        todo.append((plan, train_cfg, select))
    if not todo:
        return paths, problems
    log(f"models: training {len(todo)} ({', '.join(p.name for p, _, _ in todo)})")
    args = [(plan.name, tc, sel) for plan, tc, sel in todo]
    task = Task(_train_one, cpus=cfg.ray_model_cpus, gpus=cfg.ray_model_gpus)
    for name, best, error in engine.map_unordered(task, args):
        if error:
            problems[name] = error
            log(error)
        else:
            paths[name] = Path(best)
    return paths, problems


# --- episodes -------------------------------------------------------------------------------


def plan_episodes(cfg: Config, experiments: tuple[str, ...], models: dict[str, Path]) -> list[EpisodeJob]:
    """Every episode of the given experiments (CLI names; models: checkpoint path by model name)."""
    jobs: list[EpisodeJob] = []
    for unit in expand_units(experiments):
        jobs += EXPERIMENTS[unit].jobs(unit_seeds(cfg, unit), models)
    return jobs


def model_free_assist(mode: str, spec):
    """The assist of a teleop method without a model (eval.experiments.base.Method.current None),
    for the hand `spec`."""
    from teleop.assist import RETARGETING, Retargeting
    from teleop.current_guard import CURRENT_GUARD, CurrentGuard

    # mode name -> builder (HandSpec -> assist); a new heuristic goes here
    builders = {RETARGETING: lambda spec: Retargeting(), CURRENT_GUARD: CurrentGuard}
    if mode not in builders:
        raise EvalError(f"no model-free assist {mode!r}; model-free assists: {', '.join(builders)}")
    return builders[mode](spec)


_CACHE: dict = {}


def _scene(task: str, kwargs: tuple):
    from scenes import make_scene

    key = (task, kwargs)
    if key not in _CACHE:
        _CACHE[key] = make_scene(task, seed=0, **dict(kwargs))
    return _CACHE[key]


def _policy(checkpoint: str, spec, M: int):
    """A loaded CRPPolicy, cached per worker (run_episode resets it every episode)."""
    from crp.policy import CRPPolicy

    key = ("policy", checkpoint, spec.name, M)
    if key not in _CACHE:
        _CACHE[key] = CRPPolicy.load(checkpoint, hand_spec=spec, M=M)
    return _CACHE[key]


def run_job(job: EpisodeJob) -> dict:
    """Run one episode (in a worker); never raises: an error is part of the outcome."""
    from eval.policy_operator import PolicyOperator
    from eval.rollout import run_episode
    from scenes import make_operator
    from teleop.assist import CRPAssist

    out = {"key": job.key, "experiment": job.experiment, "task": job.task, "mode": job.mode}
    out.update(operator=job.operator or "policy", seed=job.seed, M=job.M)
    out.update(dict(job.labels))
    t0 = time.perf_counter()
    try:
        scene = _scene(job.task, job.scene_kwargs)
        if job.operator is None:  # a policy drives hand and wrist
            operator, assist = PolicyOperator(_policy(job.checkpoint, scene.hand.spec, job.M)), None
        else:
            operator = make_operator(job.operator, scene)
            if job.checkpoint is None:
                assist = model_free_assist(job.mode, scene.hand.spec)
            else:
                policy = _policy(job.checkpoint, scene.hand.spec, job.M)
                assist = CRPAssist(policy, name=job.mode, checkpoint=job.checkpoint)
        result = run_episode(scene, operator, assist, seed=job.seed)
        out.update(metrics=result["metrics"], duration_s=result["duration_s"], error=None)
    except Exception as exc:  # noqa: BLE001 - one failed episode must not end the evaluation
        out.update(metrics=None, error=f"{type(exc).__name__}: {exc}")
    out["wall_s"] = time.perf_counter() - t0
    return out


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _read_done(path: Path, log) -> dict[str, dict]:
    """Outcomes already in episodes.jsonl. A cut-off last line (a run killed mid-write) is dropped
    and its episode runs again; a broken line anywhere else is an error."""
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:
                log(f"episodes: dropping the cut-off last line of {path} (it runs again)")
                path.write_text("".join(x + "\n" for x in lines[:-1]))
                break
            raise EvalError(
                f"{path} line {i + 1} is not valid JSON ({exc}); fix or delete that line"
            ) from None
        done[rec["key"]] = rec
    return done


def run_episodes(cfg: Config, jobs: list[EpisodeJob], log, engine: Engine | None = None) -> list[dict]:
    """Run the jobs not yet in episodes.jsonl on `engine` (default: `workers` local processes);
    returns every outcome of these jobs."""
    from tqdm import tqdm

    path = cfg.out / "episodes.jsonl"
    done = _read_done(path, log)
    todo = [j for j in jobs if j.key not in done]
    log(f"episodes: {len(jobs) - len(todo)} done earlier, {len(todo)} to run")
    engine = engine or LocalEngine(cfg.workers)
    bar = tqdm(total=len(todo), desc="eval", unit="ep", disable=not cfg.progress)
    ok = failed = 0
    try:
        with path.open("a") as fh:
            for rec in engine.map_unordered(Task(run_job, setup=_init_worker), todo):
                done[rec["key"]] = rec
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                failed += bool(rec.get("error"))
                ok += not rec.get("error")
                bar.set_postfix(ok=ok, failed=failed, refresh=False)
                bar.update()
    except WorkerLost as exc:
        raise EvalError(
            f"an episode worker died ({exc}); {len(done)} outcomes are saved in {path}: "
            "rerun the same command to resume"
        ) from None
    finally:
        bar.close()
    return [done[j.key] for j in jobs]


def _check_resume(out: Path, identity: dict) -> None:
    """A folder holds one evaluation: resuming it with another size, seed or recipes version would
    mix them. A Sizes field added since the folder was made counts as equal at its default."""
    path = out / "eval_config.json"
    if path.exists():
        before = json.loads(path.read_text())
        now = json.loads(json.dumps(identity))
        defaults = {f.name: f.default for f in dataclasses.fields(Sizes)}
        for key, value in now.get("sizes", {}).items():
            if key not in before.get("sizes", {}) and value == defaults.get(key):
                before.setdefault("sizes", {})[key] = value
        if before.get("recipes_version", 1) != now.get("recipes_version"):
            raise EvalError(
                f"{out} holds an evaluation made with the dataset recipes of version "
                f"{before.get('recipes_version', 1)}; this code's are version {now.get('recipes_version')} "
                "(eval.datasets.RECIPES_VERSION: other demos, other models): use another --out"
            )
        if before != now:
            raise EvalError(
                f"{out} holds an evaluation with size {before.get('size')!r}, seed {before.get('seed')} "
                f"(sizes {before.get('sizes')}); this run asks for size {identity['size']!r}, seed "
                f"{identity['seed']}: use another --out or the same settings"
            )
    else:
        path.write_text(json.dumps(identity, indent=2))


class WallClock:
    """Wall time of every run into `out`, kept in OUT/wall_time.json while the run goes on.

    A resumed evaluation adds a segment; the file is rewritten after each stage and every
    `every` s from a background thread, so a run that is killed or stopped with the session
    keeps (to within `every` s) the time it spent. Layout:
    {"total_s": sum over segments, "segments": [{"started_utc", "seconds", "stages": {stage: s}}]}.
    """

    def __init__(self, out: Path, every: float = 30.0):
        import threading

        self.path = out / "wall_time.json"
        before = json.loads(self.path.read_text()) if self.path.exists() else {}
        self.segments = list(before.get("segments", []))
        if not self.segments and before.get("total_s"):  # a file from before segments were kept
            self.segments.append({"started_utc": None, "seconds": float(before["total_s"]), "stages": {}})
        started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self.mine = {"started_utc": started, "seconds": 0.0, "stages": {}}
        self.segments.append(self.mine)
        self.t0 = self.stage_t0 = time.perf_counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.save()
        self._thread = threading.Thread(target=self._tick, args=(every,), daemon=True, name="wall-clock")
        self._thread.start()

    def _tick(self, every: float) -> None:
        while not self._stop.wait(every):
            self.save()

    @property
    def this_run(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def total(self) -> float:
        return sum(float(seg["seconds"]) for seg in self.segments)

    def stage(self, name: str) -> None:
        """Close stage `name` (the time since the previous stage ended) and save."""
        now = time.perf_counter()
        with self._lock:
            self.mine["stages"][name] = self.mine["stages"].get(name, 0.0) + now - self.stage_t0
            self.stage_t0 = now
        self.save()

    def save(self) -> None:
        with self._lock:
            self.mine["seconds"] = self.this_run
            tmp = self.path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps({"total_s": self.total, "segments": self.segments}, indent=1))
            tmp.replace(self.path)

    def close(self) -> float:
        self._stop.set()
        self._thread.join()
        self.save()
        return self.total


def main(cfg: Config) -> int:
    experiments = cfg.only or CLI_EXPERIMENTS
    unknown = [e for e in experiments if e not in CLI_EXPERIMENTS and e not in EXPERIMENTS]
    if unknown:
        raise EvalError(
            f"unknown experiment(s) {unknown}; available: {', '.join(CLI_EXPERIMENTS)} "
            f"(or single ablations: {', '.join(groups()['ablations'])})"
        )
    cfg.out.mkdir(parents=True, exist_ok=True)
    log_path = cfg.out / "eval.log"

    def log(msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        print(line, flush=True)
        with log_path.open("a") as fh:
            fh.write(line + "\n")

    size = cfg.size or ("smoke" if cfg.smoke else "full")
    identity = {
        "size": size,
        "seed": cfg.seed,
        "sizes": asdict(cfg.sizes),
        "recipes_version": RECIPES_VERSION,
    }
    _check_resume(cfg.out, identity)
    log(f"eval size={size} experiments={','.join(experiments)} workers={cfg.workers} engine={cfg.engine}")
    with make_engine(cfg.engine, cfg.workers, cfg.ray_address) as engine:
        if engine.remote:  # workers elsewhere, in another folder: every path they get is absolute
            cfg = dataclasses.replace(cfg, out=cfg.out.resolve())
        engine.check_shared(cfg.out)
        clock = WallClock(cfg.out)
        try:
            return _run(cfg, experiments, size, clock, log, engine)
        finally:
            clock.close()


def _run(cfg: Config, experiments: tuple[str, ...], size: str, clock: WallClock, log, engine: Engine) -> int:
    from eval.report import write_report

    units = expand_units(tuple(experiments))
    unavailable: dict[str, str] = {}
    for unit in units:
        for scene in EXPERIMENTS[unit].scenes:
            problem = scene_problem(scene)
            if problem:
                unavailable.setdefault(unit, problem)
    for unit, why in unavailable.items():
        log(f"{unit}: not available: {why}")
    # experiments measured directly (calibration: a regression fit, no episodes); the report takes
    # their measurement as its `calibration` argument
    calibration = None
    for unit in units:
        if EXPERIMENTS[unit].measured:
            calibration = EXPERIMENTS[unit].measure(cfg.out / unit, cfg.sizes, cfg.seed, log)
    clock.stage("calibration")  # the measured experiments' stage (its name in wall_time.json)
    live = [u for u in units if u not in unavailable and not EXPERIMENTS[u].measured]
    plans = models_for(tuple(live))
    data, data_problems, notes = build_datasets(cfg, {p.dataset for p in plans}, log, engine)
    clock.stage("datasets")
    models, model_problems = build_models(cfg, plans, data, log, engine)
    clock.stage("models")
    for unit in live:
        for plan in EXPERIMENTS[unit].models():
            why = data_problems.get(plan.dataset) or model_problems.get(plan.name)
            if why:
                unavailable.setdefault(unit, why)
    live = [u for u in live if u not in unavailable]
    jobs = plan_episodes(cfg, tuple(live), models)
    outcomes = run_episodes(cfg, jobs, log, engine)
    clock.stage("episodes")
    this_run = clock.this_run
    meta = {
        "size": size,
        "sizes": asdict(cfg.sizes),
        "experiments": list(experiments),
        "units": list(units),
        "unavailable": unavailable,
        "notes": notes,
        "seed": cfg.seed,
        "seeds": {u: unit_seeds(cfg, u) for u in units if EXPERIMENTS[u].trials is not None},
        "dataset_seeds": {
            name: [j.seed for j in dataset_jobs(name, cfg.sizes, cfg.seed)] for name in sorted(data)
        },
        "models": {k: str(v) for k, v in models.items()},
        "selection": {
            k: sel for k, v in models.items() if (sel := read_selection(Path(v).parent)) is not None
        },
        "workers": cfg.workers,
        "engine": cfg.engine,
        "wall_s_this_run": this_run,
        "wall_s_total": clock.total,
        "wall_segments": clock.segments,
        "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_report(cfg.out, outcomes, calibration, meta)
    errors = [o for o in outcomes if o.get("error")]
    log(
        f"report: {cfg.out / 'report.md'} ({len(outcomes)} episodes, {len(errors)} errors, "
        f"{len(unavailable)} unit(s) not available, {this_run:.0f} s)"
    )
    return 0


__all__ = [
    "CLI_EXPERIMENTS",
    "SIZES",
    "Config",
    "EpisodeJob",
    "EvalError",
    "main",
    "models_for",
    "plan_episodes",
    "run_episodes",
    "run_job",
]
