"""`cmaskill reproduce`: the study end to end on the tool's default recipe, with a report people can read.

collect -> train the whole-trajectory base -> attend -> segment -> train the flat policy on to the total
budget, and train-skills from the base (expert labels, unsupervised labels, and attention-selected
modalities when the selection rule drops any), beside them a modality-dropout copy of the base trained
for the same extra steps -> importance (which modalities each skill needs, measured by masking them in
that copy) -> skills fed only the modalities importance keeps -> rollouts on the same unseen seeds ->
report.md + report.html. The `cpu` budget trains the arms after the base side by side, one thread each.

Both arms get the same total budget: the flat policy is the base trained on to the total, and each
hierarchy's skills start from the base and share the remaining steps (``train-skills --init-from``).
Every other setting is the commands' own default, so the study measures the recipe the README gives.

Each stage records its outputs and summary in ``<out>/study.json`` when it finishes; ``--resume`` skips
finished stages and lets an interrupted one continue through its own resume mechanism (collect, train
and train-skills each resume). Budgets: ``smoke`` (every stage at toy size, for tests), ``cpu`` (the
default: the `cpu` preset on a 2-core laptop), ``paper`` (the paper's network sizes, for a GPU machine).
"""

from __future__ import annotations

import dataclasses
import html
import json
import multiprocessing
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import markdown
import numpy
import pybullet

import cmaskill
from cmaskill.attention import AttendConfig, run_attend
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.episodes import die_with_parent
from cmaskill.errors import UserError
from cmaskill.importance import ImportanceConfig, run_importance
from cmaskill.options import helped
from cmaskill.rollout import UNSEEN_SEED_BASE, PolicySpec, RolloutConfig, run_rollout
from cmaskill.skills.config import SelectorConfig, TrainSkillsConfig
from cmaskill.train_config import TrainConfig, preset_steps
from cmaskill_sim import names

STATE_FILE = "study.json"
# the stage list below; a study folder made by another recipe cannot be resumed by this one
RECIPE = "pretrained-skills-v1"

# Tiny networks for the smoke budget (same structure, fewer channels).
_SMOKE_POLICY = {"down_dims": [16, 32, 64], "token_dim": 32, "conv_width": 8, "step_embed_dim": 16}


@dataclass(frozen=True)
class StudyBudget:
    """Sizes of one study budget; every other setting is the commands' default."""

    demos: int  # expert demos collected
    image_size: int  # camera side (px)
    preset: str  # `cmaskill train` preset
    base_steps: int | None  # the whole-trajectory base both arms start from (None = the preset's)
    extra_steps: int | None  # steps each arm trains beyond the base (None = half the base's)
    policy: dict[str, Any] = field(default_factory=dict)  # PolicyConfig overrides
    train_options: dict[str, Any] = field(default_factory=dict)  # further TrainConfig fields (all runs)
    rollout_workers: int | None = None  # None = the study's --workers
    batch_size: int | None = None  # None = the preset's
    episodes: int = 100  # rollout episodes per policy, the same seeds for every policy
    rollout_max_steps: int | None = None  # None = the env's 700
    tsne_points: int = 1500
    selector_epochs: int = 30
    select_ks: tuple[int, ...] = tuple(range(2, 13))
    # train the flat arm and the hierarchies' skills side by side, one process and one thread each: on a
    # 2-core CPU single-thread trainings make more steps per second together than one on two threads
    concurrent_arms: bool = False
    # torch threads of the base and flat trainings (None = torch's default): one thread keeps its speed
    # when anything else runs on the machine, where two threads wait on each other (docs/results, q9)
    train_threads: int | None = None


BUDGETS: dict[str, StudyBudget] = {
    # CI-sized: every stage runs, numbers mean nothing.
    "smoke": StudyBudget(
        demos=4,
        image_size=32,
        preset="cpu",
        base_steps=20,
        extra_steps=30,  # 5 per skill: a resumed skill can restart from a checkpoint part-way
        policy=_SMOKE_POLICY,
        # checkpoints part-way (not only at the end), so that a resumed smoke study resumes mid-run
        train_options={"val_items": 16, "mse_items": 4, "eval_every": 0, "checkpoint_every": 3},
        rollout_workers=1,  # two 40-step episodes: a worker pool's start-up would cost more than them
        batch_size=8,
        episodes=2,
        rollout_max_steps=40,
        tsne_points=0,
        selector_epochs=2,
        select_ks=(2, 3, 4),
    ),
    # The default: the `cpu` preset's model on 50 demos, a base of 8 000 steps, then half as many again
    # per arm. The hand recipe's 22 000 + 11 000 steps take about 5 h on the slowest 2-core machine
    # measured; this scale keeps the recipe's proportions and the whole study within about 3 h there.
    "cpu": StudyBudget(
        demos=50,
        image_size=96,
        preset="cpu",
        base_steps=8000,
        extra_steps=None,
        concurrent_arms=True,
        train_threads=1,
    ),
    # The paper's network sizes and 1.2 M steps per arm (800 k base + 400 k): weeks on a CPU; use a GPU.
    "paper": StudyBudget(demos=50, image_size=96, preset="paper", base_steps=800_000, extra_steps=400_000),
}

MIN_BASE_STEPS = 12  # half of it again per arm leaves every one of six skills a step

# The hierarchies the study trains: (labels, skill modalities); a selected one is trained only when its
# rule drops a modality somewhere (else it is the expert-label hierarchy).
HIERARCHIES: dict[str, tuple[str, str]] = {
    "expert": ("expert", "all"),
    "unsupervised": ("segments", "all"),
    "attention": ("expert", "attention"),
    "importance": ("expert", "importance"),
}
# Modality dropout of the copy of the base whose masked losses measure importance: the value measured
# (docs/results, "Modality dropout"); it costs that copy closed-loop success, so no arm that is rolled
# out is trained with it.
IMPORTANCE_DROPOUT = 0.25


