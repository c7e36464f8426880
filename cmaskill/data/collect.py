"""`cmaskill collect`: run the scripted expert in worker processes and append demos crash-safely.

Attempt j always uses seed ``cfg.seed + j``; results are committed strictly in attempt order, so the file
does not depend on the number of workers or on where a run was interrupted and resumed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from cmaskill.data import schema
from cmaskill.data.episode import Episode, EpisodeRecorder
from cmaskill.data.files import open_demo_file
from cmaskill.data.provenance import sim_code_version, sim_env_settings, software_versions
from cmaskill.data.writer import DemoWriter
from cmaskill.episodes import ExpertPolicy, Policy, check_expert, episode_env, make_pool, run_episode
from cmaskill.errors import UserError
from cmaskill.options import helped
from cmaskill_sim import names


def record_episode(env: Any, policy: Policy, seed: int) -> Episode:
    """Run ``policy`` in ``env`` from ``env.reset(seed=seed)`` until termination or truncation, recording
    every step (see ``EpisodeRecorder``); the episode's info keeps the final stage and screw turns, and
    the policy's ``episode_stats()`` (the expert's attempts, screw cycles, deliberate misses)."""
    recorder = EpisodeRecorder()
    info = run_episode(env, policy, seed, [recorder]).info
    kept = {k: info[k] for k in ("stage", "stage_index", "screw_turns") if k in info}
    stats = getattr(policy, "episode_stats", None)
    if callable(stats):
        kept["expert"] = stats()
    return recorder.episode(bool(info.get("success", False)), seed, kept)


def render_from_states(env: Any, states: np.ndarray, cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Camera images of every recorded state: ``set_state`` then ``render()`` (front | wrist side by side).

    Returns {camera: (N, H, W, 3) uint8} for ``cameras``. Rendering reads only body and link poses, which
    set_state restores exactly, so the images equal those rendered live (checked in the tests).
    """
    out: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    for state in states:
        env.set_state(state)
        frame = np.asarray(env.render())
        width = frame.shape[1] // len(names.CAMERAS)
        for i, cam in enumerate(names.CAMERAS):
            if cam in out:
                out[cam].append(frame[:, i * width : (i + 1) * width])
    return {c: np.stack(v) for c, v in out.items()}


IMAGE_MODES = ("after_success", "after", "live")


def run_expert_episode(
    seed: int, env_kwargs: dict[str, Any], expert_kwargs: dict[str, Any], images: str = "after_success"
) -> Episode:
    """One scripted-expert episode in a fresh ``OneLegEnv(**env_kwargs)``; the expert gets the same seed.

    ``images``: "live" renders the cameras at every step; "after" runs with no cameras (the expert never
    looks at images) and renders the images afterwards from the recorded states; "after_success" does
    that only for a successful episode (a failed one comes back without camera images). Rendering after
    is faster (the episode runs without cameras) and gives the same images.
    """
    if images not in IMAGE_MODES:
        raise ValueError(f"images must be one of {IMAGE_MODES}, got {images!r}")
    cpu0 = time.process_time()
    cameras = tuple(env_kwargs.get("cameras", names.CAMERAS))
    later = images != "live"
    with episode_env(dict(env_kwargs, cameras=()) if later else env_kwargs) as env:
        episode = record_episode(env, ExpertPolicy(**expert_kwargs), seed)
        if later and cameras and (episode.success or images == "after"):
            episode.obs = {**render_from_states(env, episode.states, cameras), **episode.obs}
    episode.cpu_s = time.process_time() - cpu0
    return episode


def check_expert_source(cfg: CollectConfig, expert_kwargs: dict[str, Any]) -> None:
    """The expert source's check: bad expert settings fail here, before any worker starts."""
    check_expert(expert_kwargs)


@dataclass(frozen=True)
class EpisodeSource:
    """Where a collection's episodes come from.

    name: recorded in the file's settings ("expert"; "takeover": cmaskill.improve.takeover).
    run: ``run(seed, env_kwargs, expert_kwargs, images) -> Episode``, module-level (it is sent to worker
        processes); ``expert_kwargs`` holds the config's expert settings and the source's own.
    env_settings: ``f(env_kwargs)``, the full env config recorded in env_args (UserError for bad settings).
    code_version: ``f()``, identifies the code that makes the episodes (a resumed file must match it).
    check: ``f(cfg, expert_kwargs)``, UserError for settings the source cannot run, before any work.
    expert_kwargs: the source's own settings, recorded with the config's expert settings.
    live_images: the episodes need camera images while they run (a policy that looks at them).
    attempts_per_demo: attempts budgeted per wanted demo when ``max_attempts`` is not given.
    recovery: the share of recovery demos when the config leaves ``recovery`` unset.
    """

    name: str
    run: Callable[..., Episode]
    env_settings: Callable[[dict[str, Any]], dict[str, Any]] = sim_env_settings
    code_version: Callable[[], str] = sim_code_version
    check: Callable[[CollectConfig, dict[str, Any]], None] = check_expert_source
    expert_kwargs: dict[str, Any] = field(default_factory=dict)
    live_images: bool = False
    attempts_per_demo: int = 2
    recovery: float = 0.0


