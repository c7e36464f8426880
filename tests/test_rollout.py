"""The evaluation runner: JSON schema, seeds independent of the worker count, Wilson interval, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cli.main import run
from cmaskill import rollout
from cmaskill.episodes import InsertionApproach, PolicySpec, register_policy_kind, unregister_policy_kind
from cmaskill.errors import UserError
from cmaskill.rollout import evaluate, wilson_interval
from cmaskill_sim import names

# ---- fakes: tiny env and policy whose outcome depends on the episode seed -----------------------------


class FakeEnv:
    """Stands in for OneLegEnv: episode length and success are functions of the seed and the actions."""

    def __init__(
        self,
        randomness: str = "low",
        cameras: tuple[str, ...] = names.CAMERAS,
        crash_seed: int | None = None,
        **_: object,
    ):
        self.cameras = tuple(cameras)
        self.crash_seed = crash_seed
        self.closed = False

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {names.PROPRIO: np.full(names.PROPRIO_DIM, self.t, np.float32)}
        for cam in self.cameras:
            obs[cam] = np.full((32, 32, 3), (40 * self.t) % 255, np.uint8)
        return obs

    def reset(self, seed: int | None = None):
        self.seed = int(seed or 0)
        self.t = 0
        self.length = 4 + self.seed % 5
        self.acc = 0.0
        return self._obs(), {"success": False, "stage": names.STAGES[0]}

    def step(self, action: np.ndarray):
        if self.seed == self.crash_seed and self.t == 2:
            raise RuntimeError("simulated physics crash")
        self.t += 1
        self.acc += float(action[0])
        done = self.t >= self.length
        # success depends on the policy's seeded actions, so a wrong policy seed changes results
        success = done and (self.acc > 0.5 * self.t)
        stage = names.STAGES[min(self.t, len(names.STAGES) - 2)] if not success else names.STAGES[-1]
        info = {"success": success, "stage": stage, "screw_turns": 0.1 * self.t}
        return self._obs(), float(success), success, done and not success, info

    def close(self) -> None:
        self.closed = True


class FakePolicy:
    def __init__(self) -> None:
        self.primitive: str | None = None
        self.last_attention = None

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.t = 0

    def select_action(self, obs):
        self.primitive = names.PRIMITIVES[min(self.t, len(names.PRIMITIVES) - 1)]
        self.last_attention = {m: 0.25 for m in names.MODALITIES}
        self.t += 1
        return self.rng.uniform(0.0, 1.0, size=names.ACTION_DIM).astype(np.float32)


def make_fake_policy(spec: PolicySpec) -> FakePolicy:
    return FakePolicy()


FAKE_ENV = "test_rollout:FakeEnv"


@pytest.fixture(autouse=True)
def _fake_kind():
    register_policy_kind("fake", "test_rollout:make_fake_policy")
    yield
    unregister_policy_kind("fake")


def _strip_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "policy_ms_per_step")} for r in records]


# ---- tests ------------------------------------------------------------------------------------------


def test_result_schema_and_counts() -> None:
    res = evaluate(PolicySpec(kind="fake"), episodes=6, seed=10, progress=False, env_factory=FAKE_ENV)
    for key in (
        "episodes",
        "successes",
        "success_rate",
        "success_ci95",
        "mean_steps",
        "stage_reached",
        "seeds",
        "per_episode",
        "settings",
        "episodes_per_min",
    ):
        assert key in res, key
    assert res["episodes"] == 6
    assert res["seeds"] == list(range(10, 16))
    assert set(res["stage_reached"]) == set(names.STAGES)
    assert sum(res["stage_reached"].values()) == 6
    assert res["successes"] == sum(r["success"] for r in res["per_episode"])
    assert res["success_rate"] == pytest.approx(res["successes"] / 6)
    lo, hi = res["success_ci95"]
    assert 0.0 <= lo <= res["success_rate"] <= hi <= 1.0
    steps = [r["steps"] for r in res["per_episode"]]
    assert steps == [4 + s % 5 for s in range(10, 16)]
    assert res["mean_steps"] == pytest.approx(np.mean(steps))
    rec = res["per_episode"][0]
    for key in ("seed", "success", "steps", "stage", "primitives_visited", "wall_s"):
        assert key in rec
    # 4 steps -> the first four primitives, collapsed and in order
    assert rec["primitives_visited"] == list(names.PRIMITIVES[:4])
    json.dumps(res)  # JSON-able throughout


def test_seeds_and_results_do_not_depend_on_workers() -> None:
    kwargs = dict(episodes=5, seed=3, progress=False, env_factory=FAKE_ENV)
    one = evaluate(PolicySpec(kind="fake"), workers=1, **kwargs)
    two = evaluate(PolicySpec(kind="fake"), workers=2, **kwargs)
    assert one["seeds"] == two["seeds"] == [3, 4, 5, 6, 7]
    assert _strip_timing(one["per_episode"]) == _strip_timing(two["per_episode"])
    assert two["settings"]["workers"] == 2


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"),
    [
        # reference values of the Wilson score interval at z = 1.96
        (0, 10, 0.0, 0.27753),
        (5, 10, 0.23659, 0.76341),
        (10, 10, 0.72247, 1.0),
        (98, 100, 0.92996, 0.99450),
    ],
)
def test_wilson_interval(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-4)
    assert got[1] == pytest.approx(hi, abs=1e-4)


def test_crashed_episode_is_a_recorded_failure() -> None:
    res = evaluate(
        PolicySpec(kind="fake"),
        episodes=4,
        seed=0,
        env_overrides={"crash_seed": 1},
        progress=False,
        env_factory=FAKE_ENV,
    )
    crashed = res["per_episode"][1]
    assert crashed["success"] is False and crashed["steps"] == 2
    assert "simulated physics crash" in crashed["error"]
    assert res["errors"] == 1
    # the env is rebuilt: the later episodes run normally
    assert [r["error"] for r in res["per_episode"][2:]] == [None, None]
    assert res["per_episode"][2]["steps"] == 4 + 2 % 5


def test_wilson_interval_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    lo, hi = wilson_interval(1, 2)
    assert math.isclose(lo + hi, 1.0, abs_tol=1e-12)  # symmetric at p = 1/2


def test_bad_arguments_raise_user_error() -> None:
    with pytest.raises(UserError, match="randomness"):
        evaluate(PolicySpec(kind="fake"), episodes=1, seed=0, randomness="high", env_factory=FAKE_ENV)
    with pytest.raises(UserError, match="episodes"):
        evaluate(PolicySpec(kind="fake"), episodes=0, seed=0, env_factory=FAKE_ENV)
    with pytest.raises(UserError, match="nope"):
        evaluate(PolicySpec(kind="nope"), episodes=1, seed=0, env_factory=FAKE_ENV)
    with pytest.raises(UserError, match="no-cameras"):
        evaluate(
            PolicySpec(kind="fake"),
            episodes=1,
            seed=0,
            env_overrides={"cameras": ()},
            video_dir="unused",
            env_factory=FAKE_ENV,
        )


def test_video_written_with_attention_bars(tmp_path) -> None:
    import imageio.v2 as imageio

    res = evaluate(
        PolicySpec(kind="fake"), episodes=1, seed=0, video_dir=tmp_path, progress=False, env_factory=FAKE_ENV
    )
    files = sorted(tmp_path.glob("*.mp4"))
    assert [f.name for f in files] == ["episode_000_seed0.mp4"]
    frames = imageio.mimread(files[0])
    assert len(frames) == res["per_episode"][0]["steps"] + 1  # reset frame + one per step
    assert frames[0].shape[1] == 2 * 32 * 3  # front | wrist, upscaled x3


def test_compose_frame_bars_change_pixels() -> None:
    from cmaskill.video import compose_frame

    img = np.zeros((16, 16, 3), np.uint8)
    low = compose_frame([img, img], "x", {names.PROPRIO: 0.0}, scale=2)
    high = compose_frame([img, img], "x", {names.PROPRIO: 1.0}, scale=2)
    assert low.shape == high.shape
    assert low.shape[0] % 2 == 0 and low.shape[1] % 2 == 0
    assert int(high.sum()) > int(low.sum())  # a longer bar covers more pixels


def test_cli_rejects_bad_input(capsys) -> None:
    assert run(["rollout", "--policy", "no/such/run", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "no/such/run" in err and len(err.strip().splitlines()) == 1
    assert run(["rollout", "--randomness", "high", "--episodes", "1"]) == 2
    assert "randomness" in capsys.readouterr().err
    assert run(["rollout", "--no-cameras", "--video", "v", "--episodes", "1"]) == 2
    capsys.readouterr()
    for bad, what in (('{"regress_window": ', "not valid JSON"), ("[3]", "JSON object")):
        assert run(["rollout", "--policy", "expert", "--switch-rule", bad, "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert what in err and len(err.strip().splitlines()) == 1
    assert run(["rollout", "--policy", "expert", "--switch-rule", '{"regress_window": 9}']) == 2
    assert "--hierarchical" in capsys.readouterr().err


def test_stud_near_sleeve_measures_offset_height_and_tilt() -> None:
    from cmaskill_sim.screw import ASSEMBLED_Z, ENGAGE_OFFSET, HOLES, SLEEVE_HEIGHT, stud_near_sleeve

    assert rollout.CATCH_RADIUS_MM == pytest.approx(1000 * ENGAGE_OFFSET)
    hx, hy = HOLES[2]
    upright = np.eye(3)
    # upright over sleeve 2, stud tip 2 mm off its axis and 5 mm above the rim
    pos = np.array([hx + 0.002, hy, ASSEMBLED_Z + SLEEVE_HEIGHT + 0.005])
    offset, above, tilt = stud_near_sleeve(pos, upright)
    assert offset == pytest.approx(0.002) and above == pytest.approx(0.005) and tilt == pytest.approx(0.0)
    c, s = math.cos(math.radians(10)), math.sin(math.radians(10))
    tilted = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    assert stud_near_sleeve(pos, tilted)[2] == pytest.approx(math.radians(10))
    lying = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert stud_near_sleeve(pos, lying) is None


def test_insertion_approach_is_the_step_before_the_rim() -> None:
    approach = InsertionApproach()
    trace = [
        None,  # legs lying
        {"offset_mm": 40.0, "above_rim_mm": 1.0, "tilt_deg": 1.0},  # low, but far from any sleeve
        {"offset_mm": 6.0, "above_rim_mm": 9.0, "tilt_deg": 2.0},
        {"offset_mm": 0.1, "above_rim_mm": -1.0, "tilt_deg": 0.0},  # caught: snapped onto the axis
        {"offset_mm": 9.0, "above_rim_mm": -9.0, "tilt_deg": 0.0},  # later steps change nothing
    ]
    for step, stud in enumerate(trace, start=1):
        approach.update(stud, step)
    assert approach.result == {
        "step": 4,
        "offset_mm": 6.0,
        "above_rim_mm": 9.0,
        "tilt_deg": 2.0,
        "approaches": 1,
    }
    never = InsertionApproach()
    for step, stud in enumerate(trace[:3], start=1):
        never.update(stud, step)
    assert never.result is None


def test_insertion_approaches_count_the_retries() -> None:
    approach = InsertionApproach()
    heights = [20.0, 2.0, 1.0, 4.0, 2.0, 8.0, 12.0, 2.5, -3.0, -6.0]  # down, a wobble, lifted, down again
    for step, h in enumerate(heights, start=1):
        approach.update({"offset_mm": 5.0, "above_rim_mm": h, "tilt_deg": 0.0}, step)
    assert approach.result["approaches"] == 2 and approach.result["step"] == 2
    records = [
        {"success": True, "insertion": approach.result},
        {"success": False, "insertion": {"offset_mm": 5.0, "approaches": 3}},
        {"success": True, "insertion": {"offset_mm": 1.0, "approaches": 1}},
        {"success": False, "insertion": None},
    ]
    summary = rollout.summarize_insertion(records)
    assert summary["retried"] == 2 and summary["retried_success"] == 1


def test_insertion_summary_bins_the_failures() -> None:
    def rec(success: bool, offset: float | None) -> dict:
        return {"success": success, "insertion": None if offset is None else {"offset_mm": offset}}

    records = [
        rec(True, 1.0),
        rec(True, 2.0),
        rec(False, None),
        rec(False, 2.5),
        rec(False, 5.0),
        rec(False, 12),
    ]
    summary = rollout.summarize_insertion(records)
    assert summary["median_offset_mm_success"] == 1.5
    assert summary["median_offset_mm_failure"] == 5.0  # the never-near failure has no offset
    assert summary["failures_by_offset"] == {"never_near": 1, "under_3mm": 1, "3_to_10mm": 1, "over_10mm": 1}
