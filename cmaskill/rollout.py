"""Closed-loop evaluation in the simulator, shared by the scripted expert and learned policies.

``evaluate(spec, episodes, seed, randomness, workers)`` runs episode ``i`` at env seed ``seed + i`` in
whichever worker process picks it up, and returns a JSON-able dict (success rate with a Wilson 95 %
interval, furthest stage reached, per-episode records, settings, throughput). The policy protocol, the
kind registry, the episode loop and the worker pool are cmaskill.episodes'.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cmaskill.episodes import (
    DEFAULT_ENV_FACTORY,
    MASK_OPTION,
    UNSEEN_SEED_BASE,
    InsertionApproach,
    Policy,
    PolicyKind,
    PolicySpec,
    Recorder,
    Step,
    check_policy_spec,
    describe_policy_spec,
    episode_env,
    make_pool,
    parse_mask,
    policy_env_kwargs,
    policy_kind,
    policy_training_seeds,
    resolve,
    run_episode,
)
from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill.video import VideoWriter, camera_images
from cmaskill_sim import names

__all__ = ["UNSEEN_SEED_BASE", "PolicySpec", "evaluate", "run_rollout"]


def policy_spec_from_arg(
    policy: str,
    hierarchical: bool = False,
    device: str = "cpu",
    sampler: Mapping[str, int] | None = None,
    switch: Mapping[str, Any] | None = None,
    mask: str | None = None,
) -> PolicySpec:
    """The CLI's ``--policy`` value as a spec: "expert", or a path to a run/checkpoint (learned kinds).

    ``sampler``: inference settings for learned policies (``cmaskill.policy.SAMPLER_FIELDS``).
    ``switch``: switching-rule fields replacing a skills run's own (``--hierarchical`` only).
    ``mask``: ``--mask`` text, modalities run masked (``checkpoint_policy.parse_mask``)."""
    sampler = {k: v for k, v in (sampler or {}).items() if v is not None}
    if switch and not hierarchical:
        raise UserError(
            "--switch-rule applies to a skills run with --hierarchical; add --hierarchical or drop it"
        )
    masked = parse_mask(mask)
    if policy == "expert":
        if masked:
            raise UserError(
                "--mask applies to learned policies trained with --modality-dropout, not 'expert'"
            )
        if hierarchical:
            raise UserError("--hierarchical needs --policy PATH (a trained skills run), not 'expert'")
        if sampler:
            raise UserError(
                "--inference-steps/--action-steps/--plan-samples apply to learned policies, not 'expert'"
            )
        return PolicySpec(kind="expert", device=device)
    if not Path(policy).exists():
        raise UserError(f"--policy {policy!r}: neither 'expert' nor an existing checkpoint path")
    kind = "hierarchical" if hierarchical else "checkpoint"
    options: dict[str, Any] = dict(sampler)
    if switch:
        options["switch"] = dict(switch)
    if masked:
        options[MASK_OPTION] = masked
    spec = PolicySpec(kind=kind, path=policy, device=device, options=options)
    # a sampler or switching-rule value that does not fit the run: one line now, not in every worker
    check_policy_spec(spec)
    return spec


# ---- statistics -------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (default 95 %); (0, 1) when ``n`` is 0."""
    if n <= 0:
        return (0.0, 1.0)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, {n}], got {successes}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # clamp the rounding error at the ends (k = 0 gives exactly 0 in exact arithmetic)
    return (max(0.0, centre - half), min(1.0, centre + half))


def primitives_in_order(visited: list[str], order: Sequence[str] | None = None) -> bool:
    """True when the collapsed primitive sequence ``visited`` is exactly ``order`` (default
    names.PRIMITIVES; a hierarchical policy's own skill names, which need not be the expert's)."""
    return list(visited) == list(order or names.PRIMITIVES)


# ---- one episode in a worker -----------------------------------------------------------------------


@dataclass
class _Job:
    """Everything a worker needs; picklable."""

    spec: PolicySpec
    kind: PolicyKind  # resolved in the parent: kinds registered at run time reach spawned workers
    seed: int
    env_factory: str
    env_kwargs: dict[str, Any]
    video_dir: str | None
    threads: int


# This process's job and the policy built for it (once per worker).
_WORKER: dict[str, Any] = {}


