"""The episode runner every caller shares: the policy protocol and registry, one episode loop, the env
each episode runs in, and the worker pool.

``collect`` (expert demos), ``rollout`` (closed-loop evaluation), the takeover collection
(cmaskill.improve), ``replay`` and the expert stills (cmaskill.video) all run their episodes through
``run_episode``; what each of them keeps from an episode is a ``Recorder``.

The policy protocol: ``reset()`` (or ``reset(seed=...)`` when the policy takes a seed: see
``reset_policy``) and ``select_action(obs) -> (10,) action``. Optional attributes, read after each
``select_action``: ``primitive`` (str or None, the label of the action just selected), ``deliberate``
(True on the steps of a deliberate mistake), ``last_attention`` ({modality: weight} or None),
``skill_names`` (a hierarchical policy's skills), and the method ``episode_stats() -> dict`` (extra
JSON-able numbers for the episode record). The scripted expert fits it through ``ExpertPolicy``;
learned policies (cmaskill.policy, cmaskill.skills.hierarchical) fit it as they are.

Policies are described by a picklable ``PolicySpec`` and built inside each worker by the factory
registered for ``spec.kind``. A factory is named by an import string ("module:function"), so that
workers started with "spawn" resolve it by importing the module, and so that this module need not
import the (higher) modules that define learned policies.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import inspect
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from cmaskill.errors import UserError
from cmaskill_sim import names
from cmaskill_sim.expert import ScriptedExpert

DEFAULT_ENV_FACTORY = "cmaskill_sim.env:OneLegEnv"
# A runaway guard only: the env truncates at its own max_steps (700 by default).
HARD_STEP_CAP = 100_000
# Default first seed for learned policies: far above any collect seed (collect uses seed + attempt).
UNSEEN_SEED_BASE = 100_000
# First seed of the episodes a learned policy runs to make its own training demos (cmaskill improve):
# evaluations use seeds in [UNSEEN_SEED_BASE, IMPROVE_SEED_BASE), so a policy never trains on an
# evaluation episode's initial configuration.
IMPROVE_SEED_BASE = 500_000


class Policy(Protocol):
    """What the runner needs from a policy (see the module docstring for the optional parts)."""

    def reset(self) -> None: ...

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


# ---- policy specs and the kind registry -------------------------------------------------------------


@dataclass
class PolicySpec:
    """Picklable description of a policy; turned into a policy by ``make_policy``.

    kind: a registered kind ("expert", "checkpoint", "hierarchical"; see ``register_policy_kind``).
    path: checkpoint folder or file for learned kinds (None for the expert).
    device: torch device for learned kinds ("cpu", "cuda", "auto").
    options: kind-specific JSON-able settings (expert: ``noise``; learned: sampler settings).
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


MASK_OPTION = "mask"  # the spec option of ``rollout --mask``: a list (every policy) or {skill: list}


def parse_mask(text: str | None) -> list[str] | dict[str, list[str]] | None:
    """``rollout --mask``: "m1,m2" (a list: the flat policy, or every skill of a hierarchy) or
    "skill:m1,m2;skill:m3" (per skill of a hierarchy, by name). None or "" = no mask. Only the syntax
    is checked here; which modalities and skills exist, the policy's check does."""
    if not text or not text.strip():
        return None
    if ":" not in text:
        mods = [m.strip() for m in text.split(",") if m.strip()]
        if not mods:
            raise UserError(f"--mask {text!r} names no modality; give a comma list like front_rgb,tactile")
        return mods
    out: dict[str, list[str]] = {}
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        skill, sep, mods_text = part.partition(":")
        mods = [m.strip() for m in mods_text.split(",") if m.strip()]
        if not sep or not skill.strip() or not mods or skill.strip() in out:
            raise UserError(
                f"--mask {text!r}: write 'SKILL:m1,m2;SKILL:m3' with each skill once and at least one "
                "modality per skill (or a plain comma list of modalities)"
            )
        out[skill.strip()] = mods
    return out


@dataclass(frozen=True)
class PolicyKind:
    """What a kind of policy knows about itself: import strings "module:function", all but ``make``
    optional.

    make: ``f(spec: PolicySpec) -> Policy`` (called once per worker).
    env_kwargs: ``f(spec) -> dict`` of env constructor kwargs the policy needs (e.g. the cameras and
        image size a checkpoint was trained with); the user's overrides win over them.
    check: ``f(spec) -> None``, UserError when ``spec.options`` do not fit the policy (run once, in the
        parent, before any worker starts).
    describe: ``f(spec) -> dict`` of fields a rollout result adds (e.g. the sampler settings that ran).
    training_seeds: ``f(spec) -> set[int] | None``, the env seeds of the policy's training demos (None
        when unknown).
    """

    make: str
    env_kwargs: str | None = None
    check: str | None = None
    describe: str | None = None
    training_seeds: str | None = None