@dataclass
class StudyConfig:
    """Settings of one `cmaskill reproduce` run."""

    budget: str = helped("cpu", help="smoke (minutes), cpu (default, hours on a laptop) or paper (GPU).")
    out: str = helped("study", help="Study folder: data, runs, analysis, figures, report.md/.html.")
    resume: bool = helped(
        False,
        help="Continue a study in OUT: finished stages are skipped, an interrupted training continues bit for bit.",
    )
    seed: int = helped(0, help="Collect seed (rollouts use unseen seeds from 100000 + SEED).")
    workers: int | str = helped("auto", help="Collect/rollout worker processes ('auto' = CPU count).")
    device: str = helped("auto", help="Torch device for training: auto, cpu or cuda.")
    randomness: str = helped("low", help="Initial-state randomness: low or med.")
    base_steps: int | None = helped(
        None,
        help="Steps of the base run both arms start from; each arm then trains half as many again "
        "(default: the budget's, cpu 8 000; the hand-run recipe whose hierarchy led used 22 000).",
    )

    def __post_init__(self) -> None:
        if self.budget not in BUDGETS:
            raise UserError(f"budget {self.budget!r} is unknown; choose one of {', '.join(BUDGETS)}")
        if self.base_steps is not None and self.base_steps < MIN_BASE_STEPS:
            raise UserError(
                f"--base-steps {self.base_steps} is too small: each arm trains half as many again, split "
                f"over six skills; give at least {MIN_BASE_STEPS}"
            )
        if self.randomness not in names.RANDOMNESS_LEVELS:
            raise UserError(
                f"randomness must be one of {', '.join(names.RANDOMNESS_LEVELS)}, got {self.randomness!r}"
            )

    @property
    def sizes(self) -> StudyBudget:
        if self.base_steps is None:
            return BUDGETS[self.budget]
        return dataclasses.replace(BUDGETS[self.budget], base_steps=self.base_steps, extra_steps=None)

    def resolved_workers(self) -> int:
        return (os.cpu_count() or 1) if self.workers == "auto" else int(self.workers)


@dataclass
class Study:
    """Paths of one study folder and its record of finished stages."""

    config: StudyConfig
    root: Path
    state: dict[str, Any]
    threads: int | None = None  # torch threads of the trainings (None = torch's default)

    @property
    def data(self) -> Path:
        return self.root / "data" / "one_leg.h5"

    @property
    def base(self) -> Path:
        return self.root / "runs" / "base"

    @property
    def flat(self) -> Path:
        return self.root / "runs" / "flat"

    @property
    def attention(self) -> Path:
        return self.root / "analysis" / "attention.h5"

    @property
    def segments(self) -> Path:
        return self.root / "analysis" / "segments.h5"

    @property
    def dropout(self) -> Path:
        return self.root / "runs" / "dropout"

    @property
    def importance(self) -> Path:
        return self.root / "analysis" / "importance.json"

    def skills(self, variant: str) -> Path:
        return self.root / "runs" / f"skills_{variant}"

    def rollout_json(self, name: str) -> Path:
        return self.root / "rollouts" / f"{name}.json"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    def base_steps(self) -> int:
        b = self.config.sizes
        return b.base_steps if b.base_steps is not None else preset_steps(b.preset)

    def extra_steps(self) -> int:
        """Steps every arm trains after the base."""
        extra = self.config.sizes.extra_steps
        return extra if extra is not None else self.base_steps() // 2

    def total_steps(self) -> int:
        """Steps per arm: the base's plus the extra steps."""
        return self.base_steps() + self.extra_steps()

    def save(self) -> None:
        tmp = self.root / (STATE_FILE + ".tmp")
        # paths relative to the study folder, so the record stays true when the folder moves
        tmp.write_text(json.dumps(_relative(self.state, self.root), indent=2, default=str))
        tmp.replace(self.root / STATE_FILE)


def _skipped(reason: str, **extra: Any) -> dict[str, Any]:
    return {"skipped": True, "reason": reason, **extra}


def is_skipped(stage: dict[str, Any] | None) -> bool:
    return bool(stage and stage.get("summary", {}).get("skipped"))


# ---- stages ---------------------------------------------------------------------------------------
def _collect(s: Study) -> dict[str, Any]:
    b = s.config.sizes
    s.data.parent.mkdir(parents=True, exist_ok=True)
    summary = collect(
        CollectConfig(
            n=b.demos,
            out=str(s.data),
            seed=s.config.seed,
            randomness=s.config.randomness,
            workers=s.config.workers,
            image_size=b.image_size,
            resume=s.data.exists(),
        )
    )
    if not summary["complete"]:
        raise UserError(
            f"collect stopped with {summary['successful_demos']}/{b.demos} demos; re-run with --resume"
        )
    return summary


def _train_config(s: Study, out: Path, steps: int) -> TrainConfig:
    b = s.config.sizes
    return TrainConfig(
        data=str(s.data),
        modalities="all",
        preset=b.preset,
        steps=steps,
        batch_size=b.batch_size,
        device=s.config.device,
        seed=s.config.seed,
        out=str(out),
        resume=out.exists(),
        policy=dict(b.policy),
        threads=s.threads or b.train_threads,
        **b.train_options,
    )


def _train_base(s: Study) -> dict[str, Any]:
    from cmaskill.train import train  # torch: loaded only when a training stage runs

    return train(_train_config(s, s.base, s.base_steps())).to_dict()


