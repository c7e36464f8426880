"""Pipeline throughput: expert collect demos/min and closed-loop rollout episodes/min.

    python benchmarks/bench_rollout.py                       # 4 demos, 4 episodes per policy, 2 workers
    python benchmarks/bench_rollout.py --policy runs/flat    # also time a trained checkpoint
    python benchmarks/bench_rollout.py --episodes 8 --workers 2 --json

Collect runs the scripted expert with both 96 px cameras and touch, as `cmaskill collect`. Rollouts use
the evaluation runner (one fresh env per episode, as `cmaskill rollout`): the expert, and a checkpoint
of the `cpu` preset's size. Without ``--policy`` that checkpoint is trained for one step on the
collected demos, so it fails every episode and each runs the full ``--max-steps``: its episodes/min is
the worst case of evaluating a `cpu` policy (a successful episode ends after ≈210 steps).
Wall-clock figures: on a loaded machine they are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from cmaskill.data.collect import CollectConfig, collect
from cmaskill.rollout import UNSEEN_SEED_BASE, PolicySpec, evaluate


def _rollout(spec: PolicySpec, episodes: int, workers: int, max_steps: int | None) -> dict[str, float]:
    overrides = {} if max_steps is None else {"max_steps": max_steps}
    res = evaluate(
        spec,
        episodes=episodes,
        seed=UNSEEN_SEED_BASE,
        workers=workers,
        env_overrides=overrides,
        progress=False,
    )
    steps = sum(int(e["steps"]) for e in res["per_episode"])  # the runner's wall_s includes pool start-up
    return {
        "episodes_per_min": round(res["episodes_per_min"], 2),
        "env_steps_per_s": round(steps / res["wall_s"], 1),
        "mean_steps": round(steps / episodes, 1),
        "policy_ms_per_step": round(float(res["policy_ms_per_step"]), 2),
        "successes": int(res["successes"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, default=4, help="expert demos to collect")
    ap.add_argument("--episodes", type=int, default=4, help="rollout episodes per policy")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=None, help="episode cap for the untrained checkpoint")
    ap.add_argument("--policy", default=None, help="a trained `cmaskill train --out` dir to time as well")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    result: dict[str, object] = {"workers": args.workers}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "demos.h5"
        s = collect(CollectConfig(n=args.demos, out=str(data), workers=args.workers), progress=False)
        result["collect_demos_per_min"] = round(60.0 * s["demos_per_s"], 2)
        result["collect_cpu_s_per_demo"] = s["episode_cpu_s_per_demo"]

        result["rollout_expert"] = _rollout(PolicySpec(kind="expert"), args.episodes, args.workers, None)
        if args.policy is None:
            from cmaskill.train import TrainConfig, train

            run = Path(tmp) / "run"
            train(TrainConfig(data=str(data), out=str(run), steps=1, eval_every=0, threads=1), progress=False)
            policy, label, cap = str(run), "rollout_cpu_untrained", args.max_steps
        else:
            policy, label, cap = args.policy, "rollout_checkpoint", None
        result[label] = _rollout(PolicySpec(kind="checkpoint", path=policy), args.episodes, args.workers, cap)

    if args.json:
        print(json.dumps(result, indent=2))
        return
    for key, value in result.items():
        if isinstance(value, dict):
            print(f"{key}:")
            for k, v in value.items():
                print(f"  {k:>22}: {v}")
        else:
            print(f"{key:>24}: {value}")


if __name__ == "__main__":
    main()