# the expert's demos by default: half show a missed insertion and a retry, the demos of the best
# measured recipe (docs/results/README.md, "Current best recipe")
RECOVERY_SHARE = 0.5
EXPERT_SOURCE = EpisodeSource("expert", run_expert_episode, recovery=RECOVERY_SHARE)


@dataclass
class CollectConfig:
    """Settings of one collection run (JSON-able; ``settings()`` is what must match on --resume)."""

    n: int = helped(50, help="Successful demos to collect.")
    out: str = helped("data/one_leg.h5", help="HDF5 file to write.")
    seed: int = helped(0, help="Attempt j uses seed + j (env reset and expert).")
    randomness: str = helped(
        "low", help="Initial-pose randomness: " + ", ".join(names.RANDOMNESS_LEVELS) + "."
    )
    workers: int | str = helped(
        "auto", help="Worker processes: 'auto' (CPU count) or an integer; 1 = no pool."
    )
    image_size: int = helped(96, help="Camera image side in pixels.")
    cameras: tuple[str, ...] = helped(names.CAMERAS, help="Comma-separated cameras to record.")
    tactile: bool = True
    max_steps: int = names.MAX_EPISODE_STEPS
    noise: float | None = helped(
        None, help="Expert position noise in m (std, 0..0.01; default: the expert's own)."
    )
    recovery: float | None = helped(
        None,
        help="Share of episodes (0..1) whose first insertion the expert misses on purpose (stud 4-8 mm "
        "off the axis, down onto the sleeve wall), then lifts, re-aligns and inserts: demos that show a "
        "recovery (default: 0.5 for expert demos, the recipe's; 0 = clean demos).",
    )
    keep_failures: bool = helped(False, help="Also store failed episodes (in mask/failed).")
    live_images: bool = helped(
        False, help="Render cameras during the run (default: re-render successes from states)."
    )
    max_attempts: int | None = helped(
        None, help="Give up after this many attempts (default 2n+20; 5n+20 with --takeover)."
    )
    resume: bool = helped(False, help="Continue an interrupted file up to --n.")
    overwrite: bool = helped(False, help="Replace an existing file.")
    env_options: dict[str, Any] = field(default_factory=dict)  # extra env kwargs

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        if not isinstance(self.n, int) or self.n < 1:
            raise UserError(f"n must be an integer >= 1, got {self.n!r} (e.g. --n 50)")
        if self.randomness not in names.RANDOMNESS_LEVELS:
            raise UserError(
                f"randomness must be one of {', '.join(names.RANDOMNESS_LEVELS)}, got {self.randomness!r}"
            )
        if isinstance(self.workers, str):
            if self.workers != "auto":
                try:
                    self.workers = int(self.workers)
                except ValueError:
                    raise UserError(
                        f"workers must be 'auto' or an integer >= 1, got {self.workers!r}"
                    ) from None
        if not isinstance(self.workers, str) and self.workers < 1:
            raise UserError(f"workers must be 'auto' or an integer >= 1, got {self.workers!r}")
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 512:
            raise UserError(f"image_size must be an integer in [16, 512], got {self.image_size!r}")
        bad = [c for c in self.cameras if c not in names.CAMERAS]
        if bad:
            raise UserError(f"cameras must be among {', '.join(names.CAMERAS)}, got {', '.join(bad)}")
        if not 1 <= self.max_steps <= 100_000:
            raise UserError(f"max_steps must be in [1, 100000], got {self.max_steps!r}")
        if self.noise is not None and self.noise < 0:
            raise UserError(f"noise must be >= 0, got {self.noise!r}")
        if self.recovery is not None and not 0 <= self.recovery <= 1:
            raise UserError(
                f"recovery must be a share in [0, 1], got {self.recovery!r} (e.g. --recovery 0.5)"
            )
        if self.max_attempts is not None and self.max_attempts < 1:
            raise UserError(f"max_attempts must be >= 1, got {self.max_attempts!r}")
        if self.resume and self.overwrite:
            raise UserError("choose one of --resume and --overwrite, not both")
        if not str(self.out):
            raise UserError("out must be a file path, got ''")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cameras"] = list(self.cameras)
        return d

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the env (OneLegEnv(**kwargs))."""
        kw: dict[str, Any] = {
            "randomness": self.randomness,
            "image_size": self.image_size,
            "cameras": tuple(self.cameras),
            "tactile": self.tactile,
            "max_steps": self.max_steps,
        }
        kw.update(self.env_options)
        return kw

    def expert_kwargs(self, source: EpisodeSource = EXPERT_SOURCE) -> dict[str, Any]:
        """The expert's settings for ``source`` (an unset recovery share is the source's default)."""
        kw: dict[str, Any] = {}
        if self.noise is not None:
            kw["noise"] = float(self.noise)
        recovery = source.recovery if self.recovery is None else self.recovery
        if self.recovery is not None or recovery:
            kw["recovery"] = float(recovery)
        return kw

    def settings(self, source: EpisodeSource = EXPERT_SOURCE) -> dict[str, Any]:
        """Everything that determines the demos of ``source`` (JSON-able); a resumed run must match it
        exactly."""
        env = self.env_kwargs()
        env["cameras"] = list(env["cameras"])
        return {
            "seed": self.seed,
            "source": source.name,
            "env_kwargs": env,
            "expert_kwargs": {**self.expert_kwargs(source), **source.expert_kwargs},
            "keep_failures": self.keep_failures,
            "live_images": self.live_images,
            "format_version": schema.FORMAT_VERSION,
        }

    def resolved_workers(self) -> int:
        return (os.cpu_count() or 1) if self.workers == "auto" else int(self.workers)  # type: ignore[arg-type]

    def resolved_max_attempts(self, source: EpisodeSource = EXPERT_SOURCE) -> int:
        if self.max_attempts is not None:
            return self.max_attempts
        return source.attempts_per_demo * self.n + 20


def _json_norm(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def _check_out_path(cfg: CollectConfig) -> Path:
    """Validate --out before any work (existing file, directory, writability)."""
    out = Path(cfg.out)
    if out.is_dir():
        raise UserError(f"out {out} is a directory; give a file path such as {out / 'one_leg.h5'}")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(
            f"cannot create the folder {parent} for --out ({exc.strerror}); choose a writable path"
        ) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"cannot write to {parent} (permission denied); choose a writable --out")
    if out.exists():
        if not (cfg.resume or cfg.overwrite):
            raise UserError(f"{out} exists; pass --resume to continue it or --overwrite to replace it")
        if cfg.resume and not os.access(out, os.W_OK):
            raise UserError(f"cannot write to {out} (permission denied); --resume needs a writable file")
    return out


def _open_resume(out: Path, wanted: dict[str, Any]) -> DemoWriter:
    if not h5py.is_hdf5(out):
        raise UserError(f"{out} is not an HDF5 file; cannot --resume it (use --overwrite to replace it)")
    # compare settings read-only first, so a refused resume never opens the file for writing
    with open_demo_file(out) as f:
        raw = f[schema.DATA].attrs.get(schema.COLLECT_SETTINGS)
        if raw is None:
            raise UserError(
                f"--resume: {out} was not written by cmaskill collect (no {schema.COLLECT_SETTINGS})"
            )
        stored = json.loads(raw)
    if stored != wanted:
        raise UserError(
            f"--resume: {out} was collected with other settings ({_diff(stored, wanted)}); rerun with the "
            f"same settings or use --overwrite"
        )
    return DemoWriter.append_to(out)


def _diff(stored: dict[str, Any], wanted: dict[str, Any], prefix: str = "") -> str:
    parts = []
    for key in sorted(set(stored) | set(wanted)):
        a, b = stored.get(key, "<unset>"), wanted.get(key, "<unset>")
        if isinstance(a, dict) and isinstance(b, dict):
            sub = _diff(a, b, f"{prefix}{key}.")
            if sub:
                parts.append(sub)
        elif a != b:
            parts.append(f"{prefix}{key}: file {a!r}, now {b!r}")
    return "; ".join(parts)


class _DeferSignals:
    """Hold SIGINT/SIGTERM while a demo is committed and raise KeyboardInterrupt right after, so Ctrl-C
    (or a scheduler's SIGTERM) never stops the writer between linking a demo and updating the masks."""

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self) -> _DeferSignals:
        self.caught: int | None = None
        self._old: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in self._SIGNALS:
                self._old[sig] = signal.signal(sig, self._hold)
        return self

    def _hold(self, signum: int, frame: Any) -> None:
        self.caught = signum

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        if self.caught is not None and exc[0] is None:
            raise KeyboardInterrupt