def _train_flat(s: Study) -> dict[str, Any]:
    """The flat arm: the base run trained on to the total budget (its checkpoint copied, then resumed,
    so the learning-rate schedule is stretched to the total as `train --steps TOTAL --resume` does)."""
    from cmaskill.train import train  # torch: loaded only when a training stage runs

    if not s.flat.exists():
        tmp = s.flat.with_name(s.flat.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        shutil.copytree(s.base / "checkpoint", tmp / "checkpoint")
        shutil.copy2(s.base / "metrics.csv", tmp / "metrics.csv")
        tmp.rename(s.flat)
    return train(_train_config(s, s.flat, s.total_steps())).to_dict()


def _train_dropout(s: Study) -> dict[str, Any]:
    """The base trained on for the arms' extra steps with modality dropout, at the rate the skills
    continue at: the policy whose masked losses say which modalities each skill needs."""
    from cmaskill.skills.train_skills import continuing_lr  # torch: loaded only when a training stage runs
    from cmaskill.train import train

    extra = s.extra_steps()
    cfg = dataclasses.replace(
        _train_config(s, s.dropout, extra),
        init_from=str(s.base),
        lr=continuing_lr(str(s.base), s.base_steps(), extra),
        modality_dropout=IMPORTANCE_DROPOUT,
    )
    return train(cfg).to_dict()


def _importance(s: Study) -> dict[str, Any]:
    doc = run_importance(
        ImportanceConfig(
            policy=str(s.dropout),
            data=str(s.data),
            labels="expert",
            json_path=str(s.importance),
            figures=str(s.figures / "importance"),
            seed=s.config.seed,
        ),
        progress=False,
    )
    return {
        "json": str(s.importance),
        "files": doc["files"],
        "seconds": doc["settings"]["seconds"],
        "windows": doc["windows"],
    }


def _attend(s: Study) -> dict[str, Any]:
    res = run_attend(
        AttendConfig(
            policy=str(s.base),
            data=str(s.data),
            demos="all",
            out=str(s.attention),
            figures=str(s.figures / "attention"),
        )
    )
    return res.to_dict()


def _segment(s: Study) -> dict[str, Any]:
    from cmaskill.segment.run import SegmentConfig, segment  # scikit-learn: slow to import

    b = s.config.sizes
    res = segment(
        SegmentConfig(
            attention=str(s.attention),
            k=len(names.PRIMITIVES),
            out=str(s.segments),
            figures=str(s.figures / "segment"),
            data=str(s.data),
            tsne_points=b.tsne_points,
            select_ks=b.select_ks,
        )
    )
    return {k: v for k, v in asdict(res).items() if k != "rows"} | {"rows": res.rows}


def _skills_config(s: Study, variant: str) -> TrainSkillsConfig:
    b = s.config.sizes
    labels, modalities = HIERARCHIES[variant]
    out = s.skills(variant)
    return TrainSkillsConfig(
        data=str(s.data),
        labels="expert" if labels == "expert" else str(s.segments),
        total_steps=None,  # = the flat arm's steps minus the base's: equal total budget
        modalities=modalities,
        attention=str(s.attention),
        importance=str(s.importance) if modalities == "importance" else None,
        baseline=str(s.flat),
        init_from=str(s.base),
        out=str(out),
        preset=b.preset,
        batch_size=b.batch_size,
        device=s.config.device,
        seed=s.config.seed,
        train_options={
            **b.train_options,
            **({"policy": dict(b.policy)} if b.policy else {}),
            **({"threads": s.threads} if s.threads else {}),
        },
        selector=SelectorConfig(epochs=b.selector_epochs),
        resume=out.exists(),
    )


def _skills_config_without_flat(s: Study, variant: str) -> TrainSkillsConfig:
    """A hierarchy's train-skills settings before the flat arm exists: its steps given, no comparison."""
    cfg = _skills_config(s, variant)
    return dataclasses.replace(cfg, baseline=None, total_steps=s.extra_steps())


def modality_selection(s: Study, variant: str) -> list[dict[str, Any]]:
    """What a selected hierarchy's rule (attention or importance) keeps per expert-label skill (no
    training)."""
    from cmaskill.skills.train_skills import plan_skills  # torch: loaded only when a training stage runs

    plans, _, _ = plan_skills(_skills_config_without_flat(s, variant))
    return [{"skill": p.name, "modalities": p.modalities} for p in plans]


def _skills_skip(s: Study, variant: str) -> dict[str, Any] | None:
    """The skipped-stage record of a hierarchy that needs no training of its own, else None."""
    if HIERARCHIES[variant][1] == "all":
        return None
    selection = modality_selection(s, variant)
    if all(set(sel["modalities"]) == set(names.MODALITIES) for sel in selection):
        return _skipped(
            f"the {variant} selection rule keeps all four modalities for every skill, so the "
            f"{variant}-selected hierarchy is the expert-label hierarchy",
            selection=selection,
        )
    return None


def _train_skills(variant: str) -> Callable[[Study], dict[str, Any]]:
    def stage(s: Study) -> dict[str, Any]:
        from cmaskill.skills.train_skills import train_skills  # torch: loaded only when a training stage runs

        return _skills_skip(s, variant) or train_skills(_skills_config(s, variant))

    return stage


def _arm_in_worker(
    config: dict[str, Any], root: str, state: dict[str, Any], name: str, threads: int
) -> tuple[dict[str, Any], float, bool]:
    """One arm's training in a worker process: (summary, wall seconds, output reused). A hierarchy's
    skills and selector train here without the flat arm, which trains beside them; its comparison with
    the flat arm comes after (``_compare_with_flat``)."""
    from cmaskill.skills.train_skills import train_skills  # torch: loaded only when a training stage runs

    die_with_parent()  # a killed study stops its arms too (Ctrl-C reaches them through the process group)
    study = Study(StudyConfig(**config), Path(root), state, threads=threads)
    reused = _finished_output_present(study, name)
    t0 = time.perf_counter()
    if name == "train_flat":
        summary = _train_flat(study)
    elif name == "train_dropout":
        summary = _train_dropout(study)
    else:
        summary = train_skills(
            _skills_config_without_flat(study, name.removeprefix("train_skills_")), progress=False
        )
    return summary, time.perf_counter() - t0, reused


def _compare_with_flat(study: Study, variant: str) -> dict[str, Any]:
    """A hierarchy trained beside the flat arm, completed once that arm is done: `train-skills --resume`
    with the flat arm as baseline finds every skill finished, re-trains the selector (the same, bit for
    bit) and compares each skill with the flat arm."""
    from cmaskill.skills.train_skills import train_skills  # torch: loaded only when a training stage runs

    return train_skills(_skills_config(study, variant), progress=False)


def _rollout(name: str) -> Callable[[Study], dict[str, Any]]:
    def stage(s: Study) -> dict[str, Any]:
        b = s.config.sizes
        if name == "flat":
            spec = PolicySpec(kind="checkpoint", path=str(s.flat))
        else:
            variant = name.removeprefix("hierarchical_")
            trained = s.state["stages"].get(f"train_skills_{variant}")
            if is_skipped(trained):
                return _skipped(f"no {variant} hierarchy was trained (see train_skills_{variant})")
            spec = PolicySpec(kind="hierarchical", path=str(s.skills(variant)))
        path = s.rollout_json(name)
        # the runner `cmaskill rollout` uses: same JSON, and the check against the demos' seeds
        result = run_rollout(
            RolloutConfig(
                policy=spec,
                episodes=b.episodes,
                seed=_unseen_seed(s.config),
                randomness=s.config.randomness,
                workers=min(b.rollout_workers or s.config.resolved_workers(), b.episodes),
                json_path=str(path),
                env_options={} if b.rollout_max_steps is None else {"max_steps": b.rollout_max_steps},
            )
        )
        # the policy's path relative to the study folder, as in the study's record: the folder can move
        path.write_text(json.dumps(_relative(result, s.root), indent=2) + "\n")
        return {k: v for k, v in result.items() if k != "per_episode"}

    return stage


# The trainings after the base that need nothing but it (and the segments), run side by side; the
# importance-selected skills wait for the importance that the dropout run gives.
ARMS: tuple[str, ...] = (
    "train_flat",
    "train_skills_expert",
    "train_skills_unsupervised",
    "train_skills_attention",
    "train_dropout",
)

STAGES: tuple[tuple[str, Callable[[Study], dict[str, Any]]], ...] = (
    ("collect", _collect),
    ("train_base", _train_base),
    ("attend", _attend),
    ("segment", _segment),
    ("train_flat", _train_flat),
    *((f"train_skills_{v}", _train_skills(v)) for v in HIERARCHIES if v != "importance"),
    ("train_dropout", _train_dropout),
    ("importance", _importance),
    ("train_skills_importance", _train_skills("importance")),
    ("rollout_flat", _rollout("flat")),
    *((f"rollout_hierarchical_{v}", _rollout(f"hierarchical_{v}")) for v in HIERARCHIES),
)


def _versions() -> dict[str, str]:
    import torch  # slow to import: the report records its version, most stages load it anyway

    commit = "unknown"
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parent,
                timeout=5,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cmaskill": cmaskill.__version__,
        "commit": commit,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "pybullet_api": str(pybullet.getAPIVersion()),
        "machine": f"{_cpu_name()}, {os.cpu_count()} cores",
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _finished_output_present(study: Study, name: str) -> bool:
    """Whether a training stage already has a complete output (collect tells by its summary)."""
    from cmaskill.train import finished_run  # torch: loaded only when a training stage runs

    if name == "train_base":
        return finished_run(study.base, study.base_steps()) is not None
    if name == "train_flat":
        return finished_run(study.flat, study.total_steps()) is not None
    if name == "train_dropout":
        return finished_run(study.dropout, study.extra_steps()) is not None
    if name.startswith("train_skills_"):
        from cmaskill.skills.hierarchical import read_manifest  # torch (via the checkpoint loader)

        try:
            read_manifest(study.skills(name.removeprefix("train_skills_")))  # raises unless complete
        except UserError:
            return False
        return True
    return False  # attend, segment and rollouts always run


def _output_wall_s(name: str, summary: dict[str, Any]) -> float | None:
    """Wall time recorded by a training output itself (train: its final run; skills: the skills' runs
    summed), shown for a stage that reused it."""
    if name.startswith("train_skills_"):
        walls = [r.get("wall_s") for r in summary.get("skill_results", [])]
        return round(sum(walls), 2) if walls and None not in walls else None
    if name.startswith("train_"):
        return summary.get("wall_s")
    return None


def _relative(value: Any, root: Path) -> Any:
    """``value`` with every path string inside the study folder made relative to it."""
    if isinstance(value, dict):
        return {k: _relative(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [_relative(v, root) for v in value]
    if isinstance(value, str):
        for prefix in {str(root.resolve()), str(root)}:
            if value == prefix:
                return "."
            if value.startswith(prefix + os.sep):
                return value[len(prefix) + 1 :]
    return value


def reproduce(config: StudyConfig, progress: bool = True) -> Path:
    """Run (or resume) the whole study in ``config.out``; returns the path of ``report.md``."""
    root = Path(config.out)
    state_path = root / STATE_FILE
    if state_path.exists():
        if not config.resume:
            raise UserError(
                f"{root} already holds a study; pass --resume to continue it, or choose another --out"
            )
        state = json.loads(state_path.read_text())
        if state.get("budget") != config.budget:
            raise UserError(
                f"{root} holds a {state.get('budget')!r} study, not {config.budget!r}; use another --out"
            )
        if state.get("recipe") != RECIPE:
            raise UserError(
                f"{root} holds a study of another recipe ({state.get('recipe', 'an older one')}); "
                "this version cannot resume it: choose another --out"
            )
    elif root.exists() and any(root.iterdir()) and not config.resume:
        raise UserError(f"{root} exists and is not empty; choose another --out (or --resume a study there)")
    else:
        state = {"budget": config.budget, "recipe": RECIPE, "config": asdict(config), "stages": {}}
    study = Study(config, root, state)
    stored = state.get("steps", {}).get("base")
    if stored is not None and stored != study.base_steps():
        raise UserError(
            f"{root} holds a study with a {stored}-step base, not {study.base_steps()}; "
            f"resume it with --base-steps {stored}, or choose another --out"
        )
    root.mkdir(parents=True, exist_ok=True)
    state["budget_sizes"] = asdict(config.sizes)
    state["steps"] = {"base": study.base_steps(), "per_arm": study.total_steps()}
    state["versions"] = _versions()
    study.save()
    for name, run in STAGES:
        if name in state["stages"]:
            if progress:
                print(f"[reproduce] {name}: done earlier, skipped")
            continue
        if _is_arm(name) and config.sizes.concurrent_arms:
            _train_arms_concurrently(study, progress)
            continue
        if progress:
            print(f"[reproduce] {name} ...", flush=True)
        reused = _finished_output_present(study, name)
        t0 = time.perf_counter()
        summary = run(study)
        _record(study, name, summary, time.perf_counter() - t0, reused, progress)
    report = write_report(study)
    if progress:
        print(f"[reproduce] report: {report} (and {report.with_suffix('.html')})")
    return report


def _record(
    study: Study,
    name: str,
    summary: dict[str, Any],
    wall_s: float,
    reused: bool,
    progress: bool,
    concurrent_with: list[str] | None = None,
) -> None:
    study.state["stages"][name] = {
        "wall_s": round(wall_s, 2),
        "commit": study.state["versions"]["commit"],
        "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        # a stage that found its output complete (an earlier run, or one copied in) only re-read it:
        # its wall time here is not the work's; the output's own record is kept beside it
        "reused_output": reused or (name == "collect" and summary.get("new_attempts") == 0),
        "output_wall_s": _output_wall_s(name, summary),
        **({"concurrent_with": concurrent_with} if concurrent_with else {}),
        "summary": summary,
    }
    study.save()
    if progress:
        print(f"[reproduce] {name}: {wall_s:.1f} s", flush=True)


def _is_arm(name: str) -> bool:
    """The trainings after the base that run side by side (``ARMS``)."""
    return name in ARMS


def _is_hierarchy(name: str) -> bool:
    return name.startswith("train_skills_")


def _train_arms_concurrently(study: Study, progress: bool) -> None:
    """Every pending arm at once (``ARMS``), one process and an equal share of the cores each; then each
    hierarchy's comparison with the finished flat arm."""
    t_group = time.perf_counter()
    runnable = []
    for name in [n for n, _ in STAGES if _is_arm(n) and n not in study.state["stages"]]:
        t0 = time.perf_counter()
        skip = _skills_skip(study, name.removeprefix("train_skills_")) if _is_hierarchy(name) else None
        if skip is not None:
            _record(study, name, skip, time.perf_counter() - t0, False, progress)
        else:
            runnable.append(name)
    if not runnable:
        return
    threads = max(1, (os.cpu_count() or 1) // len(runnable))
    if progress:
        print(f"[reproduce] {', '.join(runnable)} side by side, {threads} thread(s) each ...", flush=True)
    cfg, root = asdict(study.config), str(study.root)
    done: dict[str, tuple[dict[str, Any], float, bool]] = {}
    with ProcessPoolExecutor(len(runnable), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_arm_in_worker, cfg, root, study.state, n, threads): n for n in runnable}
        for future in as_completed(futures):
            done[futures[future]] = future.result()
            if progress:
                print(f"[reproduce] {futures[future]}: trained", flush=True)
    for name in runnable:  # recorded in stage order, the flat arm first: the comparisons read it
        summary, wall_s, reused = done[name]
        if _is_hierarchy(name):
            t0 = time.perf_counter()
            summary = _compare_with_flat(study, name.removeprefix("train_skills_"))
            wall_s += time.perf_counter() - t0
        others = [n for n in runnable if n != name]
        _record(study, name, summary, wall_s, reused, progress, concurrent_with=others)
    group_wall_s = round(time.perf_counter() - t_group, 2)  # the study's clock counts the group once
    for name in runnable:
        study.state["stages"][name]["group_wall_s"] = group_wall_s
    study.save()


def _study_wall_s(stages: dict[str, dict[str, Any]]) -> float:
    """The study's wall time from its stages': stages run side by side count once (the longest)."""
    total, seen = 0.0, set()
    for name, v in stages.items():
        if name in seen:
            continue
        group = [name, *v.get("concurrent_with", [])]
        seen.update(group)
        total += max(stages[n].get("group_wall_s", stages[n]["wall_s"]) for n in group if n in stages)
    return total


def _unseen_seed(config: StudyConfig) -> int:
    return UNSEEN_SEED_BASE + config.seed


# ---- report ---------------------------------------------------------------------------------------
# A report is a list of blocks rendered to both Markdown and HTML: ("h", level, text), ("p", text),
# ("table", header, rows), ("img", path relative to the study folder, caption), ("md", markdown file).
Block = tuple

# What the paper reports for each of its findings (read from the paper; it evaluates no hierarchy).
PAPER_FINDINGS: dict[str, str] = {
    "attention": "the per-modality attention weights change along the trajectory and differ by primitive",
    "loss": "each primitive policy reaches a lower validation loss than the whole-trajectory policy at "
    "equal budget (6 x 200 k vs 1.2 M steps), except Screw (ambiguous labels)",
    "segments": "t-SNE of CMA embeddings separates the primitives; Screw splits into two clusters "
    "(screwing vs re-positioning the gripper)",
    "selection": "each skill's modalities read off its attention (the paper's proposal; not evaluated)",
    "hierarchy": "future work: a skill selector with per-skill policies, each on the modalities its "
    "attention selects (not evaluated)",
}


def _table(header: list[str], rows: list[list[Any]]) -> Block:
    return ("table", header, [[_fmt(v) for v in r] for r in rows])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.3f}".rstrip("0").rstrip(".")
    return str(v)


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def _or_dash(v: Any) -> Any:
    return "-" if v is None else v


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _rel(study: Study, path: str | Path | None) -> str | None:
    """``path`` relative to the study folder (stage summaries already hold such paths)."""
    if not path:
        return None
    p = Path(path)
    if not p.is_absolute():
        return str(p) if (study.root / p).exists() else str(_relative(str(p), study.root))
    try:
        return str(p.resolve().relative_to(study.root.resolve()))
    except ValueError:
        return str(p)


def _md_table_file(study: Study, path: str | Path | None) -> Block | None:
    """A Markdown file a tool wrote, its headings pushed two levels down to nest under the report's."""
    if not path:
        return None
    p = Path(path) if Path(path).is_absolute() else study.root / path
    if p.is_file():
        text = p.read_text()
        for prefix in {str(study.root.resolve()), str(study.root)}:
            text = text.replace(prefix + os.sep, "")  # paths relative to the study folder
        lines = text.strip().splitlines()
        return ("md", "\n".join("##" + ln if ln.startswith("#") else ln for ln in lines))
    return None


def _rollouts(study: Study) -> list[tuple[str, dict[str, Any]]]:
    """(policy name, rollout summary) of every rollout stage that ran, in stage order."""
    st = study.state["stages"]
    return [
        (name.removeprefix("rollout_"), st[name]["summary"])
        for name, _ in STAGES
        if name.startswith("rollout_") and name in st and not is_skipped(st[name])
    ]


def _paired(study: Study, reference: str, others: list[str]) -> dict[str, dict[str, Any]]:
    """Each of the rollouts ``others`` that ran, paired seed by seed with ``reference`` (exact McNemar
    test); {} when the reference did not run."""
    from cmaskill.rollout_compare import load_group, paired  # scipy: needed only for the report

    ran = [n for n, _ in _rollouts(study)]
    if reference not in ran:
        return {}
    ref = load_group([study.rollout_json(reference)], reference)
    return {n: paired(ref, load_group([study.rollout_json(n)], n)) for n in others if n in ran}


def paired_with_flat(study: Study) -> dict[str, dict[str, Any]]:
    """Each hierarchy's rollout paired seed by seed with the flat policy's."""
    return _paired(study, "flat", [n for n, _ in _rollouts(study) if n != "flat"])


def _recipe_text(study: Study) -> str:
    b, c = study.config.sizes, study.config
    base, total = study.base_steps(), study.total_steps()
    return (
        "Recipe (every setting not named here is the command's default): "
        f"`cmaskill collect --n {b.demos} --image-size {b.image_size} --seed {c.seed}`; the base "
        f"`cmaskill train --preset {b.preset} --steps {base}`; the flat arm: that run trained on to "
        f"{total} steps (`--steps {total} --resume` on a copy); each hierarchy: `cmaskill train-skills "
        f"--init-from runs/base --baseline runs/flat` (the {total - base} remaining steps split equally "
        f"over the skills, learning rate continuing the base's schedule), with expert labels or the "
        f"labels of `cmaskill segment --k {len(names.PRIMITIVES)}`; a copy of the base trained the same "
        f"{total - base} steps with `--modality-dropout {IMPORTANCE_DROPOUT}`, scored by `cmaskill "
        "importance`, and skills trained on the modalities it keeps (`train-skills --modalities importance`); "
        "every policy rolled out on the same "
        f"{b.episodes} unseen seeds (`cmaskill rollout --episodes {b.episodes} --seed {_unseen_seed(c)}`)."
    )


def _findings_rows(study: Study) -> list[list[str]]:
    st = study.state["stages"]
    rows: list[list[str]] = []
    cls = st.get("attend", {}).get("summary", {}).get("classification", {})
    if "accuracy_attention" in cls:
        trained, chance = cls["accuracy_attention"], cls.get("chance_majority", float("nan"))
        control = cls.get("accuracy_attention_untrained")
        text = (
            f"the primitive is predicted from the attention with accuracy {trained:.3f} (chance {chance:.3f})"
        )
        if control is not None:
            verdict = (
                "about as well: the pattern follows the inputs, not what the policy learned"
                if control >= trained - 0.02
                else "less well: part of the pattern is learned"
            )
            text += f"; an untrained copy of the network does {control:.3f}, {verdict}"
        rows.append(["attention differs by primitive", PAPER_FINDINGS["attention"], text])
    comp = (st.get("train_skills_expert", {}).get("summary") or {}).get("comparison")
    if comp:
        prims = comp["primitives"]
        lower = [r["name"] for r in prims if r["skills_loss"] < r["baseline_loss"]]
        ratios = ", ".join(f"{r['name']} {r['ratio']:.2f}" for r in prims)
        rows.append(
            [
                "primitive policies have lower loss",
                PAPER_FINDINGS["loss"],
                f"lower on {len(lower)} of {len(prims)} primitives at equal budget, skills started from the "
                f"base (loss ratio skills / flat: {ratios})",
            ]
        )
    seg = st.get("segment", {}).get("summary", {})
    best = seg.get("best", {})
    if best.get("metrics"):
        m = best["metrics"]
        text = (
            f"best unsupervised segmentation ({best['method']} on {best['features']}): MoF {m['mof']:.1f}, "
            f"Edit {m['edit']:.1f}, F1@50 {m['f1@50']:.1f}"
        )
        if best.get("baseline_proprio"):
            text += f" (the same method on raw proprioception: MoF {best['baseline_proprio']['mof']:.1f})"
        split = next((x for x in seg.get("screw_split", []) if x.get("screw_frames")), None)
        if split:
            text += (
                f"; with k = {split['k']} Screw spreads over {split['n_main_clusters']} main clusters, "
                f"which predict the gripper open/closed with {split['gripper_agreement']:.2f} "
                f"(majority {split['gripper_majority']:.2f})"
            )
        rows.append(["segments without labels", PAPER_FINDINGS["segments"], text])
    pairs = paired_with_flat(study)
    if pairs:
        flat = dict(_rollouts(study))["flat"]
        parts = [f"flat {flat['successes']}/{flat['episodes']}"]
        for name, pr in pairs.items():
            mine = dict(_rollouts(study))[name]
            variant = name.removeprefix("hierarchical_")
            what = f"{variant} labels" if HIERARCHIES[variant][1] == "all" else f"{variant}-selected"
            parts.append(
                f"{what} {mine['successes']}/{mine['episodes']} "
                f"({pr['difference_points']:+.1f} points, McNemar p {_p(pr['mcnemar_p'])})"
            )
        rows.append(
            ["hierarchy (skill selector + skill policies)", PAPER_FINDINGS["hierarchy"], "; ".join(parts)]
        )
    if "train_skills_importance" in st:
        rows.append(["modality selection", PAPER_FINDINGS["selection"], _selection_finding(study)])
    return rows


def _selection_finding(study: Study) -> str:
    parts = []
    for v in _selected_variants():
        kept = _kept_modalities(study, v)
        if kept is None:
            continue
        dropped = sum(len(names.MODALITIES) - len(m) for m in kept.values())
        skills = sum(len(m) < len(names.MODALITIES) for m in kept.values())
        parts.append(f"{v} drops {dropped} modality-skill pairs ({skills} skills)")
    for v, pr in paired_selected(study).items():
        parts.append(
            f"{v}-selected hierarchy vs all modalities {pr['difference_points']:+.1f} points "
            f"(McNemar p {_p(pr['mcnemar_p'])})"
        )
    return "; ".join(parts)


def _report_blocks(study: Study) -> list[Block]:
    """The whole report: settings and seeds, the headline, the findings, then each stage's results."""
    st = study.state["stages"]
    b = study.config.sizes
    c = study.config
    blocks: list[Block] = [
        ("h", 1, "cmaskill study: modality selection and skill segmentation via CMA"),
        (
            "p",
            f"Budget **{c.budget}**: {b.demos} demos at {b.image_size} px, `{b.preset}` preset, base "
            f"{study.base_steps()} steps, {study.total_steps()} steps per arm, {b.episodes} rollout episodes "
            f"per policy at `{c.randomness}` randomness on the same seeds. "
            + (
                "Smoke budget: every stage runs, the numbers are not meaningful."
                if c.budget == "smoke"
                else ""
            ),
        ),
        ("p", _recipe_text(study)),
    ]
    attempts = st.get("collect", {}).get("summary", {}).get("attempts", b.demos)
    rolls = _rollouts(study)
    overlap = sorted({x for _, r in rolls for x in r.get("seed_overlap", [])})
    checked = bool(rolls) and all("seed_overlap" in r for _, r in rolls)
    blocks.append(
        (
            "p",
            f"Seeds: collect env seeds {c.seed}-{c.seed + attempts - 1}; training seed {c.seed}; "
            f"rollout env seeds {_unseen_seed(c)}-{_unseen_seed(c) + b.episodes - 1}"
            + (f" (seeds that were also demos': {overlap or 'none'})." if checked else "."),
        )
    )

    blocks += _headline_blocks(study, rolls)
    findings = _findings_rows(study)
    if findings:
        blocks += [
            ("h", 2, "The paper's findings, side by side"),
            _table(["finding", "the paper", "this study"], findings),
        ]

    blocks += _episode_end_blocks(rolls)
    blocks += _stage_blocks(study)
    blocks += _collect_and_training_blocks(study)
    blocks += _attention_blocks(study)
    blocks += _importance_blocks(study)
    blocks += _segment_blocks(study)
    blocks += _skills_blocks(study)
    if rolls:
        blocks.append(
            ("p", "Per-episode results (seeds, stages, skill sequences, switches): `rollouts/*.json`.")
        )
    return blocks


def _headline_blocks(study: Study, rolls: list[tuple[str, dict[str, Any]]]) -> list[Block]:
    """Closed-loop success of every policy, each hierarchy paired seed by seed with the flat policy."""
    st = study.state["stages"]
    blocks: list[Block] = []
    if rolls:
        pairs = paired_with_flat(study)
        rows = []
        for name, r in rolls:
            lo, hi = r["success_ci95"]
            pr = pairs.get(name)
            rows.append(
                [
                    name,
                    f"{r['successes']}/{r['episodes']}",
                    f"{_pct(r['success_rate'])} ({100 * lo:.0f}-{100 * hi:.0f})",
                    f"{pr['both']} / {pr['only_reference']} / {pr['only_this']}" if pr else "-",
                    f"{pr['difference_points']:+.1f}" if pr else "-",
                    _p(pr["mcnemar_p"]) if pr else "-",
                ]
            )
        blocks += [
            ("h", 2, "Closed-loop success (unseen seeds)"),
            _table(
                [
                    "policy",
                    "successes",
                    "success (Wilson 95 % CI)",
                    "seeds both / only flat / only this",
                    "vs flat (points)",
                    "exact McNemar p",
                ],
                rows,
            ),
        ]
        skipped = [f"`{n}`: {st[n]['summary']['reason']}" for n, _ in STAGES if n in st and is_skipped(st[n])]
        if skipped:
            blocks.append(("p", "Not run: " + "; ".join(skipped) + "."))
    return blocks


def _episode_end_blocks(rolls: list[tuple[str, dict[str, Any]]]) -> list[Block]:
    """Where the episodes end, and where the insertions come down."""
    blocks: list[Block] = []
    if rolls:
        stage_names = list(names.STAGES)
        blocks += [
            ("h", 2, "Where the episodes end"),
            _table(
                ["policy", *[f"furthest: {s}" for s in stage_names], "policy ms/step", "episodes/min"],
                [
                    [
                        n,
                        *[r["stage_reached"].get(s, 0) for s in stage_names],
                        round(r["policy_ms_per_step"], 1) if "policy_ms_per_step" in r else "n/a",
                        round(r["episodes_per_min"], 1) if "episodes_per_min" in r else "n/a",
                    ]
                    for n, r in rolls
                ],
            ),
        ]
        ins_rows = []
        for n, r in rolls:
            ins = r.get("insertion") or {}
            if not ins:
                continue
            bins = ins.get("failures_by_offset", {})
            ins_rows.append(
                [
                    n,
                    f"{ins.get('first_within_catch')}/{ins.get('came_down')}",
                    _or_dash(ins.get("median_offset_mm_success")),
                    _or_dash(ins.get("median_offset_mm_failure")),
                    " / ".join(str(v) for v in bins.values()),
                    f"{ins.get('retried')} ({ins.get('retried_success')} assembled)",
                ]
            )
        if ins_rows:
            first = next((r["insertion"]["failures_by_offset"] for _, r in rolls if r.get("insertion")), {})
            bin_names = " / ".join(first)
            blocks.append(
                _table(
                    [
                        "policy",
                        "first insertions within 3 mm of the sleeve axis",
                        "median offset, successes (mm)",
                        "median offset, failures (mm)",
                        f"failures by offset ({bin_names})",
                        "episodes that retried",
                    ],
                    ins_rows,
                )
            )
    return blocks


def _stage_blocks(study: Study) -> list[Block]:
    """Every stage's wall time, commit and provenance; the versions."""
    st = study.state["stages"]
    blocks: list[Block] = []
    rows = []
    for name in [n for n, _ in STAGES if n in st]:  # pipeline order, also for stages redone later
        v = st[name]
        note = "skipped: " + v["summary"]["reason"] if is_skipped(v) else ""
        if v.get("concurrent_with"):
            note = f"ran side by side with {', '.join(v['concurrent_with'])}"
        if v.get("reused_output"):
            own = v.get("output_wall_s")
            note = "output found complete and reused" + (f"; its own run took {own:.0f} s" if own else "")
        rows.append(
            [name, v["wall_s"], v.get("commit", "not recorded"), v.get("finished", "not recorded"), note]
        )
    total_s = _study_wall_s(st)
    blocks += [
        ("h", 2, "Stages"),
        _table(["stage", "wall time (s)", "commit", "finished", "note"], rows),
        ("p", f"The whole study: {total_s / 60:.1f} min (stages run side by side counted once)."),
    ]
    ver = study.state.get("versions", {})
    blocks.append(("p", "Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items())))
    return blocks


def _collect_and_training_blocks(study: Study) -> list[Block]:
    """The demos and the whole-trajectory runs."""
    st = study.state["stages"]
    blocks: list[Block] = []
    if "collect" in st:
        col = st["collect"]["summary"]
        blocks += [
            ("h", 2, "Expert demonstrations"),
            _table(
                ["demos", "attempts", "expert success", "file size (MB)", "wall (s)"],
                [
                    [
                        col.get("successful_demos"),
                        col.get("attempts"),
                        _pct(col.get("successful_demos", 0) / max(1, col.get("attempts", 1))),
                        round(col.get("file_bytes", 0) / 1e6, 1),
                        col.get("wall_s") if col.get("new_demos") else "file found complete",
                    ]
                ],
            ),
        ]
    train_rows = []
    for name, label in (("train_base", "base"), ("train_flat", "flat (base trained on)")):
        if name in st:
            t = st[name]["summary"]
            train_rows.append(
                [
                    label,
                    t["preset"],
                    t["steps"],
                    t["train_loss"],
                    t["val_loss"],
                    t["action_mse"],
                    t["steps_per_s"],
                    round(t["wall_s"] / 60, 1) if t.get("wall_s") else "n/a",
                ]
            )
    if train_rows:
        blocks += [
            ("h", 2, "Whole-trajectory policy"),
            _table(
                ["run", "preset", "steps", "train loss", "valid loss", "action MSE", "steps/s", "wall (min)"],
                train_rows,
            ),
        ]
        for run_dir, caption in ((study.flat, "flat run"), (study.base, "base run")):
            if (run_dir / "loss.png").is_file():
                blocks.append(
                    ("img", _rel(study, run_dir / "loss.png"), f"training and validation loss ({caption})")
                )
                break
    return blocks


def _attention_blocks(study: Study) -> list[Block]:
    """The base's attention per primitive, beside the untrained control."""
    st = study.state["stages"]
    blocks: list[Block] = []
    if "attend" in st:
        a = st["attend"]["summary"]
        cls = a.get("classification", {})
        nan = float("nan")
        blocks += [
            ("h", 2, "Where the policy looks (last-layer CMA attention of the base, head-averaged)"),
            _table(
                ["features", "trained policy", "untrained copy (control)"],
                [
                    [
                        "attention matrix",
                        cls.get("accuracy_attention", nan),
                        cls.get("accuracy_attention_untrained", "not run"),
                    ],
                    [
                        "4 per-modality weights",
                        cls.get("accuracy_modality_importance", nan),
                        cls.get("accuracy_modality_importance_untrained", "not run"),
                    ],
                ],
            ),
            (
                "p",
                "Accuracy of predicting the expert's primitive from attention alone (cross-validated, grouped "
                f"by demo); majority chance {_fmt(cls.get('chance_majority', nan))}, shuffled labels "
                f"{_fmt(cls.get('accuracy_shuffled_labels', nan))}. An importance measure that scores as well "
                "on an untrained network reads the input, not what the policy learned.",
            ),
        ]
        files = a.get("files", {})
        if (blk := _md_table_file(study, files.get("table_md"))) is not None:
            blocks.append(blk)
        if files.get("bar_chart"):
            blocks.append(
                ("img", _rel(study, files["bar_chart"]), "mean attention per modality per primitive")
            )
        heat = sorted(k for k in files if k.startswith("heatmap_"))
        if heat:
            blocks.append(("img", _rel(study, files[heat[0]]), f"attention over time ({heat[0][8:]})"))
    return blocks


def _selected_variants() -> list[str]:
    """The hierarchies whose skills get the modalities a selection rule keeps."""
    return [v for v, (_, mods) in HIERARCHIES.items() if mods != "all"]


def paired_selected(study: Study) -> dict[str, dict[str, Any]]:
    """Each selected hierarchy's rollout (keyed by variant) paired seed by seed with the all-modality
    (expert-label) one."""
    pairs = _paired(study, "hierarchical_expert", [f"hierarchical_{v}" for v in _selected_variants()])
    return {n.removeprefix("hierarchical_"): pr for n, pr in pairs.items()}


def _kept_modalities(study: Study, variant: str) -> dict[str, list[str]] | None:
    """{skill: modalities} a selected hierarchy's rule kept (from its skills, or from the selection its
    skipped stage recorded), or None when its stage has not run."""
    rec = study.state["stages"].get(f"train_skills_{variant}")
    if rec is None:
        return None
    if is_skipped(rec):
        return {r["skill"]: r["modalities"] for r in rec["summary"].get("selection", [])}
    return {r["name"]: r["modalities"] for r in rec["summary"].get("skills", [])}


def _importance_blocks(study: Study) -> list[Block]:
    """Attention against measured importance per skill, what each rule keeps, and what the selected
    hierarchy does against the all-modality one."""
    st = study.state["stages"]
    if "importance" not in st:
        return []
    blocks: list[Block] = [
        ("h", 2, "Which modalities each skill needs: attention vs measured importance"),
        (
            "p",
            f"The base trained on for the arms' extra steps with modality dropout {IMPORTANCE_DROPOUT} "
            "(`runs/dropout`, validation loss "
            f"{_fmt(st.get('train_dropout', {}).get('summary', {}).get('val_loss', float('nan')))}) can run "
            "with any modalities masked; `cmaskill importance` scores each skill's validation windows with "
            f"every subset masked ({st['importance']['summary'].get('seconds', 'n/a')} s). The untrained "
            "control tells a measure that reads what the policy learned (near zero there) from one that "
            "reads the input.",
        ),
    ]
    files = st["importance"]["summary"].get("files", {})
    if (blk := _md_table_file(study, files.get("table"))) is not None:
        blocks.append(blk)
    if files.get("figure"):
        blocks.append(("img", _rel(study, files["figure"]), "attention vs measured importance per skill"))
    kept = {v: k for v in _selected_variants() if (k := _kept_modalities(study, v)) is not None}
    if kept:
        skills = list(dict.fromkeys(skill for k in kept.values() for skill in k))
        blocks.append(
            _table(
                ["skill", *[f"kept by {v}" for v in kept]],
                [[skill, *[",".join(k.get(skill, ["-"])) for k in kept.values()]] for skill in skills],
            )
        )
    pairs = paired_selected(study)
    if pairs:
        nan = float("nan")
        rolled = dict(_rollouts(study))
        ref = rolled["hierarchical_expert"]
        rows = []
        for v, pr in pairs.items():
            mine = rolled[f"hierarchical_{v}"]
            rows.append(
                [
                    f"{v}-selected",
                    f"{mine['successes']}/{mine['episodes']}",
                    f"{ref['successes']}/{ref['episodes']}",
                    f"{pr['difference_points']:+.1f}",
                    _p(pr["mcnemar_p"]),
                    f"{mine.get('policy_ms_per_step', nan):.1f} vs {ref.get('policy_ms_per_step', nan):.1f}",
                ]
            )
        blocks.append(
            _table(
                [
                    "hierarchy",
                    "successes",
                    "all modalities (expert labels)",
                    "difference (points)",
                    "exact McNemar p",
                    "policy ms per env step (selected vs all)",
                ],
                rows,
            )
        )
    return blocks


def _segment_blocks(study: Study) -> list[Block]:
    """The unsupervised segmentation's scores and figures."""
    st = study.state["stages"]
    blocks: list[Block] = []
    if "segment" in st:
        g = st["segment"]["summary"]
        files = g.get("files", {})
        blocks.append(("h", 2, f"Unsupervised skill segmentation (k = {len(names.PRIMITIVES)})"))
        if (blk := _md_table_file(study, files.get("table_md"))) is not None:
            blocks.append(blk)
        if files.get("tsne"):
            blocks.append(("img", _rel(study, files["tsne"]), "t-SNE of CMA embeddings"))
        if files.get("ribbons"):
            blocks.append(("img", _rel(study, files["ribbons"]), "found segments vs expert labels"))
    return blocks


def _skills_blocks(study: Study) -> list[Block]:
    """Each hierarchy's per-primitive losses, skills and selector."""
    st = study.state["stages"]
    blocks: list[Block] = []
    for variant, (labels, modalities) in HIERARCHIES.items():
        key = f"train_skills_{variant}"
        if key not in st or is_skipped(st[key]):
            continue
        out = study.skills(variant)
        what = f"{'expert' if labels == 'expert' else 'unsupervised'} labels, modalities {modalities}"
        blocks.append(("h", 2, f"Skill policies vs the flat policy ({what}, equal total budget)"))
        if (blk := _md_table_file(study, out / "comparison.md")) is not None:
            blocks.append(blk)
        if (out / "comparison.png").is_file():
            blocks.append(("img", _rel(study, out / "comparison.png"), "validation loss per primitive"))
        man = st[key]["summary"]
        sel_rows = [[sk["name"], sk["steps"], ",".join(sk["modalities"])] for sk in man.get("skills", [])]
        blocks.append(_table(["skill", "steps", "modalities"], sel_rows))
        sm = man.get("selector_metrics", {})
        blocks.append(
            (
                "p",
                f"Skill selector: validation accuracy {_fmt(sm.get('valid_accuracy', float('nan')))} "
                f"(after switching rule {_fmt(sm.get('valid_accuracy_switched', float('nan')))}, "
                f"chance {_fmt(sm.get('chance_accuracy', float('nan')))}).",
            )
        )
    return blocks


def _render_md(blocks: list[Block]) -> str:
    out: list[str] = []
    for blk in blocks:
        kind = blk[0]
        if kind == "h":
            out.append("#" * blk[1] + " " + blk[2])
        elif kind == "p":
            out.append(blk[1])
        elif kind == "table":
            header, rows = blk[1], blk[2]
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(r) + " |" for r in rows]
        elif kind == "img":
            out.append(f"![{blk[2]}]({blk[1]})")
        elif kind == "md":
            out.append(blk[1])
        out.append("")
    return "\n".join(out)


def _render_html(markdown_text: str, title: str) -> str:
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;font-size:90%}"
        "img{max-width:100%}"
    )
    body = markdown.markdown(markdown_text, extensions=["tables"])
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{style}</style></head><body>\n{body}\n</body></html>\n"
    )


