"""Training and inference speed of the CMA diffusion policy, as ratios to a reference measured in the same run.

    python benchmarks/bench_train.py            # every figure (about 4 minutes on 2 cores)
    python benchmarks/bench_train.py --quick    # the cpu-preset figures, 4 rounds (about 1 minute)
    python benchmarks/bench_train.py --threads 1 --json out.json
    python benchmarks/bench_train.py --deviation-policy RUN/policy --deviation-data DEMOS.h5

The reference is a plain Diffusion-Policy-sized ConditionalUnet1D (benchmarks/reference_unet.py: the
reference class's structure and exact parameter count, nn.Conv1d -> GroupNorm -> Mish blocks, default
AdamW), one training step at batch 32, horizon 16, global condition 1024. Every figure is timed in
rounds that interleave it with that reference step, so both see the same machine load, and is printed
as min and median milliseconds and as the ratio of its min / median to the reference's min / median.

Figures (batch 32, horizon 16, obs steps 2, torch's default thread count unless --threads; on a
shared machine ``--threads 1`` is the steadier: two OpenMP threads competing with other jobs slowed
every figure several-fold, unevenly):
- U-Net only: cmaskill's ConditionalUnet1D step (fused AdamW, as cmaskill.train) at the reference size.
- Policy training step (encoders + CMA + U-Net + fused AdamW + EMA update) on in-memory batches at
  the ``cpu`` preset (conv encoder on 96x96 images, U-Net [64,128,256]); data loading not included
  (see bench_data.py). Beside it, its FLOPs and the floor they set at this run's measured fp32 GEMM
  rate, and the opt-in numerics (off by default): ``train_bf16`` (timed, with its loss and gradient
  deviation on one batch) and a plan with fewer DDIM steps (``num_inference_steps``).
- Inference: one plan at batch 1 with the default 10 DDIM steps, one noise draw and the ``cpu``
  preset's 8 (the medoid plan), raw pixels in.
- Without --quick, the same at the ``paper`` size (cached R3M features, U-Net [256,512,1024]) against
  the reference at that size, and the R3M feature extraction and its cache.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch
from reference_unet import reference_train_step

from cmaskill.models.unet import ConditionalUnet1D
from cmaskill.policy import DiffusionPolicy, PolicyConfig
from cmaskill.train_config import PRESETS
from cmaskill_sim import names

CONSENSUS_DRAWS = 8  # the cpu preset's plan_samples: the medoid of 8 chunks per plan
IMAGE = 96
BATCH = 32
SIZES = {"cpu": (64, 128, 256), "paper": (256, 512, 1024)}


def rounds(figures: dict[str, Callable[[], object]], reps: int, warmup: int = 2) -> dict[str, list[float]]:
    """Seconds per call of each figure, ``reps`` rounds that each call every figure once (in order)."""
    for fn in figures.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in figures}
    for _ in range(reps):
        for name, fn in figures.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def report(times: dict[str, list[float]], reference: str, results: dict[str, object]) -> None:
    """Print each figure as min / median ms and its ratios to ``reference``; add them to ``results``."""
    ref_min, ref_med = min(times[reference]), statistics.median(times[reference])
    for name, ts in times.items():
        lo, med = min(ts), statistics.median(ts)
        results[name] = {
            "min_ms": lo * 1000,
            "median_ms": med * 1000,
            "ratio_min": lo / ref_min,
            "ratio_median": med / ref_med,
            "reps": len(ts),
        }
        print(
            f"  {name:58s} {lo * 1000:8.1f} / {med * 1000:8.1f} ms   "
            f"{lo / ref_min:5.2f}x / {med / ref_med:5.2f}x the reference",
            flush=True,
        )


def unet_step(down_dims: tuple[int, ...]) -> Callable[[], None]:
    """cmaskill's U-Net training step on the reference's inputs (fused AdamW, as cmaskill.train)."""
    torch.manual_seed(0)
    unet = ConditionalUnet1D(10, 1024, 128, down_dims, 5, 8, True)
    opt = torch.optim.AdamW(unet.parameters(), lr=1e-4, fused=True)
    x, cond, noise = torch.randn(BATCH, 16, 10), torch.randn(BATCH, 1024), torch.randn(BATCH, 16, 10)
    t = torch.randint(0, 100, (BATCH,))

    def step() -> None:
        loss = torch.nn.functional.mse_loss(unet(x, t, cond), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def make_policy(preset: str, **overrides: object) -> DiffusionPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(**{**dict(PRESETS[preset]["policy"]), **overrides})
    shapes = {
        names.FRONT_RGB: [IMAGE, IMAGE, 3],
        names.WRIST_RGB: [IMAGE, IMAGE, 3],
        names.PROPRIO: [16],
        names.TACTILE: [38],
    }
    return DiffusionPolicy(cfg, shapes)


def batch_for(policy: DiffusionPolicy, batch: int, features: bool) -> dict:
    g = torch.Generator().manual_seed(0)
    obs = {}
    for m in policy.config.modalities:
        if m in names.CAMERAS:
            obs[m] = (
                torch.randn(batch, 2, 512, generator=g)
                if features
                else torch.randint(0, 256, (batch, 2, IMAGE, IMAGE, 3), dtype=torch.uint8, generator=g)
            )
        else:
            obs[m] = torch.randn(batch, 2, policy.shape_meta[m][0], generator=g)
    return {"obs": obs, "action": torch.rand(batch, 16, 10, generator=g) * 2 - 1}


def policy_step(preset: str, **overrides: object) -> Callable[[], None]:
    """One training step as cmaskill.train runs it: loss, backward, fused AdamW, EMA update."""
    policy = make_policy(preset, **overrides)
    policy.net.train()
    batch = batch_for(policy, BATCH, policy.config.image_encoder == "r3m")
    opt = torch.optim.AdamW(  # fused, as cmaskill.train uses
        [p for p in policy.net.parameters() if p.requires_grad], lr=1e-4, fused=True
    )
    count = [0]

    def step() -> None:
        loss, _ = policy.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        policy.update_ema(count[0])
        count[0] += 1

    return step


def plan(preset: str, draws: int, **overrides: object) -> Callable[[], object]:
    """One plan at batch 1 (raw pixels in: a frozen R3M trunk runs too)."""
    policy = make_policy(preset, plan_samples=draws, **overrides).eval()
    window = batch_for(policy, 1, features=False)["obs"]
    return lambda: policy.predict_action_chunk(window)


def r3m_frames_per_s(reps: int) -> float:
    from cmaskill.models.encoders import R3MFeatureExtractor

    ext = R3MFeatureExtractor()
    images = torch.randint(0, 256, (64, IMAGE, IMAGE, 3), dtype=torch.uint8)
    return 64 / min(rounds({"r3m": lambda: ext(images)}, reps, warmup=1)["r3m"])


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


def preset_figures(preset: str, opt_in: bool) -> dict[str, Callable[[], object]]:
    """The figures of one preset, the reference step first; ``opt_in``: also the opt-in numerics."""
    dims = SIZES[preset]
    steps = PolicyConfig().num_inference_steps
    draws = PRESETS[preset]["policy"].get("plan_samples", 1)
    figures: dict[str, Callable[[], object]] = {
        f"reference U-Net step {list(dims)}": reference_train_step(dims, BATCH)[1],
        f"cmaskill U-Net step {list(dims)}": unet_step(dims),
        f"policy train step [{preset}]": policy_step(preset),
        f"plan [{preset}], batch 1, {steps} DDIM steps, 1 draw": plan(preset, 1),
    }
    if draws > 1:
        figures[f"plan [{preset}], batch 1, {steps} DDIM steps, {draws} draws"] = plan(preset, draws)
    if opt_in:
        figures[f"opt-in: policy train step [{preset}], train_bf16"] = policy_step(preset, train_bf16=True)
        for fewer in (5,):
            figures[f"opt-in: plan [{preset}], {fewer} DDIM steps, {draws} draws"] = plan(
                preset, draws, num_inference_steps=fewer
            )
    return figures


def policy_step_flops(preset: str) -> float:
    """FLOPs of one policy training step's forward + backward (torch's flop counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    policy = make_policy(preset)
    policy.net.train()
    batch = batch_for(policy, BATCH, policy.config.image_encoder == "r3m")
    with FlopCounterMode(display=False) as counter:
        loss, _ = policy.compute_loss(batch)
        loss.backward()
    return float(counter.get_total_flops())


