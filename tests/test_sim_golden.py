"""Golden episode: the simulator's physics and observations stay bit-identical across speed work.

A 50-demo dataset and a policy depend on the physics as it was recorded, so speed-ups may change the
defaults only if a fixed-seed expert episode is reproduced bit for bit. The golden file holds the
scripted expert's actions of episode seed 0 (low randomness, both cameras at 96 px, tactile on; the
full 208-step episode: push, grasp, insert, screw, assembled) and one SHA-256 digest per step of every
observation key, the full float64 ``get_state()`` vector, the reward, the flags and ``info``.

The replay feeds the STORED actions, so the physics check does not depend on later changes to the
expert; the expert is run beside it and its actions are compared separately.

Float results differ between CPU kinds (numpy picks its SIMD kernels at run time, and one "AMD EPYC"
is not another), so each recording lists the platforms it was made on and the test runs against the one
listing this platform, or skips. ``python tests/test_sim_golden.py --add-platform`` records this
platform's episode (added to the recording it reproduces bit for bit, else stored as a new one): do it
only on a commit whose physics is known unchanged (its tests passed on a recorded platform).

After an intended change of the expert (the actions test fails, the physics test passes):
``python tests/test_sim_golden.py --refresh-expert`` first checks that the stored actions still replay to
the stored digests (the physics is unchanged), then records the new expert episode (other platforms'
recordings are dropped: their expert actions are stale). Regenerating without that check (``--write``) is
only for a deliberate physics change, which the defaults must never have.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pybullet
import pytest

from cmaskill_sim.env import EnvConfig, OneLegEnv
from cmaskill_sim.expert import ScriptedExpert

GOLDEN = Path(__file__).parent / "data" / "sim_golden_seed0.json"
SEED = 0
CONFIG = {"randomness": "low", "image_size": 96, "tactile": True}


def _cpuinfo() -> dict[str, str]:
    """The first CPU's fields from /proc/cpuinfo (empty where there is none)."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields


def _numpy_simd() -> str:
    try:  # the kernels numpy dispatches to on this CPU (private, but the only place numpy says it)
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:
        return "unknown"
    return ",".join(sorted(k for k, on in __cpu_features__.items() if on))


def _platform() -> dict[str, str]:
    # Bit-identity is promised for one build on one kind of CPU; elsewhere the test skips, not fails.
    info = _cpuinfo()
    return {
        "machine": platform.machine(),
        "cpu": info.get("model name") or platform.processor(),
        # virtual machines often name only the vendor line ("AMD EPYC"): family and model tell generations apart
        "cpu_id": f"family {info.get('cpu family', '?')} model {info.get('model', '?')}",
        "numpy_simd": _numpy_simd(),
        "pybullet": str(pybullet.getAPIVersion()),
        "numpy": np.__version__,
    }


def _digest(obs: dict[str, np.ndarray], state: np.ndarray, extra: tuple[Any, ...]) -> str:
    h = hashlib.sha256()
    for key in sorted(obs):
        v = np.ascontiguousarray(obs[key])
        h.update(f"{key}|{v.dtype.str}|{v.shape}|".encode())
        h.update(v.tobytes())
    h.update(np.ascontiguousarray(state, dtype=np.float64).tobytes())
    h.update(repr(extra).encode())
    return h.hexdigest()[:24]


def run_episode(actions: list[np.ndarray] | None) -> dict[str, Any]:
    """Run episode SEED: with ``actions`` None the expert drives it, else the given actions are replayed
    (the expert still runs alongside on the same observations). Returns actions, expert actions, digests."""
    env = OneLegEnv(config=EnvConfig(**CONFIG))
    try:
        obs, info = env.reset(seed=SEED)
        expert = ScriptedExpert(seed=SEED)
        expert.reset(obs)
        digests = [_digest(obs, env.get_state(), (info["stage_index"], info["screw_turns"]))]
        used, proposed = [], []
        n = len(actions) if actions is not None else env.config.max_steps
        for t in range(n):
            a_exp = np.asarray(expert.act(obs), dtype=np.float32)
            a = a_exp if actions is None else np.asarray(actions[t], dtype=np.float32)
            proposed.append(a_exp)
            used.append(a)
            obs, reward, terminated, truncated, info = env.step(a)
            extra = (reward, terminated, truncated, info["stage_index"], info["success"], info["screw_turns"])
            digests.append(_digest(obs, env.get_state(), extra))
            if actions is None and (terminated or truncated):
                break
        return {"actions": used, "expert_actions": proposed, "digests": digests, "final_info": info}
    finally:
        env.close()


