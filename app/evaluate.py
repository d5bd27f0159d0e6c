"""`cat-studio eval`: the paper's experiments reproduced in simulation.

Every stage is cached under `--out`, so a stopped run resumes where it stopped:

1. datasets  scripted-demonstrator demos (`app.collect`)     -> OUT/data/<dataset>/*.h5
2. models    `crp.train` on them                             -> OUT/models/<model>/best.pt
3. episodes  evaluation operators or policies over the scenes,
             in worker processes                             -> OUT/episodes.jsonl (one line each)
4. report    tables beside the paper's figures               -> OUT/report.md, OUT/results.json,
                                                                OUT/plots/*.png

Every episode is keyed by (experiment, condition, seed); its seed fixes the
scene and the operator, so any line of episodes.jsonl can be re-run alone.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from hands.errors import CatStudioError


class EvalError(CatStudioError):
    """An evaluation stage failed; the message names the stage and the cause."""


@dataclass(frozen=True)
class Sizes:
    """How many demos, trials and epochs each experiment gets."""

    grasp_per_object: int  # demos per object of the grasp set (paper: 50)
    free_space: int  # free-space demos (paper: 50)
    wipe_demos: int  # paper: 100
    bottle_demos: int  # paper: 100
    card_demos: int  # paper: 150
    cup_trials: int  # per operator x mode (paper: 15)
    wipe_trials: int  # per operator x mode (paper: 15)
    bottle_trials: int  # per load x policy (paper: 12)
    card_trials: int  # per policy (paper: 52)
    ablation_trials: int  # per setting (paper: 10)
    train_preset: str = "quick"
    epochs: int | None = None  # None: the preset's
    model_scale: Literal["paper", "tiny"] = "paper"
    calibration_trials: int | None = None  # per finger; None: calibrate's default


SIZES: dict[str, Sizes] = {
    "full": Sizes(50, 50, 100, 100, 150, 15, 15, 12, 52, 10),
    "smoke": Sizes(1, 2, 6, 6, 6, 2, 2, 1, 4, 1, epochs=3, calibration_trials=4),
    # the test suite's size: every code path, minimal compute
    "tiny": Sizes(1, 1, 2, 2, 2, 1, 1, 1, 1, 1, epochs=1, model_scale="tiny", calibration_trials=2),
}

EXPERIMENTS = ("calibration", "cup_stack", "board_wipe", "bottle_hold", "card_pick", "ablations")
LOADS_G = (0, 150, 250, 350)
AGG_M = (1, 2, 3, 4)
KL_WEIGHTS = (0.0, 1e-6, 1e-5, 1e-4)
HORIZONS = (8, 10, 12, 16)
TRAIN_LOAD_G = 250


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
    """experiments to run (default: all): calibration cup_stack board_wipe bottle_hold card_pick ablations"""
    workers: int = 2
    """worker processes for collection and episodes"""
    seed: int = 0
    """base seed: dataset, training and trial seeds derive from it"""
    progress: bool = True

    @property
    def sizes(self) -> Sizes:
        return SIZES[self.size or ("smoke" if self.smoke else "full")]


# --- what to build: datasets and models -------------------------------------------------------


@dataclass(frozen=True)
class ModelPlan:
    name: str
    dataset: str
    layout: str
    kl_weight: float = 1e-5
    horizon: int = 10


def _models_for(experiments: tuple[str, ...]) -> list[ModelPlan]:
    want: dict[str, ModelPlan] = {}

    def add(*plans: ModelPlan) -> None:
        for p in plans:
            want.setdefault(p.name, p)

    grasp = (
        ModelPlan("grasp_current", "grasp", "teleop"),
        ModelPlan("grasp_no_current", "grasp", "teleop_no_current"),
    )
    bottle = (
        ModelPlan("bottle_current", "bottle", "policy"),
        ModelPlan("bottle_no_current", "bottle", "policy_no_current"),
    )
    if "cup_stack" in experiments:
        add(*grasp)
    if "board_wipe" in experiments:
        add(
            ModelPlan("wipe_current", "wipe", "teleop"),
            ModelPlan("wipe_no_current", "wipe", "teleop_no_current"),
        )
    if "bottle_hold" in experiments:
        add(*bottle)
    if "card_pick" in experiments:
        add(
            ModelPlan("card_current", "card", "policy"),
            ModelPlan("card_no_current", "card", "policy_no_current"),
        )
    if "ablations" in experiments:
        add(grasp[0], bottle[0])
        for kl in KL_WEIGHTS:
            if kl != 1e-5:
                add(ModelPlan(f"grasp_current_kl{kl:g}", "grasp", "teleop", kl_weight=kl))
                add(ModelPlan(f"bottle_current_kl{kl:g}", "bottle", "policy", kl_weight=kl))
        for h in HORIZONS:
            if h != 10:
                add(ModelPlan(f"grasp_current_h{h}", "grasp", "teleop", horizon=h))
    return list(want.values())


def kl_model(task: str, kl: float) -> str:
    return f"{task}_current" if kl == 1e-5 else f"{task}_current_kl{kl:g}"


def horizon_model(h: int) -> str:
    return "grasp_current" if h == 10 else f"grasp_current_h{h}"


def _dataset_jobs(name: str, sizes: Sizes, seed: int):
    """The collect jobs of dataset `name` (deterministic seeds, disjoint from the trial seeds)."""
    from app.collect import Job
    from scenes import SCENES

    base = 1_000_000 + seed * 10_000
    plan: list[tuple[str, str | None, int]]
    if name == "grasp":
        from scenes.objects import OBJECTS

        plan = [("grasp", obj, sizes.grasp_per_object) for obj in OBJECTS]
        plan.append(("free_space", None, sizes.free_space))
    elif name == "wipe":
        plan = [("board_wipe", None, sizes.wipe_demos)]
    elif name == "bottle":
        plan = [("bottle_hold", None, sizes.bottle_demos)]
    elif name == "card":
        plan = [("card_pick", None, sizes.card_demos)]
    else:
        raise EvalError(f"unknown dataset {name!r}")
    jobs, s = [], base
    for task, obj, count in plan:
        for _ in range(count):
            jobs.append(
                Job(task=task, object=obj, seed=s, scene_target=SCENES[task], operator="demonstrator")
            )
            s += 1
    return jobs


def build_datasets(cfg: Config, names: set[str], log) -> dict[str, Path]:
    from app.collect import collect

    paths = {}
    for name in sorted(names):
        folder = cfg.out / "data" / name
        jobs = _dataset_jobs(name, cfg.sizes, cfg.seed)
        todo = [j for j in jobs if not (folder / f"{j.name}.h5").exists()]
        if todo:
            log(f"dataset {name}: collecting {len(todo)} of {len(jobs)} demos")
            results = collect(todo, folder, workers=cfg.workers, progress=cfg.progress)
            errors = [r for r in results if r.get("error")]
            if errors:
                raise EvalError(
                    f"dataset {name}: {len(errors)} of {len(todo)} demos failed; first: "
                    f"{errors[0]['task']} seed {errors[0]['seed']}: {errors[0]['error']}"
                )
        paths[name] = folder
    return paths


def _train_config(cfg: Config, plan: ModelPlan, data: Path, out: Path):
    from crp.train import Config as TrainConfig

    s = cfg.sizes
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
        epochs=s.epochs,
        kl_weight=plan.kl_weight,
        horizon=plan.horizon,
        motion_eps=0.01 if plan.layout.startswith("policy") else None,
        seed=cfg.seed,
        resume=(out / "train_state.pt").exists(),
        progress=cfg.progress,
        **extra,
    )


def build_models(cfg: Config, plans: list[ModelPlan], data: dict[str, Path], log) -> dict[str, Path]:
    from crp.train import train

    paths = {}
    for plan in plans:
        out = cfg.out / "models" / plan.name
        best = out / "best.pt"
        if not (best.exists() and (out / "done").exists()):
            log(f"model {plan.name}: training ({plan.layout}, kl {plan.kl_weight:g}, H {plan.horizon})")
            t0 = time.perf_counter()
            result = train(_train_config(cfg, plan, data[plan.dataset], out))
            best = Path(result.best_path)
            (out / "done").write_text(f"{time.perf_counter() - t0:.1f} s\n")
        paths[plan.name] = best
    return paths


# --- episodes -------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeJob:
    """One evaluation episode. `operator` None means a policy drives hand and wrist."""

    experiment: str
    task: str
    mode: str  # assist mode (teleop) or policy name
    seed: int
    operator: str | None = None
    checkpoint: str | None = None
    M: int = 3
    scene_kwargs: tuple[tuple[str, object], ...] = ()
    labels: tuple[tuple[str, object], ...] = ()  # extra grouping keys: load_g, M, kl, H

    @property
    def key(self) -> str:
        parts = [self.experiment, self.task, self.mode, self.operator or "policy"]
        parts += [f"{k}={v}" for k, v in self.labels]
        return "/".join(parts + [f"seed={self.seed}"])


def _seeds(cfg: Config, experiment: str, n: int) -> list[int]:
    """Trial seeds: the same seeds for every condition of an experiment (paired comparison)."""
    offset = {name: i * 100_000 for i, name in enumerate(EXPERIMENTS)}[experiment]
    return [offset + cfg.seed * 1000 + i for i in range(n)]


def plan_episodes(cfg: Config, experiments: tuple[str, ...], models: dict[str, Path]) -> list[EpisodeJob]:
    from app.paper_figures import MODES, OPERATORS

    s = cfg.sizes
    jobs: list[EpisodeJob] = []
    teleop = {
        "cup_stack": ("grasp", s.cup_trials),
        "board_wipe": ("wipe", s.wipe_trials),
    }
    for task, (prefix, n) in teleop.items():
        if task not in experiments:
            continue
        ckpt = {
            "Retargeting": None,
            "CRP w/o current": str(models[f"{prefix}_no_current"]),
            "CRP w/ current": str(models[f"{prefix}_current"]),
        }
        for op in OPERATORS:
            for mode in MODES:
                for seed in _seeds(cfg, task, n):
                    jobs.append(EpisodeJob(task, task, mode, seed, operator=op, checkpoint=ckpt[mode]))
    policies = {"w/o current": "no_current", "w/ current": "current"}
    if "bottle_hold" in experiments:
        for load in LOADS_G:
            for pol, suffix in policies.items():
                for seed in _seeds(cfg, "bottle_hold", s.bottle_trials):
                    jobs.append(
                        EpisodeJob(
                            "bottle_hold",
                            "bottle_hold",
                            pol,
                            seed,
                            checkpoint=str(models[f"bottle_{suffix}"]),
                            scene_kwargs=(("load_g", load), ("random_rate", True)),
                            labels=(("load_g", load),),
                        )
                    )
    if "card_pick" in experiments:
        for pol, suffix in policies.items():
            for seed in _seeds(cfg, "card_pick", s.card_trials):
                jobs.append(
                    EpisodeJob("card_pick", "card_pick", pol, seed, checkpoint=str(models[f"card_{suffix}"]))
                )
    if "ablations" in experiments:
        seeds = _seeds(cfg, "ablations", s.ablation_trials)
        for m in AGG_M:
            for seed in seeds:
                jobs.append(
                    EpisodeJob(
                        "agg",
                        "bottle_hold",
                        "w/ current",
                        seed,
                        checkpoint=str(models["bottle_current"]),
                        M=m,
                        scene_kwargs=(("load_g", TRAIN_LOAD_G), ("random_rate", False)),
                        labels=(("M", m),),
                    )
                )
        for kl in KL_WEIGHTS:
            for seed in seeds:
                jobs.append(
                    EpisodeJob(
                        "kl_teleop",
                        "grasp",
                        "CRP w/ current",
                        seed,
                        operator="skilled",
                        checkpoint=str(models[kl_model("grasp", kl)]),
                        scene_kwargs=(("object_name", "foam_cup"),),
                        labels=(("kl", kl),),
                    )
                )
                jobs.append(
                    EpisodeJob(
                        "kl_policy",
                        "bottle_hold",
                        "w/ current",
                        seed,
                        checkpoint=str(models[kl_model("bottle", kl)]),
                        scene_kwargs=(("load_g", 0), ("random_rate", False)),
                        labels=(("kl", kl),),
                    )
                )
        for h in HORIZONS:
            for seed in seeds:
                jobs.append(
                    EpisodeJob(
                        "horizon",
                        "grasp",
                        "CRP w/ current",
                        seed,
                        operator="skilled",
                        checkpoint=str(models[horizon_model(h)]),
                        scene_kwargs=(("object_name", "foam_cup"),),
                        labels=(("H", h),),
                    )
                )
    return jobs


_CACHE: dict = {}


def _scene(task: str, kwargs: tuple):
    from scenes import make_scene

    key = (task, kwargs)
    if key not in _CACHE:
        _CACHE[key] = make_scene(task, seed=0, **dict(kwargs))
    return _CACHE[key]


def run_job(job: EpisodeJob) -> dict:
    """Run one episode (in a worker); never raises: an error is part of the outcome."""
    from app.assist import Retargeting, load_crp_assist
    from app.policy_operator import PolicyOperator
    from app.rollout import run_episode
    from crp.policy import CRPPolicy
    from scenes import make_operator

    out = {"key": job.key, "experiment": job.experiment, "task": job.task, "mode": job.mode}
    out.update(operator=job.operator or "policy", seed=job.seed, **dict(job.labels))
    t0 = time.perf_counter()
    try:
        scene = _scene(job.task, job.scene_kwargs)
        if job.operator is None:  # a policy drives hand and wrist
            policy = CRPPolicy.load(job.checkpoint, hand_spec=scene.hand.spec, M=job.M)
            operator, assist = PolicyOperator(policy), None
        else:
            operator = make_operator(job.operator, scene)
            if job.checkpoint is None:
                assist = Retargeting()
            else:
                assist = load_crp_assist(job.checkpoint, job.mode, spec=scene.hand.spec)
                assist.policy.M = job.M
        result = run_episode(scene, operator, assist, seed=job.seed)
        out.update(metrics=result["metrics"], duration_s=result["duration_s"], error=None)
    except Exception as exc:  # noqa: BLE001 - one failed episode must not end the evaluation
        out.update(metrics=None, error=f"{type(exc).__name__}: {exc}")
    out["wall_s"] = time.perf_counter() - t0
    return out


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def run_episodes(cfg: Config, jobs: list[EpisodeJob], log) -> list[dict]:
    """Run the jobs not yet in episodes.jsonl; returns every outcome of these jobs."""
    from tqdm import tqdm

    path = cfg.out / "episodes.jsonl"
    done: dict[str, dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                done[rec["key"]] = rec
    todo = [j for j in jobs if j.key not in done]
    log(f"episodes: {len(jobs) - len(todo)} done earlier, {len(todo)} to run")
    bar = tqdm(total=len(todo), desc="eval", unit="ep", disable=not cfg.progress)
    with path.open("a") as fh:

        def keep(rec: dict) -> None:
            done[rec["key"]] = rec
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            bar.update()

        if cfg.workers <= 1:
            _init_worker()
            for job in todo:
                keep(run_job(job))
        else:
            with mp.get_context("spawn").Pool(cfg.workers, initializer=_init_worker) as pool:
                for rec in pool.imap_unordered(run_job, todo):
                    keep(rec)
    bar.close()
    return [done[j.key] for j in jobs]


def run_calibration(cfg: Config, log) -> dict:
    from hands.calibrate import Config as CalConfig
    from hands.calibrate import calibrate

    results = {}
    for hand in ("leap", "dex3"):
        path = cfg.out / "calibration" / hand / "calibration.json"
        if path.exists():
            results[hand] = json.loads(path.read_text())
            continue
        log(f"calibration: {hand}")
        kw = {"trials_per_finger": cfg.sizes.calibration_trials} if cfg.sizes.calibration_trials else {}
        cal_cfg = CalConfig(hand=hand, out=path.parent, seed=cfg.seed, **kw)
        report, arrays = calibrate(cal_cfg)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2))
        results[hand] = report
    return results


def main(cfg: Config) -> int:
    from app.eval_report import write_report

    experiments = cfg.only or EXPERIMENTS
    unknown = [e for e in experiments if e not in EXPERIMENTS]
    if unknown:
        raise EvalError(f"unknown experiment(s) {unknown}; available: {', '.join(EXPERIMENTS)}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log_path = cfg.out / "eval.log"

    def log(msg: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        print(line, flush=True)
        with log_path.open("a") as fh:
            fh.write(line + "\n")

    log(f"eval size={cfg.size or ('smoke' if cfg.smoke else 'full')} experiments={','.join(experiments)}")
    calibration = run_calibration(cfg, log) if "calibration" in experiments else None
    plans = _models_for(tuple(experiments))
    data = build_datasets(cfg, {p.dataset for p in plans}, log)
    models = build_models(cfg, plans, data, log)
    jobs = plan_episodes(cfg, tuple(experiments), models)
    outcomes = run_episodes(cfg, jobs, log)
    meta = {
        "size": cfg.size or ("smoke" if cfg.smoke else "full"),
        "sizes": asdict(cfg.sizes),
        "experiments": list(experiments),
        "seed": cfg.seed,
        "models": {k: str(v) for k, v in models.items()},
        "wall_s_this_run": time.perf_counter() - t0,
    }
    write_report(cfg.out, outcomes, calibration, meta)
    errors = [o for o in outcomes if o.get("error")]
    log(f"report: {cfg.out / 'report.md'} ({len(outcomes)} episodes, {len(errors)} errors)")
    return 0


__all__ = ["EXPERIMENTS", "SIZES", "Config", "EpisodeJob", "EvalError", "main", "plan_episodes", "run_job"]