def _sigterm_as_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


_DEAD_WORKER = (
    "a collect worker process died (see its error above; a script that calls collect with workers > 1 "
    "needs an `if __name__ == '__main__':` guard); finished demos are kept - fix the cause, then rerun "
    "with --resume"
)


def collect(
    cfg: CollectConfig, progress: bool = True, source: EpisodeSource = EXPERT_SOURCE
) -> dict[str, Any]:
    """Collect ``cfg.n`` successful demos of ``source`` into ``cfg.out`` (see module doc); returns a
    JSON-able summary.

    Raises UserError for bad settings or paths before doing any work. Ctrl-C stops cleanly: committed
    demos are kept and the summary says ``interrupted``.
    """
    env_settings = _json_norm(source.env_settings(cfg.env_kwargs()))  # UserError on bad env settings
    source.check(cfg, {**cfg.expert_kwargs(source), **source.expert_kwargs})
    out = _check_out_path(cfg)
    settings = _json_norm({**cfg.settings(source), "code_version": source.code_version()})
    if cfg.resume and out.exists():
        writer = _open_resume(out, settings)
    else:
        env_args = {
            "env_name": names.ENV_ID,
            "type": schema.ROBOMIMIC_GYM_TYPE,
            "env_kwargs": env_settings,
            "collection": settings,
            "versions": software_versions(),
        }
        writer = DemoWriter.create(out, _json_norm(env_args), settings)

    workers = cfg.resolved_workers()
    max_attempts = cfg.resolved_max_attempts(source)
    start_successes, start_attempts = writer.num_success, writer.attempts
    t0 = time.perf_counter()
    pool = make_pool(workers, dead_worker=_DEAD_WORKER)
    bar = tqdm(
        total=cfg.n,
        initial=min(writer.num_success, cfg.n),
        unit="demo",
        disable=not progress,
        dynamic_ncols=True,
    )
    interrupted = finished = False
    cpu_s = 0.0  # worker CPU time of the attempts consumed (a load-independent cost measure)
    reasons: dict[str, int] = {}  # failed attempts of this run by cause
    main_thread = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _sigterm_as_interrupt) if main_thread else None
    try:
        env_kwargs, expert_kwargs = cfg.env_kwargs(), {**cfg.expert_kwargs(source), **source.expert_kwargs}
        images = "after" if cfg.keep_failures else "after_success"
        if cfg.live_images or source.live_images:
            images = "live"
        next_attempt = writer.attempts
        pending: deque[tuple[int, Any]] = deque()
        while writer.num_success < cfg.n:
            # keep every worker busy (2 in flight each), never beyond the attempt budget
            while len(pending) < 2 * workers and next_attempt < max_attempts:
                seed = cfg.seed + next_attempt
                pending.append(
                    (next_attempt, pool.submit(source.run, seed, env_kwargs, expert_kwargs, images))
                )
                next_attempt += 1
            if not pending:
                break  # attempt budget spent
            attempt, result = pending.popleft()
            try:
                episode: Episode = result.get()
            except Exception as exc:  # a bug in the sim or expert: say which episode, keep the file
                raise RuntimeError(
                    f"episode attempt {attempt} (seed {cfg.seed + attempt}) failed: {exc!r}; "
                    f"{writer.num_demos} finished demos are kept in {writer.path}"
                ) from exc
            cpu_s += episode.cpu_s
            if not episode.success:  # why, where the source says (e.g. a takeover whose policy did not miss)
                why = str(episode.info.get("failure", "the episode did not succeed"))
                reasons[why] = reasons.get(why, 0) + 1
            if episode.source is None:
                episode.source = source.name
            with _DeferSignals():
                if episode.success or cfg.keep_failures:
                    writer.append(episode, attempt)
                else:
                    writer.record_failure(attempt)
            bar.set_postfix(attempts=writer.attempts, failed=writer.failures, refresh=not episode.success)
            if episode.success:
                bar.update(1)
        finished = True
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old_term)
        bar.close()
        pool.terminate()
        # a new file replaces --out only once it holds a demo or the run finished normally
        kept = writer.close(publish=finished)
    wall = time.perf_counter() - t0
    new = writer.num_success - start_successes
    return {
        "path": str(kept) if kept else None,
        "demos": writer.num_demos,
        "successful_demos": writer.num_success,
        "wanted": cfg.n,
        "complete": writer.num_success >= cfg.n,
        "interrupted": interrupted,
        "attempts": writer.attempts,
        "failures": writer.failures,
        "new_demos": new,
        "new_attempts": writer.attempts - start_attempts,
        "workers": workers,
        "wall_s": round(wall, 3),
        "demos_per_s": round(new / wall, 4) if wall > 0 else None,
        "file_bytes": kept.stat().st_size if kept and kept.exists() else 0,
        "episode_cpu_s": round(cpu_s, 2),
        "episode_cpu_s_per_demo": round(cpu_s / new, 2) if new else None,
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
    }