def matmul_flops_per_s(reps: int = 5) -> float:
    """This run's fp32 GEMM rate (1024^3, best of ``reps``): what arithmetic can reach here."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    return 2 * 1024**3 / min(rounds({"mm": lambda: a @ b}, reps)["mm"])


def bf16_deviation(preset: str) -> dict[str, float]:
    """train_bf16 against fp32 on one batch and noise: relative loss change, gradient cosine."""
    out = []
    for bf16 in (False, True):
        policy = make_policy(preset, train_bf16=bf16)
        policy.net.train()
        batch = batch_for(policy, BATCH, policy.config.image_encoder == "r3m")
        torch.manual_seed(1)  # the same random crops
        loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(2))
        loss.backward()
        grad = torch.cat([p.grad.flatten() for p in policy.net.parameters() if p.grad is not None]).double()
        out.append((float(loss.detach()), grad))
    (loss32, g32), (loss16, g16) = out
    cosine = float(torch.nn.functional.cosine_similarity(g32, g16, dim=0))
    return {"loss_relative_change": loss16 / loss32 - 1, "gradient_cosine": cosine}


def ddim_step_deviation(policy_dir: str, data: str, windows: int = 48) -> None:
    """A trained policy's sampled chunks with fewer DDIM steps against its default, on validation
    windows of ``data`` at fixed noise: executed-action MSE to the demos and mean |difference|."""
    import numpy as np

    from cmaskill.data.dataset import WindowDataset

    policy = DiffusionPolicy.load(policy_dir)
    cfg = policy.config
    ds = WindowDataset(data, list(cfg.modalities), obs_steps=cfg.obs_steps, horizon=cfg.horizon, mask="valid")
    items = [ds[int(i)] for i in np.linspace(0, len(ds) - 1, min(windows, len(ds)))]
    batch = torch.utils.data.default_collate(items)
    norm = policy.normalizer
    demos = norm.normalize("action", torch.as_tensor(batch["action"]).float())
    lo, hi = cfg.obs_steps - 1, cfg.obs_steps - 1 + cfg.n_action_steps
    print(f"DDIM steps against {cfg.num_inference_steps} on {len(items)} validation windows ({policy_dir}):")
    for draws in sorted({1, cfg.plan_samples}):
        base = None
        for n in sorted({cfg.num_inference_steps, 8, 5, 3}, reverse=True):
            policy.set_sampler(plan_samples=draws, num_inference_steps=n)
            gen = torch.Generator().manual_seed(0)
            chunk = norm.normalize("action", policy.predict_action_chunk(batch["obs"], generator=gen))
            base = chunk if base is None else base
            mse = float((chunk - demos)[:, lo:hi].square().mean())
            diff = float((chunk - base)[:, lo:hi].abs().mean())
            print(
                f"  {draws} draw{'s' if draws > 1 else ''}, {n:2d} steps: executed-action MSE to the demos "
                f"{mse:.4f}, mean |difference| {diff:.4f} (normalised actions)"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="cpu-preset figures only, fewer repetitions")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--reps", type=int, default=None, help="rounds per preset (default 10, --quick 4)")
    parser.add_argument("--deviation-policy", help="a trained policy dir: DDIM-step deviations only")
    parser.add_argument("--deviation-data", help="its demo file (validation windows)")
    args = parser.parse_args()
    if args.deviation_policy:
        if not args.deviation_data:
            parser.error("--deviation-policy needs --deviation-data")
        ddim_step_deviation(args.deviation_policy, args.deviation_data)
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    reps = args.reps or (4 if args.quick else 10)
    results: dict[str, object] = {"threads": torch.get_num_threads(), "batch": BATCH, "reps": reps}
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {BATCH}, horizon 16; "
        f"{reps} rounds, each figure min / median ms and min / median ratio to the reference step"
    )
    for preset in ("cpu",) if args.quick else ("cpu", "paper"):
        print(f"[{preset}]", flush=True)
        figures = preset_figures(preset, opt_in=preset == "cpu")
        reference = next(iter(figures))
        times = rounds(figures, reps if preset == "cpu" else max(2, reps // 3))
        report(times, reference, results)
        if preset == "cpu":
            flops, rate = policy_step_flops(preset), matmul_flops_per_s()
            floor = flops / rate
            ref = min(times[reference])
            results["policy_step_floor"] = {"gflop": flops / 1e9, "gemm_gflop_per_s": rate / 1e9}
            print(
                f"  policy train step [{preset}] arithmetic: {flops / 1e9:.2f} GFLOP; at this run's fp32 GEMM "
                f"rate ({rate / 1e9:.0f} GFLOP/s) >= {floor * 1000:.1f} ms = {floor / ref:.2f}x the reference"
            )
            dev = bf16_deviation(preset)
            results["train_bf16_deviation"] = dev
            print(
                f"  opt-in train_bf16 against fp32, one batch: loss {dev['loss_relative_change']:+.2%}, "
                f"gradient cosine {dev['gradient_cosine']:.4f}"
            )
    if not args.quick:
        fps = r3m_frames_per_s(3)
        results["r3m_frames_per_s_96px"] = fps
        print(
            f"R3M ResNet-18 features at {IMAGE}x{IMAGE}: {fps:.0f} frames/s = {4 * BATCH / fps:.2f} s per "
            f"training step if run per step (2 cameras x 2 obs steps x batch {BATCH}); cached: a table look-up"
        )
        cache = feature_cache_speedup(200)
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
