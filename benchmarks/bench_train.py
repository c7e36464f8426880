"""Training and inference speed of the CMA diffusion policy, against REFERENCE.md's figures.

    python benchmarks/bench_train.py            # all figures (about 2 minutes on 2 cores)
    python benchmarks/bench_train.py --quick    # fewer repetitions
    python benchmarks/bench_train.py --json out.json

Figures (batch 32, horizon 16, obs steps 2, fused AdamW step, torch's default thread count):
- U-Net only (global cond 1024, as the reference measurement): s/step at [256,512,1024] and
  [64,128,256], with the ratio to the reference (1.0 s and 94 ms measured here on the reference class).
- Whole policy training step (encoders + CMA + U-Net + EMA update) on in-memory batches:
  ``cpu`` preset (conv encoder on 96x96 images, U-Net [64,128,256]) and ``paper`` preset (cached
  frozen R3M features + U-Net [256,512,1024]). Data loading is not included (see bench_data.py).
- Inference: action-chunk latency at batch 1 with the default DDIM steps (target <= 60 ms at cpu),
  one noise draw per plan and 8 (``rollout --plan-samples 8``, the medoid plan).
- R3M ResNet-18 feature extraction, frames/s at 96x96 (the one-off cost the feature cache saves).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

from cmaskill.models.unet import ConditionalUnet1D
from cmaskill.policy import DiffusionPolicy, PolicyConfig
from cmaskill.train import PRESETS
from cmaskill_sim import names

CONSENSUS_DRAWS = 8  # rollout --plan-samples 8: the medoid of 8 chunks per plan
REFERENCE_S_PER_STEP = {(256, 512, 1024): 1.0, (64, 128, 256): 0.094}
IMAGE = 96
BATCH = 32


def timed(fn: Callable[[], None], reps: int, warmup: int = 2) -> float:
    """Median seconds per call after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def unet_step(down_dims: tuple[int, ...], reps: int) -> float:
    torch.manual_seed(0)
    unet = ConditionalUnet1D(10, 1024, 128, down_dims, 5, 8, True)
    opt = torch.optim.AdamW(unet.parameters(), lr=1e-4)
    x, cond = torch.randn(BATCH, 16, 10), torch.randn(BATCH, 1024)
    t = torch.randint(0, 100, (BATCH,))

    def step() -> None:
        loss = torch.nn.functional.mse_loss(unet(x, t, cond), x)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return timed(step, reps)


def make_policy(preset: str) -> DiffusionPolicy:
    torch.manual_seed(0)
    values = dict(PRESETS[preset]["policy"])
    cfg = PolicyConfig(**values)
    shapes = {
        names.FRONT_RGB: [IMAGE, IMAGE, 3],
        names.WRIST_RGB: [IMAGE, IMAGE, 3],
        names.PROPRIO: [16],
        names.TACTILE: [38],
    }
    return DiffusionPolicy(cfg, shapes)


def batch_for(policy: DiffusionPolicy, batch: int, features: bool) -> dict:
    obs = {}
    for m in policy.config.modalities:
        if m in names.CAMERAS:
            obs[m] = (
                torch.randn(batch, 2, 512)
                if features
                else torch.randint(0, 256, (batch, 2, IMAGE, IMAGE, 3), dtype=torch.uint8)
            )
        else:
            obs[m] = torch.randn(batch, 2, policy.shape_meta[m][0])
    return {"obs": obs, "action": torch.randn(batch, 16, 10)}


def policy_step(preset: str, reps: int) -> float:
    policy = make_policy(preset)
    features = policy.config.image_encoder == "r3m"
    batch = batch_for(policy, BATCH, features)
    opt = torch.optim.AdamW(  # fused, as cmaskill.train uses
        [p for p in policy.net.parameters() if p.requires_grad], lr=1e-4, fused=True
    )
    count = [0]

    def step() -> None:
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        count[0] += 1
        policy.update_ema(count[0])

    return timed(step, reps)


def inference_latency(preset: str, reps: int, plan_samples: int = 1) -> float:
    policy = make_policy(preset).eval().set_sampler(plan_samples=plan_samples)
    window = batch_for(policy, 1, features=False)["obs"]  # raw pixels: the frozen trunk runs too
    return timed(lambda: policy.predict_action_chunk(window), reps)