def _load() -> dict[str, Any]:
    d = json.loads(GOLDEN.read_text())
    for rec in d["recordings"]:
        rec["actions"] = [np.array(a, dtype=np.float32) for a in rec["actions"]]
    return d


def _this_platform(golden: dict[str, Any]) -> dict[str, Any] | None:
    here = _platform()
    return next((rec for rec in golden["recordings"] if here in rec["platforms"]), None)


@pytest.fixture(scope="module")
def golden_run() -> tuple[dict[str, Any], dict[str, Any]]:
    rec = _this_platform(_load())
    if rec is None:
        pytest.skip(
            f"no golden recording for this platform {_platform()}: python tests/test_sim_golden.py "
            "--add-platform records one (on a commit whose physics is known unchanged)"
        )
    return rec, run_episode(rec["actions"])


def test_golden_episodes_are_full_assemblies() -> None:
    recordings = _load()["recordings"]
    assert recordings
    for rec in recordings:
        assert rec["final_info"]["success"] is True
        assert len(rec["actions"]) == len(rec["digests"]) - 1 >= 150


def test_physics_and_observations_bit_identical(golden_run) -> None:
    golden, run = golden_run
    first_bad = next(
        (t for t, (a, b) in enumerate(zip(golden["digests"], run["digests"], strict=True)) if a != b), None
    )
    assert first_bad is None, (
        f"observations/state differ from the golden episode from step {first_bad} on "
        "(0 = reset): the change is not physics-preserving"
    )


def test_expert_actions_unchanged(golden_run) -> None:
    golden, run = golden_run
    bad = [
        t
        for t, (a, b) in enumerate(zip(golden["actions"], run["expert_actions"], strict=True))
        if not np.array_equal(a, b)
    ]
    assert not bad, (
        f"the expert's actions differ from the golden ones at steps {bad[:5]}...: if the expert was "
        "changed on purpose (and the physics test passes), run python tests/test_sim_golden.py --refresh-expert"
    )


def _record() -> dict[str, Any]:
    run = run_episode(None)
    assert run["final_info"]["success"], "the golden episode should be a successful assembly"
    return {
        "platforms": [_platform()],
        "final_info": run["final_info"],
        "actions": run["actions"],  # _save writes them as floats
        "digests": run["digests"],
    }


def _save(recordings: list[dict[str, Any]]) -> None:
    for rec in recordings:
        rec["actions"] = [[float(v) for v in a] for a in rec["actions"]]
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    out = {"config": CONFIG, "seed": SEED, "recordings": recordings}
    GOLDEN.write_text(json.dumps(out, indent=0) + "\n")
    n_platforms = sum(len(rec["platforms"]) for rec in recordings)
    print(f"wrote {GOLDEN}: {len(recordings)} recording(s) of {n_platforms} platform(s)")


def _main(argv: list[str]) -> str | None:
    golden = _load() if GOLDEN.exists() else {"recordings": []}
    here = _this_platform(golden)
    if "--write" in argv:  # a deliberate physics change: every other platform's recording is stale
        _save([_record()])
    elif "--add-platform" in argv:
        if here is not None:
            return "this platform has a recording already"
        new = _record()
        same = next(
            (
                rec
                for rec in golden["recordings"]
                if rec["digests"] == new["digests"]
                and all(np.array_equal(a, b) for a, b in zip(rec["actions"], new["actions"], strict=True))
            ),
            None,
        )
        if same is not None:  # this platform reproduces that episode bit for bit: list it there
            same["platforms"].append(new["platforms"][0])
            _save(golden["recordings"])
        else:
            _save([*golden["recordings"], new])
    elif "--refresh-expert" in argv:
        if here is None or run_episode(here["actions"])["digests"] != here["digests"]:
            return "no recording of this platform replays to its digests: the physics changed, not refreshing"
        _save([_record()])
    else:
        return "use --add-platform (a platform without a recording), --refresh-expert (after an intended expert change) or --write (a deliberate physics change)"
    return None


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
