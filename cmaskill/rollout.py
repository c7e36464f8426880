"""Closed-loop evaluation in the simulator, shared by the scripted expert and learned policies.

``evaluate(spec, episodes, seed, randomness, workers)`` runs episode ``i`` at env seed ``seed + i`` in
whichever worker process picks it up, and returns a JSON-able dict (success rate with a Wilson 95 %
interval, furthest stage reached, per-episode records, settings, throughput).

Policies are described by a picklable ``PolicySpec`` and built *inside* each worker by the factory
registered for ``spec.kind`` (see ``register_policy_kind``). A factory is named by an import string
("module:function") rather than a function object so that worker processes started with "spawn" or
"forkserver" resolve it by importing the module. Later issues add kinds ("checkpoint",
"hierarchical") by registering them; the runner loop itself does not change.

The policy protocol: ``reset()`` (or ``reset(seed=...)`` if the policy accepts a seed),
``select_action(obs) -> (10,) array``, and optionally the attributes ``primitive`` (str or None, the
label of the action just selected), ``last_attention`` ({modality: weight} or None) and the method
``episode_stats() -> dict`` (extra JSON-able numbers for the episode record).
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cmaskill_sim import names
from cmaskill_sim.errors import UserError

DEFAULT_ENV_FACTORY = "cmaskill_sim.env:OneLegEnv"
# A runaway guard only: the env truncates at its own max_steps (700 by default).
_HARD_STEP_CAP = 100_000


class Policy(Protocol):
    """What the runner needs from a policy (see the module docstring for the optional parts)."""

    def reset(self) -> None: ...

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


# ---- policy specs and the kind registry -------------------------------------------------------------


@dataclass
class PolicySpec:
    """Picklable description of the policy to evaluate; turned into a policy by ``make_policy``.

    kind: a registered kind ("expert", "checkpoint", "hierarchical"; see ``register_policy_kind``).
    path: checkpoint folder or file for learned kinds (None for the expert).
    device: torch device for learned kinds ("cpu", "cuda", "auto").
    options: kind-specific JSON-able settings (expert: ``noise``).
    """

    kind: str = "expert"
    path: str | None = None
    device: str = "cpu"
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind:
            raise UserError(f"PolicySpec.kind must be a non-empty string, got {self.kind!r}")
        if self.path is not None:
            self.path = str(self.path)
        try:
            json.dumps(self.options)
        except TypeError as exc:
            raise UserError(f"PolicySpec.options must be JSON-able, got {self.options!r}") from exc

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PolicyKind:
    """How to build a policy of one kind: import strings "module:function".

    make: ``f(spec: PolicySpec) -> Policy`` (called once per worker).
    env_kwargs: optional ``g(spec) -> dict`` of env constructor kwargs the policy needs (e.g. the
        cameras and image size a checkpoint was trained with); the user's overrides win over them.
    """

    make: str
    env_kwargs: str | None = None


_POLICY_KINDS: dict[str, PolicyKind] = {
    "expert": PolicyKind(make="cmaskill.rollout:make_expert_policy"),
    # a flat policy from `cmaskill train` (issue 5)
    "checkpoint": PolicyKind(
        make="cmaskill.checkpoint_policy:make_checkpoint_policy",
        env_kwargs="cmaskill.checkpoint_policy:checkpoint_env_kwargs",
    ),
    # selector + per-skill policies from `cmaskill train-skills` (issue 7)
    "hierarchical": PolicyKind(
        make="cmaskill.skills.hierarchical:make_hierarchical_policy",
        env_kwargs="cmaskill.skills.hierarchical:hierarchical_env_kwargs",
    ),
}
# Kinds that later issues provide; named here so the error says what is missing.
_PLANNED_KINDS: tuple[str, ...] = ()


def register_policy_kind(kind: str, make: str, env_kwargs: str | None = None) -> None:
    """Register (or replace) the factory for ``kind``; ``make``/``env_kwargs`` are "module:function"."""
    for target in (make, env_kwargs):
        if target is not None and ":" not in target:
            raise ValueError(f"policy factory must be 'module:function', got {target!r}")
    _POLICY_KINDS[kind] = PolicyKind(make=make, env_kwargs=env_kwargs)


def policy_kinds() -> tuple[str, ...]:
    """The registered kinds."""
    return tuple(_POLICY_KINDS)


def _resolve(target: str) -> Callable[..., Any]:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _policy_kind(spec: PolicySpec) -> PolicyKind:
    kind = _POLICY_KINDS.get(spec.kind)
    if kind is None:
        if spec.kind in _PLANNED_KINDS:
            raise UserError(
                f"policy kind {spec.kind!r} is not available in this build yet; use --policy expert"
            )
        raise UserError(f"unknown policy kind {spec.kind!r}; known: {', '.join(_POLICY_KINDS)}")
    return kind


def make_policy(spec: PolicySpec) -> Policy:
    """Build the policy described by ``spec`` (inside the calling process)."""
    return _resolve(_policy_kind(spec).make)(spec)


def policy_spec_from_arg(
    policy: str,
    hierarchical: bool = False,
    device: str = "cpu",
    sampler: Mapping[str, int] | None = None,
    switch: Mapping[str, Any] | None = None,
) -> PolicySpec:
    """The CLI's ``--policy`` value as a spec: "expert", or a path to a run/checkpoint (learned kinds).

    ``sampler``: inference settings for learned policies (``cmaskill.policy.SAMPLER_FIELDS``).
    ``switch``: switching-rule fields replacing a skills run's own (``--hierarchical`` only)."""
    sampler = {k: v for k, v in (sampler or {}).items() if v is not None}
    if switch and not hierarchical:
        raise UserError(
            "--switch-rule applies to a skills run with --hierarchical; add --hierarchical or drop it"
        )
    if policy == "expert":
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
    if sampler:  # check now against every policy it applies to, not inside every worker
        effective_sampler(policy, hierarchical, sampler)
    options: dict[str, Any] = dict(sampler)
    if switch:
        from cmaskill.skills.hierarchical import switch_rule

        switch_rule(policy, override=switch)  # a bad field or value: one line, now
        options["switch"] = dict(switch)
    return PolicySpec(kind=kind, path=policy, device=device, options=options)


