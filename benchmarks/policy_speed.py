"""Policy speed at the `cpu` preset: training samples/s, chunk-inference and runner-call latency for V, V+F, V+F+T.

Each fast path is compared with the same model run plainly in the same process:
  chunk plain:   eager fp32, autograd on, encoders re-run at every DDIM step;
  eager_fp32/_bf16: `predict_action_chunk` (inference_mode, encoders once per chunk), fp32 / bf16 autocast;
  compiled_fp32/_bf16: the same after `prepare_inference(compile=True)` (inductor, frozen weights);
  train plain: eager fp32 fwd + bwd + AdamW at batch 64; train bf16: the forward under bf16 autocast;
  runner: `PolicyRunner.next_increment` at batch 1 as a robot calls it (observation checks, the wrist JPEG, the
  queue; eager fp32): the calls that plan a chunk and those that pop a queued increment.
Synthetic inputs, random weights: this measures speed only (bf16's effect on task success is not measured).

    .venv/bin/python benchmarks/policy_speed.py [--json] [--threads 2] [--iters 3] [--chunk-iters 30] [--no-compile]
        [--runner-calls 80]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from cdp_data.modalities import MODALITY_SETS
from cdp_train.configuration import PolicyConfig
from cdp_train.modeling import DiffusionPolicy, make_optimizer
from cdp_train.runner import PolicyRunner

STATS = {"action": {"min": [-1e-3] * 3, "max": [1e-3] * 3},
         "observation.wrench": {"mean": [0.0] * 6, "std": [2.0] * 6}}


def synthetic_batch(cfg: PolicyConfig, n: int) -> dict[str, torch.Tensor]:
    batch = {k: torch.rand(n, *shape) for k, shape in cfg.input_features().items()}
    batch["action"] = (batch["action"] - 0.5) * 2e-3
    return batch


def median_s(fn: Callable[[], object], iters: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def plain_chunk(policy: DiffusionPolicy, obs: dict[str, torch.Tensor], noise: torch.Tensor) -> torch.Tensor:
    """The naive sampler: grad tracking on, fp32, observations re-encoded for every denoising step."""
    x = noise
    for t in policy.sampler.timesteps:
        cond = policy.encode_observations(obs)
        x = policy.sampler.step(policy.unet(x, t, cond), int(t), x).prev_sample
    return policy.normalizer.unnormalize("action", x)


def bench_chunk(policy: DiffusionPolicy, iters: int, compile: bool) -> dict[str, dict[str, float]]:
    """ms per chunk for each path, its compile s, and its max action deviation from plain (normalised units)."""
    cfg = policy.config
    obs = {k: v for k, v in synthetic_batch(cfg, 1).items() if k != "action"}
    scale = float(policy.normalizer.action_scale.abs().max())

    def noise() -> torch.Tensor:
        return torch.randn(1, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(0))

    plain = plain_chunk(policy, obs, noise()).detach()
    out = {"plain": {"ms": 1e3 * median_s(lambda: plain_chunk(policy, obs, noise()), iters, 3), "compile_s": 0.0,
                     "max_action_diff": 0.0}}
    paths = [("eager_fp32", False, False), ("eager_bf16", True, False)]
    if compile:
        paths += [("compiled_fp32", False, True), ("compiled_bf16", True, True)]
    for name, bf16, compiled in paths:
        compile_s = policy.prepare_inference(obs, bf16=bf16, compile=compiled)

        def fast() -> torch.Tensor:
            return policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))

        out[name] = {"ms": 1e3 * median_s(fast, iters, 3), "compile_s": compile_s,
                     "max_action_diff": float((fast() - plain).abs().max()) / scale}
    policy.prepare_inference()
    return out


def bench_runner(policy: DiffusionPolicy, calls: int) -> dict[str, float]:
    """Median ms of the `next_increment` calls that plan a chunk and of those that pop a queued increment."""
    runner = PolicyRunner(policy)
    rng = np.random.default_rng(0)
    observation = {key: rng.integers(0, 256, field.shape, dtype=np.uint8) if field.is_image
                   else rng.normal(size=field.shape) for key, field in runner.observation_fields.items()}
    runner.reset(seed=0)
    for _ in range(runner.action_steps):
        runner.next_increment(observation)
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(calls):
        plans = runner.queued_increments == 0
        t0 = time.perf_counter()
        runner.next_increment(observation)
        times[plans].append(time.perf_counter() - t0)
    return {"plans_chunk": 1e3 * statistics.median(times[True]),
            "pops_queued": 1e3 * statistics.median(times[False]) if times[False] else float("nan"),
            "mean": 1e3 * statistics.mean(times[True] + times[False])}


def bench_train(policy: DiffusionPolicy, iters: int, batch_size: int) -> dict[str, float]:
    batch = synthetic_batch(policy.config, batch_size)
    opt = make_optimizer(policy, policy.config)
    policy.train()

    def step(bf16: bool) -> Callable[[], None]:
        def run() -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = policy.compute_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return run

    plain = median_s(step(False), iters, 1)
    bf16 = median_s(step(True), iters, 1)
    policy.eval()
    return {"plain_samples_per_s": batch_size / plain, "bf16_samples_per_s": batch_size / bf16,
            "plain_s_per_batch": plain}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--iters", type=int, default=3, help="timed training iterations after 1 warm-up (default 3)")
    ap.add_argument("--chunk-iters", type=int, default=30, help="timed chunk inferences (default 30)")
    ap.add_argument("--runner-calls", type=int, default=80,
                    help="timed runner calls after one chunk's warm-up (default 80: 10 chunks of 8)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--skip-train", action="store_true", help="chunk latency only")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile paths (~40 s per model)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    chunk, runner, train = {}, {}, {}
    for modality_set in MODALITY_SETS.values():
        torch.manual_seed(0)
        cfg = PolicyConfig.preset("cpu", modalities=frozenset(modality_set.modalities))
        policy = DiffusionPolicy(cfg, STATS).eval()
        chunk[cfg.modality_label] = bench_chunk(policy, args.chunk_iters, not args.no_compile)
        runner[cfg.modality_label] = bench_runner(policy, args.runner_calls)
        if not args.skip_train:
            train[cfg.modality_label] = bench_train(policy, args.iters, args.batch_size)

    def fastest(paths: dict[str, dict[str, float]]) -> str:
        return min((p for p in paths if p != "plain"), key=lambda p: paths[p]["ms"])

    result = {
        "preset": "cpu", "threads": args.threads, "torch": torch.__version__, "batch_size": args.batch_size,
        "machine": f"{platform.machine()} {platform.processor()}".strip(),
        "chunk_ms": {k: round(v[fastest(v)]["ms"], 2) for k, v in chunk.items()},
        "chunk_path": {k: fastest(v) for k, v in chunk.items()},
        "chunk_ms_plain": {k: round(v["plain"]["ms"], 2) for k, v in chunk.items()},
        "chunk_speedup": {k: round(v["plain"]["ms"] / v[fastest(v)]["ms"], 2) for k, v in chunk.items()},
        "chunk_by_path": {k: {p: {m: round(x, 4 if m == "max_action_diff" else 2) for m, x in d.items()}
                              for p, d in v.items()} for k, v in chunk.items()},
        "runner_call_ms": {k: {m: round(x, 2) for m, x in v.items()} for k, v in runner.items()},
        "runner_action_steps": PolicyConfig.preset("cpu").n_action_steps,
    }
    if train:
        result |= {
            "train_samples_per_s": {k: round(v["plain_samples_per_s"], 1) for k, v in train.items()},
            "train_samples_per_s_bf16": {k: round(v["bf16_samples_per_s"], 1) for k, v in train.items()},
            "train_speedup_bf16": {k: round(v["bf16_samples_per_s"] / v["plain_samples_per_s"], 2)
                                   for k, v in train.items()},
            # 10 epochs of ~30k windows, issue 5's sizing target (<= 30 min), at the plain fp32 rate.
            "train_min_10_epochs_30k": {k: round(10 * 30_000 / v["plain_samples_per_s"] / 60, 1)
                                        for k, v in train.items()},
        }
    if args.json:
        print(json.dumps(result))
        return
    print(f"policy_speed: cpu preset, {args.threads} threads, torch {torch.__version__}; chunk = batch 1, "
          f"{PolicyConfig().num_inference_steps} DDIM steps; x = speed-up over plain in this run")
    names = list(next(iter(chunk.values())))
    print(f"{'chunk ms':22s}" + "".join(f"{n:>21s}" for n in names))
    for label, paths in chunk.items():
        plain_ms = paths["plain"]["ms"]
        print(f"{label:22s}" + "".join(f"{d['ms']:11.2f} ({plain_ms / d['ms']:4.2f}x)  " for d in paths.values()))
    print(f"{'max |action - plain|':22s}" + "".join(
        f"{d['max_action_diff']:21.4f}" for d in next(reversed(chunk.values())).values()) + "  (normalised, [-1, 1])")
    steps = result["runner_action_steps"]
    print(f"{'runner call ms':22s}{'plans a chunk':>21s}{'pops a queued one':>21s}{f'mean, {steps} per chunk':>21s}")
    for label, r in runner.items():
        print(f"{label:22s}{r['plans_chunk']:21.2f}{r['pops_queued']:21.2f}{r['mean']:21.2f}")
    if train:
        print(f"{'train samples/s':22s}{'plain fp32':>21s}{'bf16 autocast':>21s}{'10 ep x 30k, min':>21s}")
        for label, t in train.items():
            ratio = t["bf16_samples_per_s"] / t["plain_samples_per_s"]
            print(f"{label:22s}{t['plain_samples_per_s']:21.1f}{t['bf16_samples_per_s']:14.1f} ({ratio:4.2f}x)"
                  f"{10 * 30_000 / t['plain_samples_per_s'] / 60:21.1f}")


if __name__ == "__main__":
    main()