_POLICY_KINDS: dict[str, PolicyKind] = {
    "expert": PolicyKind(make="cmaskill.episodes:make_expert_policy"),
    # a flat policy from `cmaskill train`
    "checkpoint": PolicyKind(
        make="cmaskill.checkpoint_policy:make_checkpoint_policy",
        env_kwargs="cmaskill.checkpoint_policy:checkpoint_env_kwargs",
        check="cmaskill.checkpoint_policy:check_checkpoint_spec",
        describe="cmaskill.checkpoint_policy:describe_checkpoint_spec",
        training_seeds="cmaskill.checkpoint_policy:checkpoint_training_seeds",
    ),
    # selector + per-skill policies from `cmaskill train-skills`
    "hierarchical": PolicyKind(
        make="cmaskill.skills.hierarchical:make_hierarchical_policy",
        env_kwargs="cmaskill.skills.hierarchical:hierarchical_env_kwargs",
        check="cmaskill.skills.hierarchical:check_hierarchical_spec",
        describe="cmaskill.skills.hierarchical:describe_hierarchical_spec",
        training_seeds="cmaskill.skills.hierarchical:hierarchical_training_seeds",
    ),
}


def register_policy_kind(kind: str, make: str, env_kwargs: str | None = None, **hooks: str) -> None:
    """Register (or replace) ``kind``: ``make``, ``env_kwargs`` and the other ``PolicyKind`` hooks are
    import strings "module:function"."""
    for target in (make, env_kwargs, *hooks.values()):
        if target is not None and ":" not in target:
            raise ValueError(f"policy factory must be 'module:function', got {target!r}")
    _POLICY_KINDS[kind] = PolicyKind(make=make, env_kwargs=env_kwargs, **hooks)


def unregister_policy_kind(kind: str) -> None:
    """Forget a kind registered with ``register_policy_kind`` (no error when it is unknown)."""
    _POLICY_KINDS.pop(kind, None)


def policy_kinds() -> tuple[str, ...]:
    """The registered kinds."""
    return tuple(_POLICY_KINDS)


def resolve(target: str) -> Callable[..., Any]:
    """The object an import string "module:function" names (imports the module)."""
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def policy_kind(spec: PolicySpec) -> PolicyKind:
    """The registered kind of ``spec`` (UserError naming the known kinds when it is unknown)."""
    kind = _POLICY_KINDS.get(spec.kind)
    if kind is None:
        raise UserError(f"unknown policy kind {spec.kind!r}; known: {', '.join(_POLICY_KINDS)}")
    return kind


def make_policy(spec: PolicySpec) -> Policy:
    """Build the policy described by ``spec`` (inside the calling process)."""
    return resolve(policy_kind(spec).make)(spec)


def policy_env_kwargs(spec: PolicySpec) -> dict[str, Any]:
    """The env constructor kwargs the policy kind of ``spec`` needs (empty when it names none)."""
    hook = policy_kind(spec).env_kwargs
    return dict(resolve(hook)(spec)) if hook is not None else {}


def check_policy_spec(spec: PolicySpec) -> None:
    """UserError when ``spec.options`` do not fit its policy (the kind's ``check``; none: no check)."""
    hook = policy_kind(spec).check
    if hook is not None:
        resolve(hook)(spec)


def describe_policy_spec(spec: PolicySpec) -> dict[str, Any]:
    """The fields a rollout result adds for ``spec`` (the kind's ``describe``; none: no fields)."""
    hook = policy_kind(spec).describe
    return dict(resolve(hook)(spec)) if hook is not None else {}


_CACHED: dict[str, Policy] = {}  # policies built by ``cached_policy`` in this process


def cached_policy(spec: PolicySpec) -> Policy:
    """The policy of ``spec``, built once per process and then reused (a collect source's worker runs
    many episodes of one policy; loading a checkpoint per episode would cost more than the episode).
    Learned policies loaded here run torch on one thread: the workers already share the cores."""
    key = json.dumps(spec.to_dict(), sort_keys=True)
    if key not in _CACHED:
        _CACHED[key] = make_policy(spec)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    return _CACHED[key]