def effective_sampler(
    path: str | Path, hierarchical: bool = False, sampler: Mapping[str, int] | None = None
) -> dict[str, Any]:
    """The sampler settings a learned policy runs with: its checkpoint's, then ``sampler`` on top
    (checked: UserError when a value does not fit a checkpoint). For a skills run, one value per
    setting when all skills agree, else the list of the skills' values."""
    from cmaskill.policy import SAMPLER_FIELDS, PolicyConfig, read_policy_config, with_sampler

    if hierarchical:
        from cmaskill.skills.hierarchical import read_manifest

        dirs = [Path(path) / skill["dir"] for skill in read_manifest(path)["skills"]]
    else:
        dirs = [Path(path)]
    configs = [
        with_sampler(PolicyConfig.from_dict(read_policy_config(d)["policy"]), **(sampler or {})) for d in dirs
    ]
    out: dict[str, Any] = {}
    for name in SAMPLER_FIELDS:
        values = [getattr(c, name) for c in configs]
        out[name] = values[0] if len(set(values)) == 1 else values
    return out


# Default first seed for learned policies: far above any collect seed (collect uses seed + attempt).
UNSEEN_SEED_BASE = 100_000


class ExpertPolicy:
    """The scripted expert behind the policy protocol: a fresh, seeded ``ScriptedExpert`` per episode.

    The expert needs the first observation to plan, so it is (re)built at the first ``select_action``
    after ``reset``.
    """

    def __init__(self, noise: float | None = None) -> None:
        self.noise = noise
        self.primitive: str | None = None
        self._seed = 0
        self._expert = None

    def reset(self, seed: int | None = None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self._expert = None
        self.primitive = None

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if self._expert is None:
            from cmaskill_sim.expert import ScriptedExpert

            kwargs = {} if self.noise is None else {"noise": self.noise}
            self._expert = ScriptedExpert(seed=self._seed, **kwargs)
            self._expert.reset(obs)
        action = self._expert.act(obs)
        self.primitive = self._expert.primitive
        return action

    def episode_stats(self) -> dict[str, Any]:
        stats = getattr(self._expert, "episode_stats", None)
        return stats() if callable(stats) else {}


def make_expert_policy(spec: PolicySpec) -> ExpertPolicy:
    """Factory for kind "expert" (option ``noise``: action noise of the scripted expert)."""
    noise = spec.options.get("noise")
    return ExpertPolicy(noise=None if noise is None else float(noise))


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


# ---- the episode loop -------------------------------------------------------------------------------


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


_WORKER: dict[str, Any] = {}


def _init_worker(job: _Job, subprocess: bool = True) -> None:
    # one torch thread per worker process: the workers already use the cores
    if subprocess and job.threads > 0:
        os.environ.setdefault("OMP_NUM_THREADS", str(job.threads))
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(job.threads)
    # Nothing that can fail happens here: an exception in a Pool initializer kills the worker and
    # the pool respawns it forever. Policy and env are built in _run_episode, whose errors reach
    # the parent.
    _WORKER["job"] = job


def _reset_policy(policy: Policy, seed: int) -> None:
    try:
        accepts_seed = "seed" in inspect.signature(policy.reset).parameters
    except (TypeError, ValueError):
        accepts_seed = False
    if accepts_seed:
        policy.reset(seed=seed)
    else:
        policy.reset()


def _seed_global_rngs(seed: int) -> None:
    # learned policies sample noise from torch's global generator: seed it per episode so the result
    # of episode i does not depend on which worker ran which episodes before it
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def _attention_weights(policy: Policy) -> dict[str, float] | None:
    weights = getattr(policy, "last_attention", None)
    if weights is None:
        return None
    if isinstance(weights, Mapping):
        return {str(k): float(v) for k, v in weights.items()}
    return None


class _InsertionApproach:
    """How close an episode's insertion came: the stud tip's offset from the sleeve axis (mm), its height
    over the rim and the leg's tilt at the last step before the tip first came within 3 mm of the rim
    height near a sleeve (that step: before the thread snaps an engaged leg onto the axis), and
    ``approaches``: how often the tip came down to the rim, i.e. 1 + the retries after lifting the stud
    back above ``LIFTED_MM``. ``result`` stays None for an episode whose leg never got there (or an env
    without ``info["stud"]``)."""

    NEAR_RIM_MM = 3.0
    NEAR_AXIS_MM = 30.0
    LIFTED_MM = 6.0

    def __init__(self) -> None:
        self.result: dict[str, float] | None = None
        self._prev: dict[str, float] | None = None
        self._down = False

    def update(self, stud: Mapping[str, float] | None, step: int) -> None:
        near = stud is not None and stud["offset_mm"] < self.NEAR_AXIS_MM
        if near and stud["above_rim_mm"] < self.NEAR_RIM_MM and not self._down:
            self._down = True
            if self.result is None:
                before = self._prev if self._prev is not None else stud
                self.result = {"step": step, **{k: round(float(v), 2) for k, v in before.items()}}
                self.result["approaches"] = 0
            self.result["approaches"] += 1
        elif self._down and (not near or stud["above_rim_mm"] > self.LIFTED_MM):
            self._down = False  # lifted off: a later descent is a retry
        self._prev = dict(stud) if stud is not None else None


def _run_episode(index: int) -> dict[str, Any]:
    job: _Job = _WORKER["job"]
    if _WORKER.get("policy") is None:  # once per worker
        _WORKER["policy"] = _resolve(job.kind.make)(job.spec)
    # A fresh env per episode (~0.1 s): PyBullet keeps contact caches and constraint ids across
    # resets, so an env reused after other episodes does not replay a seed bit for bit, and the
    # results would depend on which worker ran which episodes before.
    old_env = _WORKER.pop("env", None)
    if old_env is not None:
        old_env.close()
    env = _WORKER["env"] = _resolve(job.env_factory)(**job.env_kwargs)
    policy: Policy = _WORKER["policy"]
    seed = job.seed + index
    t_start = time.perf_counter()

    _seed_global_rngs(seed)
    obs, info = env.reset(seed=seed)
    _reset_policy(policy, seed)

    writer = None
    if job.video_dir is not None:
        from cmaskill.video import VideoWriter, camera_images

        # room for attention bars only for policies that report attention
        slots = len(names.MODALITIES) if hasattr(policy, "last_attention") else 0
        writer = VideoWriter(Path(job.video_dir) / f"episode_{index:03d}_seed{seed}.mp4", bar_slots=slots)
        writer.add(camera_images(obs), f"seed {seed}  step 0  reset")

    visited: list[str] = []
    primitive_steps: dict[str, int] = {}
    approach = _InsertionApproach()
    policy_s = 0.0
    steps = 0
    success = bool(info.get("success", False))
    stage = str(info.get("stage", names.STAGES[0]))
    error: str | None = None
    try:
        while steps < _HARD_STEP_CAP:
            t0 = time.perf_counter()
            action = policy.select_action(obs)
            policy_s += time.perf_counter() - t0
            primitive = getattr(policy, "primitive", None)
            if primitive is not None:
                primitive = str(primitive)
                primitive_steps[primitive] = primitive_steps.get(primitive, 0) + 1
                if not visited or visited[-1] != primitive:
                    visited.append(primitive)
            obs, _reward, terminated, truncated, info = env.step(action)
            steps += 1
            success = success or bool(info.get("success", False))
            stage = str(info.get("stage", stage))
            approach.update(info.get("stud"), steps)
            if writer is not None:
                text = f"seed {seed}  step {steps}  {primitive or ''}  [{stage}]"
                writer.add(camera_images(obs), text, _attention_weights(policy))
            if terminated or truncated:
                break
    except UserError:
        raise  # bad input (e.g. a policy emitting NaN actions) must surface, not count as a failure
    except Exception as exc:  # noqa: BLE001 - one simulator crash must not lose a long evaluation
        # the episode counts as a failure at the stage it reached (the next one gets a fresh env)
        error = f"{type(exc).__name__}: {exc}"
    finally:
        if writer is not None:
            writer.close()

    record: dict[str, Any] = {
        "index": index,
        "seed": seed,
        "success": success,
        "steps": steps,
        "stage": stage,
        "primitives_visited": visited,
        "primitives_in_order": primitives_in_order(visited, getattr(policy, "skill_names", None)),
        "primitive_steps": primitive_steps,
        "screw_turns": float(info.get("screw_turns", 0.0)),
        "insertion": approach.result,
        "policy_ms_per_step": 1000.0 * policy_s / max(steps, 1),
        "wall_s": time.perf_counter() - t_start,
        "error": error,
        "final_obs_digest": _obs_digest(obs),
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


def _close_worker() -> None:
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()
    _WORKER.clear()


# ---- evaluate ---------------------------------------------------------------------------------------


def _mp_context() -> mp.context.BaseContext:
    # never fork: PyBullet clients and torch threads do not survive a fork reliably
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def env_kwargs_for(
    spec: PolicySpec, randomness: str, env_overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Env constructor kwargs: what the policy kind needs, then ``randomness``, then the overrides."""
    kwargs: dict[str, Any] = {}
    kind = _policy_kind(spec)
    if kind.env_kwargs is not None:
        kwargs.update(_resolve(kind.env_kwargs)(spec))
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
        "insertion": _summarize_insertion(records),
    }


# the thread catches a stud tip within 3 mm of the sleeve axis (cmaskill_sim.screw.ENGAGE_OFFSET)
CATCH_RADIUS_MM = 3.0


def _summarize_insertion(records: list[dict[str, Any]]) -> dict[str, Any]:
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
        kind=_policy_kind(policy_spec),
        seed=seed,
        env_factory=env_factory,
        env_kwargs=env_kwargs,
        video_dir=None if video_dir is None else str(video_dir),
        threads=threads_per_worker,
    )
    workers = min(workers, episodes)

    from tqdm import tqdm

    bar = tqdm(total=episodes, unit="ep", disable=not progress, desc=f"rollout {policy_spec.kind}")
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def _collect(record: dict[str, Any]) -> None:
        records.append(record)
        bar.update(1)
        done_ok = sum(1 for r in records if r["success"])
        bar.set_postfix(success=f"{done_ok}/{len(records)}")

    try:
        if workers == 1:
            saved = dict(_WORKER)
            _init_worker(job, subprocess=False)
            # In-process episodes get the same torch thread count as a worker would: with the default
            # (all cores) a learned policy's small batch-1 inference was ~35x slower on a loaded machine.
            torch = None
            if threads_per_worker > 0 and (policy_spec.kind != "expert" or "torch" in sys.modules):
                import torch
            prev_threads = torch.get_num_threads() if torch is not None else 0
            if torch is not None:
                torch.set_num_threads(threads_per_worker)
            try:
                for i in range(episodes):
                    _collect(_run_episode(i))
            finally:
                if torch is not None:
                    torch.set_num_threads(prev_threads)
                _close_worker()
                _WORKER.update(saved)
        else:
            with _mp_context().Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:
                for record in pool.imap_unordered(_run_episode, range(episodes), chunksize=1):
                    _collect(record)
    finally:
        bar.close()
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
class RolloutConfig:
    """Settings of one ``cmaskill rollout`` run (JSON-able; validated on construction).

    policy: the policy to run. episodes, seed: episode i uses env seed seed + i. randomness: "low"/"med".
    workers: processes. cameras: False = camera-free env (fast; no video). image_size: camera side in
    pixels (None = env default). video_dir: write MP4s there. json_path: write the result there.
    env_options: extra env constructor kwargs (e.g. {"physics": "fast"}; cameras/image_size win).
    """

    policy: PolicySpec = field(default_factory=PolicySpec)
    episodes: int = 10
    seed: int = 0
    randomness: str = "low"
    workers: int = 1
    cameras: bool = True
    image_size: int | None = None
    video_dir: str | None = None
    json_path: str | None = None
    progress: bool = True
    env_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.env_options, dict) or not all(isinstance(k, str) for k in self.env_options):
            raise UserError(f"env_options must be a JSON object of env settings, got {self.env_options!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise UserError(f"episodes must be a positive integer, got {self.episodes!r}")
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
    if config.policy.kind == "checkpoint":
        result["sampler"] = effective_sampler(config.policy.path, False, config.policy.options)
    if config.policy.kind == "hierarchical":
        from cmaskill.skills.hierarchical import split_options, switch_rule

        sampler, switch = split_options(config.policy.options)
        result["sampler"] = effective_sampler(config.policy.path, True, sampler)
        result["switch"] = switch_rule(config.policy.path, override=switch).to_dict()  # the rule that ran
    if config.json_path is not None:
        path = Path(config.json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _training_seed_overlap(config: RolloutConfig) -> list[int]:
    """Rollout seeds that were also training-demo seeds (empty when unknown or for the expert)."""
    if config.policy.kind == "expert" or config.policy.path is None:
        return []
    from cmaskill.checkpoint_policy import training_seeds

    path = Path(config.policy.path)
    if config.policy.kind == "hierarchical":  # a skills run: its first skill's checkpoint knows the data
        skill_dirs = sorted(path.glob("skill_*"))
        if not skill_dirs:
            return []
        path = skill_dirs[0]
    try:
        seeds = training_seeds(path)
    except UserError:
        return []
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