def r3m_frames_per_s(reps: int) -> float:
    from cmaskill.models.encoders import R3MFeatureExtractor

    ext = R3MFeatureExtractor()
    images = torch.randint(0, 256, (64, IMAGE, IMAGE, 3), dtype=torch.uint8)
    return 64 / timed(lambda: ext(images), reps, warmup=1)


def feature_cache_speedup(frames: int = 200) -> dict[str, float]:
    """Seconds to build the R3M cache for 2 cameras x ``frames`` frames, then to reuse it."""
    import tempfile
    from pathlib import Path

    import h5py
    import numpy as np

    from cmaskill.data import schema
    from cmaskill.models.encoders import R3MFeatureExtractor, state_dict_hash
    from cmaskill.models.r3m_cache import build_feature_cache

    ext = R3MFeatureExtractor()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.h5"
        rng = np.random.default_rng(0)
        with h5py.File(path, "w") as f:
            g = f.create_group(f"{schema.DATA}/{schema.demo_name(0)}")
            g.create_dataset(schema.ACTIONS, data=np.zeros((frames, 10), np.float32))
            for cam in names.CAMERAS:
                g.create_dataset(
                    f"{schema.OBS}/{cam}",
                    data=rng.integers(0, 256, (frames, IMAGE, IMAGE, 3), dtype=np.uint8),
                )
        digest = state_dict_hash(ext.convnet.state_dict())
        t0 = time.perf_counter()
        _, reused_first = build_feature_cache(path, names.CAMERAS, ext, digest)
        t1 = time.perf_counter()
        _, reused_second = build_feature_cache(path, names.CAMERAS, ext, digest)
        t2 = time.perf_counter()
    assert not reused_first and reused_second
    return {"frames": 2 * frames, "build_s": t1 - t0, "reuse_s": t2 - t1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = 3 if args.quick else 10
    results: dict[str, object] = {"threads": torch.get_num_threads(), "batch": BATCH}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {BATCH}, horizon 16")
    for dims, ref in REFERENCE_S_PER_STEP.items():
        s = unet_step(dims, max(2, reps // (3 if dims[0] == 256 else 1)))
        results[f"unet_{'_'.join(map(str, dims))}_s_per_step"] = s
        results[f"unet_{'_'.join(map(str, dims))}_ratio_to_reference"] = s / ref
        print(
            f"U-Net {list(dims)}: {s * 1000:8.1f} ms/step  ({s / ref:.2f}x the reference {ref * 1000:.0f} ms)"
        )
    for preset in ("cpu", "paper"):
        s = policy_step(preset, max(2, reps // (3 if preset == "paper" else 1)))
        results[f"train_{preset}_steps_per_s"] = 1 / s
        print(f"policy train step [{preset}]: {s * 1000:8.1f} ms/step = {1 / s:.2f} steps/s")
    for preset, draws in (("cpu", 1), ("cpu", CONSENSUS_DRAWS), ("paper", 1)):
        s = inference_latency(preset, reps, draws)
        results[f"inference_{preset}_ms" + (f"_{draws}_draws" if draws > 1 else "")] = s * 1000
        target = " (target <= 60 ms)" if (preset, draws) == ("cpu", 1) else ""
        print(
            f"inference [{preset}], batch 1, {PolicyConfig().num_inference_steps} DDIM steps, "
            f"{draws} draw{'s' if draws > 1 else ''} per plan: {s * 1000:6.1f} ms{target}"
        )
    fps = r3m_frames_per_s(max(2, reps // 3))
    results["r3m_frames_per_s_96px"] = fps
    print(
        f"R3M ResNet-18 features at {IMAGE}x{IMAGE}: {fps:.0f} frames/s = {4 * BATCH / fps:.2f} s per training "
        f"step if run per step (2 cameras x 2 obs steps x batch {BATCH}); cached: a table look-up"
    )
    cache = feature_cache_speedup(50 if args.quick else 200)
    results["feature_cache"] = cache
    print(
        f"R3M feature cache, {cache['frames']} frames: first run {cache['build_s']:.2f} s, "
        f"second run {cache['reuse_s'] * 1000:.1f} ms (x{cache['build_s'] / cache['reuse_s']:.0f})"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