def policy_training_seeds(spec: PolicySpec) -> set[int] | None:
    """The env seeds of the policy's training demos (the kind's ``training_seeds``; None: unknown)."""
    hook = policy_kind(spec).training_seeds
    return resolve(hook)(spec) if hook is not None else None


# ---- the scripted expert behind the protocol --------------------------------------------------------


class ExpertPolicy:
    """The scripted expert behind the policy protocol: a fresh, seeded ``ScriptedExpert`` per episode.

    The expert needs the first observation to plan, so it is (re)built at the first ``select_action``
    after ``reset``. ``expert_kwargs`` are ``ScriptedExpert`` settings (noise, recovery).
    """

    def __init__(self, **expert_kwargs: Any) -> None:
        self.expert_kwargs = expert_kwargs
        self.primitive: str | None = None
        self._seed = 0
        self._expert: ScriptedExpert | None = None

    def reset(self, seed: int | None = None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self._expert = None
        self.primitive = None

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if self._expert is None:
            self._expert = ScriptedExpert(seed=self._seed, **self.expert_kwargs)
            self._expert.reset(obs)
        action = self._expert.act(obs)
        self.primitive = self._expert.primitive
        return action

    @property
    def deliberate(self) -> bool:
        """True on the steps of the expert's deliberate miss (``recovery``)."""
        return bool(self._expert is not None and self._expert.deliberate)

    def episode_stats(self) -> dict[str, Any]:
        return self._expert.episode_stats() if self._expert is not None else {}


def make_expert_policy(spec: PolicySpec) -> ExpertPolicy:
    """Factory for kind "expert" (option ``noise``: action noise of the scripted expert)."""
    noise = spec.options.get("noise")
    return ExpertPolicy() if noise is None else ExpertPolicy(noise=float(noise))


def check_expert(expert_kwargs: Mapping[str, Any]) -> None:
    """Build one expert in this process so bad settings fail here (UserError), before any worker."""
    try:
        ScriptedExpert(seed=0, **expert_kwargs)
    except (TypeError, ValueError) as exc:
        raise UserError(f"bad expert settings {dict(expert_kwargs)}: {exc}") from None


# ---- seeding ----------------------------------------------------------------------------------------


def reset_policy(policy: Policy, seed: int | None) -> None:
    """Start an episode: ``policy.reset(seed=seed)`` when its ``reset`` takes a seed, else ``reset()``."""
    try:
        accepts_seed = "seed" in inspect.signature(policy.reset).parameters
    except (TypeError, ValueError):
        accepts_seed = False
    if accepts_seed:
        policy.reset(seed=seed)
    else:
        policy.reset()


def seed_global_rngs(seed: int) -> None:
    """Seed torch's global generator (when torch is loaded) for episode ``seed``.

    Learned policies sample their diffusion noise from it: seeded per episode, the result of episode i
    does not depend on which worker ran which episodes before it.
    """
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


# ---- what an episode reports ------------------------------------------------------------------------


class InsertionApproach:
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
        """Feed the env's ``info["stud"]`` after step number ``step`` (1 = the first step)."""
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


@dataclass
class Step:
    """One env step as recorders see it: ``t`` steps have been taken, this one included."""

    t: int
    obs_before: Mapping[str, np.ndarray]
    action: np.ndarray
    primitive: str | None  # the policy's label of the action (its ``primitive`` after select_action)
    deliberate: bool  # the policy's ``deliberate`` flag of the action
    obs: Mapping[str, np.ndarray]
    reward: float
    terminated: bool
    truncated: bool
    info: Mapping[str, Any]


class Recorder:
    """What a caller keeps from an episode; every hook is optional (the defaults do nothing).

    ``start`` sees the first observation; ``before_action`` sees the observation the policy is about to
    act on (``t`` steps taken so far) and ``after_step`` each step; either may return a reason to stop
    the episode there (a string), which ends the loop before the action (``before_action``) or after the
    step (``after_step``). ``finish`` always runs, also when the episode raised.
    """

    def start(self, env: Any, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        return None

    def before_action(self, obs: Mapping[str, np.ndarray], info: Mapping[str, Any], t: int) -> str | None:
        return None

    def after_step(self, step: Step) -> str | None:
        return None

    def finish(self) -> None:
        return None


@dataclass
class EpisodeResult:
    """The outcome of ``run_episode``.

    steps: env steps taken. success: the env reported success at any step (or at reset). stage: the
    furthest stage the last info named. obs, info: the last observation and info. stop: the reason a
    recorder stopped the episode (None: terminated, truncated or the step cap). error: "Type: message"
    of an exception caught with ``catch_errors`` (the episode then ends at the step it reached).
    policy_s: seconds spent in ``select_action``; wall_s: seconds of the whole episode.
    """

    seed: int | None
    steps: int
    success: bool
    stage: str
    obs: Mapping[str, np.ndarray]
    info: Mapping[str, Any]
    stop: str | None = None
    error: str | None = None
    policy_s: float = 0.0
    wall_s: float = 0.0


def run_episode(
    env: Any,
    policy: Policy,
    seed: int | None,
    recorders: Sequence[Recorder] = (),
    *,
    max_steps: int = HARD_STEP_CAP,
    catch_errors: bool = False,
) -> EpisodeResult:
    """Run ``policy`` in ``env`` for one episode and return its outcome.

    The episode starts from ``env.reset(seed=seed)`` with torch's generator and the policy seeded with
    ``seed`` (see ``seed_global_rngs``, ``reset_policy``); ``seed`` None continues from the env's current
    state (e.g. after ``env.set_state``) with an empty first observation and no seeding. It ends when the
    env terminates or truncates, a recorder stops it, or after ``max_steps`` steps.

    ``catch_errors``: an exception inside the loop (a simulator crash) ends the episode as a failure at
    the step it reached, with ``error`` set, so one crash does not lose a long evaluation; a UserError
    (bad input, e.g. a policy emitting NaN actions) always propagates.
    """
    t_start = time.perf_counter()
    if seed is None:
        obs: Mapping[str, np.ndarray] = {}
        info: Mapping[str, Any] = {}
        reset_policy(policy, None)
    else:
        seed_global_rngs(seed)
        obs, info = env.reset(seed=seed)
        reset_policy(policy, seed)
    success = bool(info.get("success", False))
    stage = str(info.get("stage", names.STAGES[0]))
    steps, policy_s = 0, 0.0
    stop: str | None = None
    error: str | None = None
    try:
        for recorder in recorders:
            recorder.start(env, obs, info)
        while steps < max_steps and stop is None:
            for recorder in recorders:
                stop = recorder.before_action(obs, info, steps)
                if stop is not None:
                    break
            if stop is not None:
                break
            t0 = time.perf_counter()
            action = policy.select_action(obs)
            policy_s += time.perf_counter() - t0
            primitive = getattr(policy, "primitive", None)
            deliberate = bool(getattr(policy, "deliberate", False))
            next_obs, reward, terminated, truncated, info = env.step(action)
            steps += 1
            success = success or bool(info.get("success", False))
            stage = str(info.get("stage", stage))
            step = Step(
                steps,
                obs,
                action,
                primitive,
                deliberate,
                next_obs,
                float(reward),
                terminated,
                truncated,
                info,
            )
            obs = next_obs
            for recorder in recorders:
                stop = recorder.after_step(step) or stop
            if terminated or truncated:
                break
    except UserError:
        raise
    except Exception as exc:
        if not catch_errors:
            raise
        error = f"{type(exc).__name__}: {exc}"
    finally:
        for recorder in recorders:
            recorder.finish()
    return EpisodeResult(
        seed=seed,
        steps=steps,
        success=success,
        stage=stage,
        obs=obs,
        info=info,
        stop=stop,
        error=error,
        policy_s=policy_s,
        wall_s=time.perf_counter() - t_start,
    )


# ---- the env an episode runs in ---------------------------------------------------------------------

# A fresh env per episode. A used env's reset(seed) replays the seed bit for bit too, but it rebuilds
# the world, so keeping one env per process saved under 1 % of an episode (benchmarks/bench_sim.py).
REUSE_ENV = False
_ENVS: dict[str, Any] = {}


@contextlib.contextmanager
def episode_env(env_kwargs: Mapping[str, Any], factory: str = DEFAULT_ENV_FACTORY) -> Iterator[Any]:
    """The env one episode (or one replay) runs in: ``factory(**env_kwargs)``, closed afterwards.

    Every caller gets its env here, so whether envs are built per episode or reused is decided in one
    place (``REUSE_ENV``).
    """
    if not REUSE_ENV:
        env = resolve(factory)(**env_kwargs)
        try:
            yield env
        finally:
            env.close()
        return
    key = json.dumps([factory, dict(env_kwargs)], sort_keys=True, default=str)
    if key not in _ENVS:
        _ENVS[key] = resolve(factory)(**env_kwargs)
    yield _ENVS[key]


def close_envs() -> None:
    """Close the envs kept for reuse in this process (none while ``REUSE_ENV`` is False)."""
    while _ENVS:
        _ENVS.popitem()[1].close()


# ---- worker processes -------------------------------------------------------------------------------

DEAD_WORKER = (
    "a worker process died (see its error above; a script that runs episodes with workers > 1 needs an "
    "`if __name__ == '__main__':` guard)"
)


def die_with_parent() -> None:
    """Linux: this process is killed when its parent dies, so a killed parent leaves no orphan workers
    running (simulating, or training into a folder a resumed run will write); elsewhere nothing."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def _worker_start(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    # Ctrl-C goes to the whole process group: only the parent handles it and stops the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    if initializer is not None:
        initializer(*initargs)


class Handle(Protocol):
    """A submitted call; ``get()`` returns its result or raises its error."""

    def get(self) -> Any: ...


class _Deferred:
    def __init__(self, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
        self._fn, self._args = fn, args

    def get(self) -> Any:
        return self._fn(*self._args)


class InProcessPool:
    """The pool for one worker: runs a call in this process when its result is asked for."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Handle:
        return _Deferred(fn, args)

    def terminate(self) -> None:
        return None


class _Pending:
    def __init__(self, future: Future, dead_worker: str) -> None:
        self._future, self._dead_worker = future, dead_worker

    def get(self) -> Any:
        try:
            return self._future.result()
        except BrokenProcessPool:
            raise RuntimeError(self._dead_worker) from None


class WorkerPool:
    """Spawn-context worker processes that notice a dead worker instead of hanging.

    Built on ``concurrent.futures.ProcessPoolExecutor``: a worker that dies (a segfault in the
    simulator, a failed start) breaks the pool, and every pending result raises RuntimeError
    (``dead_worker``) at once. (A ``multiprocessing.Pool`` silently replaces such a worker, waits
    forever for its task, and its ``terminate()`` can deadlock on the queue lock the dead worker held.)
    Workers ignore SIGINT (the parent stops the pool) and die with the parent. ``initializer(*initargs)``
    runs once in each worker (module-level and picklable, as every submitted function).
    """

    def __init__(
        self,
        workers: int,
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        dead_worker: str = DEAD_WORKER,
    ) -> None:
        main = sys.modules.get("__main__")
        main_file = getattr(main, "__file__", None)
        # spawn re-runs the parent's main file in each worker; a main read from stdin ("<stdin>") has no
        # file, so hide it while the workers start (they only need importable module-level functions)
        self._hide = isinstance(main_file, str) and not os.path.isfile(main_file)
        self._main, self._main_file = main, main_file
        self._dead_worker = dead_worker
        self._pool = ProcessPoolExecutor(
            workers,
            mp_context=mp.get_context("spawn"),  # never fork: PyBullet clients and torch threads break
            initializer=_worker_start,
            initargs=(initializer, initargs),
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Handle:
        # the executor starts its workers lazily, at submit: hide a file-less main then
        if self._hide:
            del self._main.__file__  # type: ignore[union-attr]
        try:
            return _Pending(self._pool.submit(fn, *args), self._dead_worker)
        except BrokenProcessPool:
            raise RuntimeError(self._dead_worker) from None
        finally:
            if self._hide:
                self._main.__file__ = self._main_file  # type: ignore[union-attr]

    def terminate(self) -> None:
        """Kill the workers: an interrupted or failed run does not wait for the episodes in flight."""
        # the executor's internals are read before shutdown(), which drops them
        processes = list(getattr(self._pool, "_processes", {}).values())
        result_queue = getattr(self._pool, "_result_queue", None)
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            if proc.is_alive():
                proc.kill()
        for proc in processes:
            proc.join(timeout=5)
        # A worker killed while sending a result leaves half a message in the result pipe, and the
        # executor's manager thread (joined at interpreter exit) would wait in recv() for the rest
        # forever. With the workers gone, ours is the pipe's last write end: closing it ends that read
        # with EOF, which the manager treats as a broken pool and exits.
        if result_queue is not None:
            result_queue._writer.close()


def make_pool(
    workers: int,
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    dead_worker: str = DEAD_WORKER,
) -> InProcessPool | WorkerPool:
    """``InProcessPool`` for one worker (``initializer`` is the caller's to run), else a ``WorkerPool``."""
    if workers == 1:
        return InProcessPool()
    return WorkerPool(workers, initializer, initargs, dead_worker)