def write_report(study: Study) -> Path:
    """Write ``report.md`` and ``report.html`` in the study folder from what the stages recorded."""
    blocks = _report_blocks(study)
    md = study.root / "report.md"
    text = _render_md(blocks)
    md.write_text(text)
    md.with_suffix(".html").write_text(_render_html(text, "cmaskill study"))
    return md


def copy_report(study_dir: str | Path, dest: str | Path) -> Path:
    """Copy a study's report, the figures it shows, its record and every rollout's per-episode JSON into
    ``dest`` (e.g. docs/study-cpu for the repo); the report's relative paths stay true there."""
    src, dst = Path(study_dir), Path(dest)
    dst.mkdir(parents=True, exist_ok=True)
    text = (src / "report.md").read_text()
    for line in text.splitlines():
        if line.startswith("![") and "](" in line:
            rel = line.split("](", 1)[1].rstrip(")")
            if (src / rel).is_file():
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / rel, dst / rel)
    for rollout in sorted((src / "rollouts").glob("*.json")):
        (dst / "rollouts").mkdir(exist_ok=True)
        shutil.copy2(rollout, dst / "rollouts" / rollout.name)
    for name in ("report.md", "report.html", STATE_FILE):
        shutil.copy2(src / name, dst / name)
    return dst / "report.md"
