"""`cmaskill improve`: self-improvement rounds, a policy's own successful rollouts added to its training
data (JUICER's collect-infer; its largest single gain).

Round r (1, 2, ...), all of it inside ``OUT/round_<r>/``:

1. ``rollouts.h5``: the current policy runs ``episodes`` episodes at env seeds
   ``seed_base + (r-1)·episodes`` … ``seed_base + r·episodes - 1`` (``collect`` with the policy's
   episode source, ``cmaskill.improve.policy_demos``: the demo file's env settings, cameras rendered
   live, labels from ``cmaskill.improve.labels``). The seeds start at 500000: evaluations use
   100000-499999 (``cmaskill rollout``'s default 100000 + i) and expert demos 0 and up, so a policy
   never trains on the initial configuration of an episode it is evaluated on.
2. ``train.h5``: the previous round's training file (round 1: ``--data``) with the round's
   successful episodes added to ``mask/train`` (``cmaskill merge``: the validation demos stay the
   first file's). No input file is ever rewritten.
3. ``policy/``: the fine-tuned policy. A flat run continues from the previous policy's weights
   (``train --init-from``) on ``train.h5`` for ``steps`` steps, at the learning rate its schedule
   would reach when stretched by those steps (warm-up, then cosine to 0); every training setting is the
   run's own. A hierarchy (a `train-skills` run on expert labels) fine-tunes every skill policy the
   same way from its own weights (``steps`` split over the skills in proportion to the steps each was
   trained) and retrains its selector on ``train.h5`` with the run's selector settings.

A round with no successful rollout adds nothing: the next round starts from the same data and policy.
``OUT/improve.json`` records the settings and, once a round is complete, the round
(``{"rounds": [{"round", "seeds", "rollouts", "successes", "demos_added", "steps", "wall_s", ...}]}``:
``seeds`` the first and last env seed, ``steps`` the fine-tuning steps, ``wall_s`` the round's seconds
in the process that finished it, ``resumed`` whether an earlier process began it, ``data`` and
``policy`` the round's training file and policy relative to OUT, or None when it added nothing).
``--resume`` continues after a kill or Ctrl-C: finished rounds are never redone, the unfinished one
continues where its files stand (collect resumes its file, training its checkpoint).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmaskill.data import schema
from cmaskill.data.collect import CollectConfig, collect
from cmaskill.data.files import json_attr, open_demo_file
from cmaskill.data.merge import merge_demo_files
from cmaskill.data.provenance import env_kwargs_from_args, sim_env_settings
from cmaskill.episodes import IMPROVE_SEED_BASE, UNSEEN_SEED_BASE
from cmaskill.errors import UserError
from cmaskill.improve.policy_demos import PolicyDemoSettings, policy_source
from cmaskill.options import helped
from cmaskill.policy import read_policy_config
from cmaskill.skills.budget import split_budget
from cmaskill.skills.config import SelectorConfig
from cmaskill.skills.hierarchical import MANIFEST_FILE, read_manifest
from cmaskill.skills.labels import EXPERT, expert_labels, mask, read_arrays
from cmaskill.skills.selector import CONFIG_FILE as SELECTOR_CONFIG
from cmaskill.skills.selector import train_selector
from cmaskill.train import DONE_FILE, TrainConfig, lr_at, train

STATE_FILE = "improve.json"
FORMAT = 1
ROLLOUTS, TRAIN_FILE, POLICY_DIR = "rollouts.h5", "train.h5", "policy"
# env settings a policy and a demo file may differ in: the file may record more cameras than the policy
# reads (the added demos keep them all), and its randomness is the one the rounds roll out at
FREE_ENV_SETTINGS = ("cameras", "randomness")


@dataclass
class ImproveConfig:
    """Settings of one `cmaskill improve` run (see the module doc)."""

    policy: str = helped(
        help="The policy to improve: a `cmaskill train` run dir, or a `train-skills` run dir trained on "
        "expert labels (a hierarchy: every skill and the selector are fine-tuned)."
    )
    data: str = helped(
        help="The demo file the policy was trained on (or one of the same env settings; the rounds roll out "
        "at its randomness); each round's demos are added to it in a new file."
    )
    out: str = helped(help="Folder of the rounds: improve.json, round_<r>/ (never an input).")
    rounds: int = helped(1, help="Rounds to run (with --resume: the total wanted).")
    episodes: int = helped(100, help="Rollouts per round; the successful ones become demos.")
    steps: int | None = helped(
        None,
        help="Fine-tuning steps per round (default: a quarter of the steps the policy was trained for; a "
        "hierarchy splits them over its skills in proportion to the steps each was trained).",
    )
    seed_base: int = helped(
        IMPROVE_SEED_BASE,
        help="Round r rolls out env seeds SEED_BASE + (r-1)*EPISODES onwards; at least 500000, so disjoint "
        "from the evaluation seeds (100000-499999) and the expert demos' (0 and up).",
    )
    workers: int | str = helped("auto", help="Rollout worker processes: 'auto' (CPU count) or an integer.")
    device: str = helped("auto", help="Torch device for fine-tuning: auto, cpu or cuda.")
    resume: bool = helped(
        False, help="Continue the run in --out (after a kill or Ctrl-C, or for more rounds)."
    )

    def __post_init__(self) -> None:
        for name in ("rounds", "episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise UserError(f"--{name} must be an integer >= 1, got {value!r}")
        if self.steps is not None and (not isinstance(self.steps, int) or self.steps < 1):
            raise UserError(f"--steps must be an integer >= 1 (or left out), got {self.steps!r}")
        if not isinstance(self.seed_base, int) or self.seed_base < IMPROVE_SEED_BASE:
            raise UserError(
                f"--seed-base {self.seed_base!r} would roll out evaluation seeds ({UNSEEN_SEED_BASE}-"
                f"{IMPROVE_SEED_BASE - 1}) or expert demo seeds; use {IMPROVE_SEED_BASE} or more"
            )
        CollectConfig(workers=self.workers)  # the same check as collect's
        if self.device not in ("auto", "cpu", "cuda"):
            raise UserError(f"--device must be auto, cpu or cuda, got {self.device!r}")

    def round_seeds(self, r: int) -> range:
        """The env seeds round ``r`` (1-based) rolls out."""
        first = self.seed_base + (r - 1) * self.episodes
        return range(first, first + self.episodes)


@dataclass
class _Unit:
    """One trained policy a round fine-tunes: the flat run, or one skill of a hierarchy."""

    name: str
    dir: str  # its run dir below the policy root ("" for the flat run: the root itself)
    lr: float  # its schedule's peak learning rate
    warmup: int  # its schedule's warm-up steps
    steps: int  # the steps its schedule ran


# ---- checks (nothing is written before they pass) ---------------------------------------------------


def _train_run(path: Path, what: str) -> dict[str, Any]:
    """The config.json of a finished `cmaskill train` run dir (UserError for anything else)."""
    if (path / "config.json").is_file() and (path / DONE_FILE).is_file():
        doc = json.loads((path / "config.json").read_text())
        if isinstance(doc, dict) and "train" in doc and "resolved" in doc:
            return doc
    hint = " (give its parent, the run dir)" if path.name == "policy" else ""
    raise UserError(
        f"{what} {path} is not a finished `cmaskill train` run dir (config.json and {DONE_FILE}){hint}; give "
        f"a `cmaskill train --out` dir or a `train-skills` run dir"
    )


def _units(root: Path) -> tuple[str, list[_Unit], dict[str, Any]]:
    """(kind, the policies a round fine-tunes, the policy's training env settings) of run ``root``."""
    if not root.is_dir():
        raise UserError(
            f"--policy {root} is not a run dir; give a `cmaskill train` or `train-skills` run dir"
        )
    if (root / MANIFEST_FILE).is_file():
        manifest = read_manifest(root)
        if manifest.get("labels") != EXPERT:
            raise UserError(
                f"--policy {root} was trained on segment labels ({manifest.get('labels')}), which the "
                "policy's own demos do not have; improve a hierarchy trained on expert labels "
                "(train-skills --labels expert) or a flat run"
            )
        kind, dirs = "hierarchical", [(s["name"], s["dir"]) for s in manifest["skills"]]
    else:
        kind, dirs = "flat", [("flat", "")]
    units, env = [], None
    for name, sub in dirs:
        doc = _train_run(root / sub, "--policy" if not sub else f"skill {name} of --policy")
        if doc["train"].get("labels"):
            raise UserError(
                f"{root / sub} was trained with a segment-label file, which the policy's own demos do "
                "not have; improve a run trained on the demo file's own labels"
            )
        trained = int(read_policy_config(root / sub).get("metadata", {}).get("steps_trained") or 0)
        units.append(
            _Unit(name, sub, float(doc["resolved"]["lr"]), int(doc["resolved"]["warmup_steps"]), trained)
        )
        env = env or dict(doc.get("env_args", {}).get("env_kwargs") or {})
    return kind, units, env or {}


def _data_env(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the demo file's recorded env settings, the collect env kwargs that rebuild exactly those)."""
    with open_demo_file(path) as f:
        env_args = json_attr(f[schema.DATA].attrs.get(schema.ENV_ARGS, "{}"))
        if not schema.sorted_demo_names(f[schema.DATA].keys()):
            raise UserError(f"--data {path} holds no demos")
    recorded = dict(env_args.get("env_kwargs") or {}) if isinstance(env_args, dict) else {}
    kwargs = env_kwargs_from_args({"env_kwargs": recorded})
    if not recorded or json.loads(json.dumps(sim_env_settings(kwargs))) != recorded:
        raise UserError(
            f"--data {path} does not record the full env settings of a `cmaskill collect` file; improve "
            "needs them to roll out in the same env"
        )
    return recorded, kwargs


def _check_env(policy_env: dict[str, Any], data_env: dict[str, Any], cfg: ImproveConfig) -> None:
    diff = sorted(
        k
        for k in set(policy_env) | set(data_env)
        if k not in FREE_ENV_SETTINGS and policy_env.get(k) != data_env.get(k)
    )
    missing = sorted(set(policy_env.get("cameras", ())) - set(data_env.get("cameras", ())))
    if diff or missing:
        what = [f"{k}: file {data_env.get(k)!r}, policy {policy_env.get(k)!r}" for k in diff]
        what += [f"cameras: the file lacks {', '.join(missing)}"] if missing else []
        raise UserError(
            f"--data {cfg.data} was collected with other env settings than --policy {cfg.policy}'s training "
            f"data ({'; '.join(what)}); give the demo file the policy was trained on"
        )


def _identity(cfg: ImproveConfig, kind: str, steps: int) -> dict[str, Any]:
    """What a resumed run must share with the one in --out."""
    return {
        "policy": str(Path(cfg.policy).resolve()),
        "data": str(Path(cfg.data).resolve()),
        "kind": kind,
        "episodes": cfg.episodes,
        "steps": steps,
        "seed_base": cfg.seed_base,
    }


def _check_out(cfg: ImproveConfig, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The recorded state of the run in --out to continue (None: a new run); UserError when --out holds
    something else."""
    out = Path(cfg.out)
    inputs = [Path(cfg.policy).resolve(), Path(cfg.data).resolve()]
    if any(p == out.resolve() or out.resolve() in p.parents for p in inputs):
        raise UserError(f"--out {out} holds an input (--policy or --data); choose a new folder")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder")
    if not out.exists() or not any(out.iterdir()):
        return None
    state_file = out / STATE_FILE
    if not state_file.is_file():
        raise UserError(
            f"--out {out} already holds files but no {STATE_FILE} (another run); choose another --out"
        )
    try:
        state = json.loads(state_file.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{state_file} is not valid JSON ({exc}); choose another --out") from None
    if not cfg.resume:
        raise UserError(
            f"--out {out} already holds an improve run; pass --resume to continue it or choose another --out"
        )
    stored = state.get("config", {})
    if stored != identity:
        diff = ", ".join(
            f"{k}: {stored.get(k)!r} there, {v!r} now" for k, v in identity.items() if stored.get(k) != v
        )
        raise UserError(
            f"--out {out} holds another improve run ({diff}); rerun with its settings or choose another --out"
        )
    return state


def plan(cfg: ImproveConfig) -> dict[str, Any]:
    """Check every input (no file is written) and return the state the run starts from: a resumed run's
    improve.json, or a new one's."""
    kind, units, policy_env = _units(Path(cfg.policy))
    data_env, _ = _data_env(Path(cfg.data))
    _check_env(policy_env, data_env, cfg)
    trained = _total_steps(Path(cfg.policy), kind, units)
    if cfg.steps is None and trained < 4:
        raise UserError(f"--policy {cfg.policy} does not record the steps it was trained for; pass --steps")
    steps = cfg.steps if cfg.steps is not None else max(len(units), trained // 4)
    if steps < len(units):
        raise UserError(
            f"--steps {steps} is fewer than the hierarchy's {len(units)} skills; give at least {len(units)}"
        )
    identity = _identity(cfg, kind, steps)
    state = _check_out(cfg, identity)
    if state is None:
        state = {
            "format": FORMAT,
            "config": identity,
            "units": [asdict(u) for u in units],
            "trained_steps": trained,
            "rounds": [],
        }
    return state


def _total_steps(root: Path, kind: str, units: list[_Unit]) -> int:
    """The steps the policy was trained for: a flat run's own plus those of the run it started from;
    a hierarchy's skills' summed plus those of the run they started from."""
    if kind == "flat":
        meta = read_policy_config(root).get("metadata", {})
        return int(meta.get("steps_trained") or 0) + int(meta.get("init_steps_trained") or 0)
    manifest = read_manifest(root)
    return int(manifest.get("init_steps") or 0) + sum(u.steps for u in units)


# ---- one round ----------------------------------------------------------------------------------------


def _write_state(out: Path, state: dict[str, Any]) -> None:
    tmp = out / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(state, indent=2))
    tmp.replace(out / STATE_FILE)


def _current(cfg: ImproveConfig, state: dict[str, Any]) -> tuple[Path, Path]:
    """(policy, training file) the next round starts from."""
    out = Path(cfg.out).resolve()
    policy, data = Path(cfg.policy).resolve(), Path(cfg.data).resolve()
    for rec in state["rounds"]:
        policy = out / rec["policy"] if rec["policy"] else policy
        data = out / rec["data"] if rec["data"] else data
    return policy, data


def _rollouts(cfg: ImproveConfig, r: int, policy: Path, env_kwargs: dict[str, Any], progress: bool) -> dict:
    seeds = cfg.round_seeds(r)
    env = dict(env_kwargs)
    collect_cfg = CollectConfig(
        n=cfg.episodes,
        max_attempts=cfg.episodes,
        out=str(Path(cfg.out).resolve() / f"round_{r}" / ROLLOUTS),
        seed=seeds.start,
        randomness=env.pop("randomness"),
        image_size=env.pop("image_size"),
        cameras=tuple(env.pop("cameras")),
        tactile=env.pop("tactile"),
        max_steps=env.pop("max_steps"),
        env_options=env,
        workers=cfg.workers,
        resume=True,  # a new file, or the interrupted round's
    )
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        return collect(collect_cfg, progress=progress, source=policy_source(PolicyDemoSettings(str(policy))))
    finally:
        if threads is not None:  # an in-process rollout set one thread for its policy
            torch.set_num_threads(threads)


def _continued_lr(unit: _Unit, done: int, more: int) -> float:
    """The rate ``unit``'s schedule reaches after ``done`` steps when stretched to ``done + more``."""
    return lr_at(done, unit.lr, unit.warmup, done + more)


def _finetune(
    src: Path, data: Path, out: Path, steps: int, lr: float, device: str, name: str, progress: bool
) -> dict[str, Any]:
    """Continue the train run ``src`` on ``data`` for ``steps`` steps into ``out`` (resumable)."""
    doc = json.loads((src / "config.json").read_text())
    settings = {
        **doc["train"],
        "data": str(data),
        "out": str(out),
        "steps": steps,
        "init_from": str(src),
        "lr": lr,
        "device": device,
        "resume": True,  # an empty out starts; a killed one continues from its checkpoint
        "name": name,
    }
    return train(TrainConfig.from_dict(settings), progress=progress).to_dict()


def _retrain_selector(src: Path, data: Path, out: Path) -> dict[str, Any]:
    """The hierarchy's selector trained anew on ``data`` with the run's selector settings."""
    manifest = read_manifest(src)
    meta = json.loads((src / manifest["selector"] / SELECTOR_CONFIG).read_text())
    config = SelectorConfig(**meta["config"])
    with open_demo_file(data) as f:
        lab = expert_labels(f)
        if lab.skill_names != [s["name"] for s in manifest["skills"]]:
            raise UserError(
                f"{data} labels the skills {lab.skill_names}, but {src} has {[s['name'] for s in manifest['skills']]}"
            )
        split = {
            which: [(read_arrays(f, d, config.features), lab.labels[d]) for d in mask(f, which)]
            for which in ("train", "valid")
        }
    selector = train_selector(split["train"], split["valid"], lab.skill_names, config)
    selector.save(out / manifest["selector"])
    return selector.metrics


def _finetune_round(
    cfg: ImproveConfig, state: dict[str, Any], r: int, policy: Path, data: Path, progress: bool
) -> tuple[list[int], list[float]]:
    """Fine-tune every unit of ``policy`` on ``data`` into round ``r``'s policy dir; returns the steps
    and learning rates of the units."""
    units = [_Unit(**u) for u in state["units"]]
    steps = state["config"]["steps"]
    done = [u.steps + sum(rec["unit_steps"][i] for rec in state["rounds"]) for i, u in enumerate(units)]
    shares = split_budget(steps, [u.steps or 1 for u in units], "matched") if len(units) > 1 else [steps]
    lrs = [_continued_lr(u, d, s) for u, d, s in zip(units, done, shares, strict=True)]
    target = Path(cfg.out).resolve() / f"round_{r}" / POLICY_DIR
    results = []
    for unit, s, lr in zip(units, shares, lrs, strict=True):
        if progress:
            print(f"round {r}: fine-tuning {unit.name} for {s} steps at peak learning rate {lr:.3g}")
        results.append(
            _finetune(
                policy / unit.dir,
                data,
                target / unit.dir,
                s,
                lr,
                cfg.device,
                f"improve round {r} {unit.name}",
                progress,
            )
        )
    if state["config"]["kind"] == "hierarchical":
        _finish_hierarchy(policy, data, target, shares, results)
    return shares, lrs


def _finish_hierarchy(src: Path, data: Path, target: Path, shares: list[int], results: list[dict]) -> None:
    """The fine-tuned hierarchy's selector and manifest (written last: it marks the run complete)."""
    manifest = read_manifest(src)
    metrics = _retrain_selector(src, data, target)
    skills = []
    for skill, s in zip(manifest["skills"], shares, strict=True):
        skill_file = src / skill["dir"] / "skill.json"
        if skill_file.is_file():  # the skill's record of what it was trained on
            (target / skill["dir"] / "skill.json").write_text(
                json.dumps({**json.loads(skill_file.read_text()), "steps": s}, indent=2)
            )
        skills.append({**skill, "steps": s})
    new = {
        **manifest,
        "data": str(data),
        "total_steps": int(sum(shares)),
        "init_from": str(src),
        "init_steps": int(manifest.get("init_steps") or 0) + int(manifest.get("total_steps") or 0),
        "skills": skills,
        "selector_metrics": metrics,
        "comparison": None,
        "skill_results": results,
        "improved_from": str(src),
    }
    tmp = target / (MANIFEST_FILE + ".tmp")
    tmp.write_text(json.dumps(new, indent=2, default=_json_default))
    tmp.replace(target / MANIFEST_FILE)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def improve(cfg: ImproveConfig, progress: bool = True) -> dict[str, Any]:
    """Run the rounds ``cfg`` asks for beyond those already recorded in ``cfg.out`` (see the module doc);
    returns the run's state (also ``OUT/improve.json``). UserError for bad input before any file is
    written; KeyboardInterrupt (Ctrl-C, or a collect interrupted by SIGTERM) leaves every finished
    round and the unfinished round's files for ``--resume``."""
    state = plan(cfg)
    out = Path(cfg.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    _write_state(out, state)
    _, env_kwargs = _data_env(Path(cfg.data))
    for r in range(len(state["rounds"]) + 1, cfg.rounds + 1):
        t0 = time.perf_counter()
        policy, data = _current(cfg, state)
        rdir = out / f"round_{r}"
        resumed = (
            rdir.is_dir()
        )  # a killed or interrupted run began this round: wall_s counts this process's part
        rdir.mkdir(exist_ok=True)
        if progress:
            seeds = cfg.round_seeds(r)
            print(f"round {r}: {cfg.episodes} rollouts of {policy} at seeds {seeds.start}-{seeds.stop - 1}")
        summary = _rollouts(cfg, r, policy, env_kwargs, progress)
        if summary["interrupted"]:
            raise KeyboardInterrupt
        t_roll = time.perf_counter() - t0
        successes = int(summary["successful_demos"])
        record: dict[str, Any] = {
            "round": r,
            "seeds": [cfg.round_seeds(r).start, cfg.round_seeds(r).stop - 1],
            "rollouts": int(summary["attempts"]),
            "successes": successes,
            "demos_added": 0,
            "steps": 0,
            "wall_s": 0.0,
            "rollout_wall_s": round(t_roll, 1),
            "rollout_cpu_s": summary["episode_cpu_s"],
            "train_wall_s": 0.0,
            "unit_steps": [0] * len(state["units"]),
            "lr": None,
            "data": None,  # no demo added: the next round keeps the previous file and policy
            "policy": None,
            "resumed": resumed,
        }
        if successes:
            merged = rdir / TRAIN_FILE
            if not merged.is_file():  # merge moves a finished file into place: one there is complete
                added = merge_demo_files([str(data), str(rdir / ROLLOUTS)], str(merged))["added"]
            else:
                added = successes
            t1 = time.perf_counter()
            shares, lrs = _finetune_round(cfg, state, r, policy, merged, progress)
            record.update(
                demos_added=int(added),
                steps=int(sum(shares)),
                train_wall_s=round(time.perf_counter() - t1, 1),
                unit_steps=shares,
                lr=[round(x, 8) for x in lrs],
                data=str(merged.relative_to(out)),
                policy=str((rdir / POLICY_DIR).relative_to(out)),
            )
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        state["rounds"].append(record)
        _write_state(out, state)
        if progress:
            print(
                f"round {r}: {successes}/{record['rollouts']} rollouts succeeded, {record['demos_added']} demos "
                f"added, {record['steps']} fine-tuning steps, {record['wall_s']:.0f} s"
            )
    return state