def _init_worker(job: _Job) -> None:
    """Worker initializer: one torch thread per worker process (the workers already use the cores)."""
    # Nothing that can fail happens here: the policy is built at the first episode, whose errors
    # reach the parent with that episode's result.
    if job.threads > 0:
        os.environ.setdefault("OMP_NUM_THREADS", str(job.threads))
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(job.threads)
    _WORKER.clear()
    _WORKER["job"] = job


class _Bookkeeping(Recorder):
    """The per-episode record's counts: primitives in the order visited, steps per primitive, and how
    the insertion approached the sleeve."""

    def __init__(self) -> None:
        self.visited: list[str] = []
        self.primitive_steps: dict[str, int] = {}
        self.approach = InsertionApproach()

    def after_step(self, step: Step) -> None:
        if step.primitive is not None:
            primitive = str(step.primitive)
            self.primitive_steps[primitive] = self.primitive_steps.get(primitive, 0) + 1
            if not self.visited or self.visited[-1] != primitive:
                self.visited.append(primitive)
        self.approach.update(step.info.get("stud"), step.t)


class _Video(Recorder):
    """One MP4 of the episode: the camera images of every step, the step's primitive and stage, and
    the policy's attention bars (room for them only when the policy reports attention)."""

    def __init__(self, path: Path, policy: Policy, seed: int) -> None:
        self.path, self.policy, self.seed = path, policy, seed
        self.stage = names.STAGES[0]
        self.writer: VideoWriter | None = None

    def start(self, env: Any, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        slots = len(names.MODALITIES) if hasattr(self.policy, "last_attention") else 0
        self.writer = VideoWriter(self.path, bar_slots=slots)
        self.writer.add(camera_images(obs), f"seed {self.seed}  step 0  reset")
        self.stage = str(info.get("stage", self.stage))

    def after_step(self, step: Step) -> None:
        assert self.writer is not None
        self.stage = str(step.info.get("stage", self.stage))
        text = f"seed {self.seed}  step {step.t}  {step.primitive or ''}  [{self.stage}]"
        self.writer.add(camera_images(step.obs), text, _attention_weights(self.policy))

    def finish(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _attention_weights(policy: Policy) -> dict[str, float] | None:
    weights = getattr(policy, "last_attention", None)
    if isinstance(weights, Mapping):
        return {str(k): float(v) for k, v in weights.items()}
    return None


def _run_episode(index: int) -> dict[str, Any]:
    """Episode ``index`` of this process's job, as its per-episode record."""
    job: _Job = _WORKER["job"]
    if _WORKER.get("policy") is None:
        _WORKER["policy"] = resolve(job.kind.make)(job.spec)
    policy: Policy = _WORKER["policy"]
    seed = job.seed + index
    t_start = time.perf_counter()
    counts = _Bookkeeping()
    recorders: list[Recorder] = [counts]
    if job.video_dir is not None:
        recorders.append(_Video(Path(job.video_dir) / f"episode_{index:03d}_seed{seed}.mp4", policy, seed))
    with episode_env(job.env_kwargs, job.env_factory) as env:
        # a simulator crash counts as a failure at the stage reached; the next episode gets a fresh env
        result = run_episode(env, policy, seed, recorders, catch_errors=True)
    record: dict[str, Any] = {
        "index": index,
        "seed": seed,
        "success": result.success,
        "steps": result.steps,
        "stage": result.stage,
        "primitives_visited": counts.visited,
        "primitives_in_order": primitives_in_order(counts.visited, getattr(policy, "skill_names", None)),
        "primitive_steps": counts.primitive_steps,
        "screw_turns": float(result.info.get("screw_turns", 0.0)),
        "insertion": counts.approach.result,
        "policy_ms_per_step": 1000.0 * result.policy_s / max(result.steps, 1),
        "wall_s": time.perf_counter() - t_start,
        "error": result.error,
        "final_obs_digest": _obs_digest(result.obs),
    }
    stats = getattr(policy, "episode_stats", None)
    if callable(stats):
        record["policy_stats"] = stats()
    return record


def _obs_digest(obs: Mapping[str, np.ndarray]) -> str:
    """Short hash of the low-dimensional observation: equal digests = bit-identical final states
    (how the tests check that results do not depend on the worker count)."""
    h = hashlib.sha1()
    for key in (names.PROPRIO, names.PARTS_POSES):
        if key in obs:
            h.update(np.ascontiguousarray(obs[key]).tobytes())
    return h.hexdigest()[:16]


# ---- evaluate ---------------------------------------------------------------------------------------


def env_kwargs_for(
    spec: PolicySpec, randomness: str, env_overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Env constructor kwargs: what the policy kind needs, then ``randomness``, then the overrides."""
    kwargs = policy_env_kwargs(spec)
    kwargs["randomness"] = randomness
    kwargs.update(dict(env_overrides or {}))
    return kwargs


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate per-episode records (sorted by index) into the result's headline numbers."""
    n = len(records)
    successes = sum(1 for r in records if r["success"])
    lo, hi = wilson_interval(successes, n)
    stage_reached = {stage: 0 for stage in names.STAGES}
    for r in records:
        stage_reached[r["stage"]] = stage_reached.get(r["stage"], 0) + 1
    succ = [r for r in records if r["success"]]
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else 0.0,
        "success_ci95": [lo, hi],
        "mean_steps": float(np.mean([r["steps"] for r in records])) if n else 0.0,
        "mean_steps_success": float(np.mean([r["steps"] for r in succ])) if succ else None,
        "max_steps_success": max((r["steps"] for r in succ), default=None),
        "stage_reached": stage_reached,
        "primitives_in_order_success": sum(
            1 for r in succ if r.get("primitives_in_order", primitives_in_order(r["primitives_visited"]))
        ),
        "policy_ms_per_step": float(np.mean([r["policy_ms_per_step"] for r in records])) if n else 0.0,
        "seeds": [r["seed"] for r in records],
        "errors": sum(1 for r in records if r.get("error")),
        "insertion": summarize_insertion(records),
    }


# the thread catches a stud tip within 3 mm of the sleeve axis (cmaskill_sim.screw.ENGAGE_OFFSET)
CATCH_RADIUS_MM = 3.0


def summarize_insertion(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Median approach offset of successes and failures, and the failures binned by how far off the
    sleeve axis their stud came down (``never_near``: the leg never got to the rim)."""

    def median(rs: list[dict[str, Any]]) -> float | None:
        vals = [r["insertion"]["offset_mm"] for r in rs if r.get("insertion")]
        return round(float(np.median(vals)), 2) if vals else None

    failed = [r for r in records if not r["success"]]
    caught, near = f"under_{CATCH_RADIUS_MM:g}mm", f"{CATCH_RADIUS_MM:g}_to_10mm"
    bins = {"never_near": 0, caught: 0, near: 0, "over_10mm": 0}
    for r in failed:
        off = (r.get("insertion") or {}).get("offset_mm")
        if off is None:
            bins["never_near"] += 1
        elif off < CATCH_RADIUS_MM:
            bins[caught] += 1
        elif off <= 10.0:
            bins[near] += 1
        else:
            bins["over_10mm"] += 1
    retried = [r for r in records if (r.get("insertion") or {}).get("approaches", 0) > 1]
    came_down = [r["insertion"]["offset_mm"] for r in records if r.get("insertion")]
    return {
        "came_down": len(came_down),  # episodes whose stud came down to the rim near a sleeve
        # ... and of those, the first time within the radius the thread catches
        "first_within_catch": sum(off < CATCH_RADIUS_MM for off in came_down),
        "retried": len(retried),  # episodes whose stud came down to the rim more than once
        "retried_success": sum(bool(r["success"]) for r in retried),
        "median_offset_mm_success": median([r for r in records if r["success"]]),
        "median_offset_mm_failure": median(failed),
        "failures_by_offset": bins,
    }


def evaluate(
    policy_spec: PolicySpec,
    episodes: int,
    seed: int,
    randomness: str = "low",
    workers: int = 1,
    env_overrides: Mapping[str, Any] | None = None,
    video_dir: str | Path | None = None,
    progress: bool = True,
    env_factory: str = DEFAULT_ENV_FACTORY,
    threads_per_worker: int = 1,
) -> dict[str, Any]:
    """Run ``episodes`` closed-loop episodes (episode i at env seed ``seed + i``) and return the results.

    ``workers`` > 1 runs episodes in that many processes ("forkserver"/"spawn"); the per-episode results
    do not depend on the worker count. ``env_overrides`` are extra env kwargs (e.g. ``cameras=()``,
    ``image_size``); ``video_dir`` writes one MP4 per episode (needs cameras). ``env_factory`` is the
    env class or function as "module:function" (tests use small fakes).
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise UserError(f"episodes must be a positive integer, got {episodes!r}")
    if not isinstance(workers, int) or workers < 1:
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    if randomness not in names.RANDOMNESS_LEVELS:
        raise UserError(f"randomness must be one of {', '.join(names.RANDOMNESS_LEVELS)}, got {randomness!r}")
    if not isinstance(seed, int) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    env_kwargs = env_kwargs_for(policy_spec, randomness, env_overrides)
    if video_dir is not None:
        if tuple(env_kwargs.get("cameras", names.CAMERAS)) == ():
            raise UserError("--video needs camera images: drop --no-cameras")
        Path(video_dir).mkdir(parents=True, exist_ok=True)
    job = _Job(
        spec=policy_spec,
        kind=policy_kind(policy_spec),
        seed=seed,
        env_factory=env_factory,
        env_kwargs=env_kwargs,
        video_dir=None if video_dir is None else str(video_dir),
        threads=threads_per_worker,
    )
    workers = min(workers, episodes)

    bar = tqdm(total=episodes, unit="ep", disable=not progress, desc=f"rollout {policy_spec.kind}")
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    saved = dict(_WORKER)
    prev_threads: int | None = None
    pool = make_pool(workers, _init_worker, (job,))
    try:
        if workers == 1:
            _WORKER.clear()
            _WORKER["job"] = job
            _WORKER["policy"] = resolve(job.kind.make)(policy_spec)
            # In-process episodes get the thread count a worker would: with torch's default (all cores)
            # a learned policy's batch-1 inference is many times slower on a loaded machine.
            torch = sys.modules.get("torch")
            if torch is not None and threads_per_worker > 0:
                prev_threads = torch.get_num_threads()
                torch.set_num_threads(threads_per_worker)
        pending: deque[Any] = deque()
        submitted = 0
        while submitted < episodes or pending:
            while submitted < episodes and len(pending) < 2 * workers:  # keep every worker busy
                pending.append(pool.submit(_run_episode, submitted))
                submitted += 1
            records.append(pending.popleft().get())
            bar.update(1)
            bar.set_postfix(success=f"{sum(1 for r in records if r['success'])}/{len(records)}")
    finally:
        bar.close()
        pool.terminate()
        if prev_threads is not None:
            sys.modules["torch"].set_num_threads(prev_threads)
        _WORKER.clear()
        _WORKER.update(saved)
    wall = time.perf_counter() - t0

    records.sort(key=lambda r: r["index"])
    result = summarize(records)
    result["episodes_per_min"] = 60.0 * episodes / wall if wall > 0 else None
    result["wall_s"] = wall
    result["settings"] = {
        "policy": policy_spec.to_dict(),
        "seed": seed,
        "randomness": randomness,
        "workers": workers,
        "env_factory": env_factory,
        "env_kwargs": _jsonable(env_kwargs),
        "video_dir": job.video_dir,
    }
    result["per_episode"] = records
    return result


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---- the CLI's library function ---------------------------------------------------------------------


@dataclass
class PolicyArgs:
    """The policy a ``cmaskill rollout`` runs, as given on the command line (``spec()`` builds it)."""

    policy: str = helped("expert", help="'expert', or a trained run / checkpoint path.")
    hierarchical: bool = helped(False, help="Run a skills run hierarchically.")
    device: str = helped("cpu", help="Torch device for learned policies: cpu, cuda or auto.")
    inference_steps: int | None = helped(
        None, help="DDIM denoising steps per plan for learned policies (default: the checkpoint's)."
    )
    action_steps: int | None = helped(
        None, help="Actions executed per plan before re-planning (default: the checkpoint's)."
    )
    plan_samples: int | None = helped(
        None,
        help="Chunks sampled per plan for learned policies; the medoid of the executed actions is run "
        "(default: the checkpoint's).",
    )
    switch_rule: dict[str, Any] | None = helped(
        None,
        help="--hierarchical: switching-rule fields replacing the run's own, as a JSON object, e.g. "
        '\'{"regress_window": 10, "regress_after": 6}\' (SwitchRule fields).',
    )
    mask: str | None = helped(
        None,
        help="Modalities to run masked (their learned absent tokens stand in; policies trained with "
        "--modality-dropout): a comma list, e.g. front_rgb,wrist_rgb; with --hierarchical also per "
        "skill, e.g. 'insert:front_rgb,wrist_rgb;screw:tactile' (a plain list masks every skill).",
    )

    def spec(self) -> PolicySpec:
        """The spec (checked: UserError for a value that does not fit the policy)."""
        sampler = {
            "num_inference_steps": self.inference_steps,
            "n_action_steps": self.action_steps,
            "plan_samples": self.plan_samples,
        }
        return policy_spec_from_arg(
            self.policy,
            self.hierarchical,
            self.device,
            sampler=sampler,
            switch=self.switch_rule,
            mask=self.mask,
        )


@dataclass
class RolloutConfig:
    """Settings of one ``cmaskill rollout`` run (JSON-able; validated on construction).

    policy: the policy to run. episodes, seed: episode i uses env seed seed + i. The other fields: see
    their help.
    """

    policy: PolicySpec = field(default_factory=PolicySpec)
    episodes: int = helped(100, help="Number of episodes; episode i uses env seed SEED + i.")
    seed: int | None = helped(
        None,
        help="Env seed of the first episode (default: 0 for the expert; for a learned policy "
        f"{UNSEEN_SEED_BASE}, far above the collect seeds, so its episodes are unseen configurations).",
    )
    randomness: str = helped("low", help="Initial-state randomness: low or med.")
    workers: int = helped(1, help="Worker processes (results do not depend on it).")
    cameras: bool = helped(True, help="Render the cameras (--no-cameras: a camera-free env, fast; no video).")
    image_size: int | None = helped(None, help="Camera image side in pixels (default: the env's).")
    video_dir: str | None = helped(None, help="Write one MP4 per episode into this folder.")
    json_path: str | None = helped(None, help="Write the full JSON result to this file.")
    progress: bool = helped(True, help="Show a progress bar.")
    env_options: dict[str, Any] = helped(
        help='Extra env settings as a JSON object, e.g. \'{"physics": "fast"}\' (EnvConfig fields; '
        "--no-cameras and --image-size win).",
        default_factory=dict,
    )

    def __post_init__(self) -> None:
        if not isinstance(self.env_options, dict) or not all(isinstance(k, str) for k in self.env_options):
            raise UserError(f"env_options must be a JSON object of env settings, got {self.env_options!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise UserError(f"episodes must be a positive integer, got {self.episodes!r}")
        if self.seed is None:  # learned policies: unseen configurations, far above the collect seeds
            self.seed = 0 if self.policy.kind == "expert" else UNSEEN_SEED_BASE
        if not isinstance(self.seed, int) or self.seed < 0:
            raise UserError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.randomness not in names.RANDOMNESS_LEVELS:
            raise UserError(
                f"randomness must be one of {', '.join(names.RANDOMNESS_LEVELS)}, got {self.randomness!r}"
            )
        if not isinstance(self.workers, int) or self.workers < 1:
            raise UserError(f"workers must be a positive integer, got {self.workers!r}")
        if self.image_size is not None and (not isinstance(self.image_size, int) or self.image_size < 16):
            raise UserError(f"image_size must be an integer >= 16, got {self.image_size!r}")
        if self.video_dir is not None and not self.cameras:
            raise UserError("--video needs camera images: drop --no-cameras")

    def env_overrides(self) -> dict[str, Any]:
        overrides: dict[str, Any] = dict(self.env_options)
        if not self.cameras:
            overrides["cameras"] = ()
        if self.image_size is not None:
            overrides["image_size"] = self.image_size
        return overrides

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def run_rollout(config: RolloutConfig) -> dict[str, Any]:
    """Evaluate ``config.policy`` as configured; write the JSON result if asked; return the result.

    For a learned policy whose training demos are known, episodes at a training seed are reported in
    ``seed_overlap`` and warned about on stderr (they are not unseen configurations).
    """
    overlap = _training_seed_overlap(config)
    if overlap:
        print(
            f"warning: {len(overlap)} rollout seed(s) were training demo seeds (e.g. {overlap[:5]}); "
            "pass --seed above them for an unseen-seed evaluation",
            file=sys.stderr,
        )
    result = evaluate(
        config.policy,
        episodes=config.episodes,
        seed=config.seed,
        randomness=config.randomness,
        workers=config.workers,
        env_overrides=config.env_overrides(),
        video_dir=config.video_dir,
        progress=config.progress,
    )
    result["seed_overlap"] = overlap
    result.update(describe_policy_spec(config.policy))  # e.g. the sampler and switching rule that ran
    if config.json_path is not None:
        path = Path(config.json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _training_seed_overlap(config: RolloutConfig) -> list[int]:
    """Rollout seeds that were also training-demo seeds (empty when unknown or for the expert)."""
    seeds = policy_training_seeds(config.policy)
    if not seeds:
        return []
    return sorted(set(range(config.seed, config.seed + config.episodes)) & seeds)


def _switching_text(result: Mapping[str, Any]) -> str:
    """The summary line of a hierarchical rollout: the switching rule and what it did."""
    rule = result["switch"]
    back = f"{rule['regress_after']} consecutive"
    if not rule.get("monotone", True):
        back = "the same (not monotone)"
    elif rule.get("regress_window"):
        back = f"{rule['regress_after']} of the last {rule['regress_window']}"
    stats = [r.get("policy_stats") or {} for r in result.get("per_episode", [])]
    line = f"switching      on after {rule['confirm_steps']} agreeing predictions, back after {back}"
    if stats:
        per_ep = sum(s.get("switches", 0) for s in stats) / len(stats)
        moved = sum(1 for s in stats if s.get("moves_back", 0) > 0)
        line += f"; {per_ep:.1f} switches per episode, {moved} episodes moved back a skill"
    return line


def _sampler_text(sampler: Mapping[str, Any] | None) -> str:
    if not sampler:
        return ""
    return (
        f"  ({sampler['num_inference_steps']} DDIM steps, {sampler['n_action_steps']} actions and "
        f"{sampler['plan_samples']} draws per plan)"
    )


def format_summary(result: Mapping[str, Any]) -> str:
    """A short human-readable table of a result from ``evaluate``."""
    lo, hi = result["success_ci95"]
    lines = [
        f"episodes       {result['episodes']}  (seeds {result['seeds'][0]}..{result['seeds'][-1]})",
        f"success        {result['successes']}/{result['episodes']} = {100 * result['success_rate']:.1f} %"
        f"  (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)",
        f"mean steps     {result['mean_steps']:.1f}"
        + (
            f"  (successes: {result['mean_steps_success']:.1f}, max {result['max_steps_success']})"
            if result.get("mean_steps_success") is not None
            else ""
        ),
        "furthest stage " + "  ".join(f"{k}:{v}" for k, v in result["stage_reached"].items()),
        f"policy         {result['policy_ms_per_step']:.2f} ms/step" + _sampler_text(result.get("sampler")),
    ]
    if any(r.get("primitives_visited") for r in result.get("per_episode", [])):
        lines.append(
            f"in order       {result['primitives_in_order_success']}/{result['successes']} successes "
            "visit the primitives (or the policy's skills) in order"
        )
    if result.get("switch"):
        lines.append(_switching_text(result))
    ins = result.get("insertion")
    if ins and (ins["median_offset_mm_success"] is not None or ins["median_offset_mm_failure"] is not None):

        def fmt(v: float | None) -> str:
            return "-" if v is None else f"{v:.1f} mm"

        lines.append(
            f"insertion      stud offset from the sleeve axis at the rim, median: successes "
            f"{fmt(ins['median_offset_mm_success'])}, failures {fmt(ins['median_offset_mm_failure'])}; "
            "failures by offset " + "  ".join(f"{k}:{v}" for k, v in ins["failures_by_offset"].items())
        )
        if ins.get("retried"):
            lines.append(
                f"retries        {ins['retried']} episodes lifted the stud off the rim and came down again; "
                f"{ins['retried_success']} of them assembled"
            )
    if result.get("errors"):
        lines.append(f"errors         {result['errors']} episodes crashed the simulator (see per_episode)")
    if result.get("episodes_per_min") is not None:
        lines.append(f"throughput     {result['episodes_per_min']:.1f} episodes/min")
    return "\n".join(lines)
