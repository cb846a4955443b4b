"""How fast recorded episodes become training shards, and how fast training windows come out of them.

Goals: turning MCAP episodes into shards (what ``cdp-segment`` does) runs at least at 50 % of the
episodes/s of a raw MCAP read + decode of the same files, and ``WindowDataset`` hands out windows
fast enough that its image decoding keeps up with what a raw read + decode of the recordings manages.

Run from the repository root::

    python benchmarks/shard_speed.py                                # 12 episodes, 3 repeats, a table
    python benchmarks/shard_speed.py --episodes 6 --repeats 2 --json  # one JSON object of the figures

First ``--episodes`` scripted episodes are recorded into a temp dir with
``cdp_data.collect.record_episode`` (untimed), spread round-robin over ``--connectors`` (episode i
goes to connector i mod n, seed ``--seed`` + i div n). Then, ``--repeats`` times, interleaved, after
one untimed warm-up of each:

* baseline, raw read + decode: every file through ``mcap.reader.make_reader`` with
  ``mcap_ros2.decoder.DecoderFactory`` (``iter_decoded_messages``: every message decoded) and every
  ``CompressedImage`` payload (wrist JPEG, tactile PNG) decoded with ``cv2.imdecode(IMREAD_COLOR)``;
  raw ``Image`` messages (the tactile depth maps) need no decoding beyond the ROS 2 one;
* for context only: the same without ``cv2.imdecode``, and ``cv2.imdecode`` alone on the payloads
  (held in memory), the part of the baseline that image decoding is;
* MCAP -> shards: what ``cdp-segment`` does, by the library calls rather than the CLI: a fresh
  ``ShardWriter`` (wrist + both tactile pads), then for each file ``read_episode``, the missing-image
  check, ``segment_episode`` at ``--rate`` Hz and ``ShardWriter.add``, then ``commit`` (Parquet shard,
  label sidecars, manifest; written to the temp dir, so it depends on the file system of ``--tmpdir``).

On the dataset written by the first repeat: ``WindowDataset(root)`` (its defaults: 2 observation
steps, horizon 16, successful episodes only) is built, timed, ``--repeats`` times; each repeat also
fetches ``--windows`` random indices (drawn with replacement, seeded) with ``ds[i]`` in this process,
and runs a ``torch.utils.data.DataLoader(batch_size=64, num_workers=2)`` over a random sampler for
``--batches`` + 1 batches: the first batch (worker start included) is timed apart as the start-up,
windows/s is over the other ``--batches``. A window decodes ``n_obs_steps`` frames of each image
feature plus the first frame of each tactile pad (the reference): 2 + 2 x 2 + 2 = 8 images, each
also converted to float32 CHW RGB. The dataset's ratio compares images decoded per second, windows/s
x images per window, with the raw read + decode baseline's decoded images per second (its images
over its whole time, which includes reading and ROS 2 decoding the other messages); for context also
with ``cv2.imdecode`` alone, a stricter bound (no reading, no conversion to float32).

Every figure is the median of the repeats. MB is 10**6 bytes of the MCAP files (compressed, on
disk) read in; ratios are speed over the baseline's speed (below 1 is slower). Uses the CPU only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
from _table import format_table
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cdp_data import collect
from cdp_data.collect import Job, record_episode
from cdp_data.dataset import WindowDataset
from cdp_data.mcap_reader import read_episode
from cdp_data.segment import SegmentConfig, UnsegmentableEpisode, segment_episode
from cdp_data.shards import TACTILE, WRIST, ShardWriter
from cdp_data.topics import DEFAULT_TOPIC_MAP
from cdp_sim.config import POLICY_RATE_HZ, SimConfig

GOAL_SHARDS_OVER_RAW = 0.5
BATCH_SIZE = 64
NUM_WORKERS = 2


def record(connectors: list[str], episodes: int, seed: int, out: Path) -> tuple[list[Path], list[dict], float]:
    """Record the episodes (one process); returns the files, their index rows and the wall time."""
    cfg = SimConfig()
    jobs = [Job(connectors[i % len(connectors)], seed + i // len(connectors), "scripted") for i in range(episodes)]
    start = time.perf_counter()
    try:
        rows = [record_episode(job, out, cfg) for job in jobs]
    finally:  # release the renderers before DataLoader workers fork
        for env in collect._ENVS.values():
            env.close()
        collect._ENVS.clear()
    return [out / job.filename for job in jobs], rows, time.perf_counter() - start


def raw_read_decode(files: list[Path], imdecode: bool = True) -> tuple[int, int]:
    """Every message of every file decoded, and every CompressedImage payload; (messages, images)."""
    messages = images = 0
    for path in files:
        with path.open("rb") as f:
            for _, _, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                messages += 1
                if hasattr(decoded, "format"):  # sensor_msgs/msg/CompressedImage
                    images += 1
                    if imdecode and cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR) is None:
                        raise RuntimeError(f"{path.name}: cv2.imdecode failed on a {decoded.format} payload")
    return messages, images


def compressed_payloads(files: list[Path]) -> list[bytes]:
    payloads = []
    for path in files:
        with path.open("rb") as f:
            for _, _, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                if hasattr(decoded, "format"):
                    payloads.append(bytes(decoded.data))
    return payloads


def imdecode_only(payloads: list[bytes]) -> int:
    for payload in payloads:
        cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    return len(payloads)


def to_shards(files: list[Path], root: Path, rate_hz: float) -> tuple[int, int, list[str]]:
    """MCAP files -> a new shard dataset at ``root``, as ``cdp-segment`` does; (episodes, rows, skipped)."""
    writer = ShardWriter(root, rate_hz, [WRIST, *TACTILE])
    cfg, added, rows, skipped = SegmentConfig(), 0, 0, []
    for path in files:
        episode = read_episode(path, DEFAULT_TOPIC_MAP)
        try:
            if missing := writer.missing_images(episode):
                raise UnsegmentableEpisode(f"missing {missing[0]}")
            seg = segment_episode(episode, rate_hz, cfg)
        except UnsegmentableEpisode as err:
            skipped.append(f"{path.name}: {err}")
            continue
        rows += writer.add(episode, seg, str(path.resolve()))["length"]
        added += 1
    writer.commit()
    return added, rows, skipped


def random_access(ds: WindowDataset, indices: np.ndarray) -> int:
    for i in indices:
        ds[int(i)]
    return len(indices)


def loader_run(ds: WindowDataset, batches: int, seed: int) -> tuple[float, float]:
    """(first batch s, worker start included; s for the next ``batches`` batches)."""
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=BATCH_SIZE * (batches + 1),
                                             generator=torch.Generator().manual_seed(seed))
    loader = torch.utils.data.DataLoader(ds, batch_size=BATCH_SIZE, sampler=sampler, num_workers=NUM_WORKERS)
    start = time.perf_counter()
    it = iter(loader)
    next(it)
    first = time.perf_counter()
    n = sum(len(batch["action"]) for batch in it)
    end = time.perf_counter()
    del it
    if n != BATCH_SIZE * batches:
        raise RuntimeError(f"DataLoader gave {n} windows after the first batch, expected {BATCH_SIZE * batches}")
    return first - start, end - first


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def measure(connectors: list[str], episodes: int, seed: int, repeats: int, windows: int, batches: int,
            rate_hz: float, tmpdir: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="shard_speed_", dir=tmpdir) as tmp:
        runs = Path(tmp) / "runs"
        runs.mkdir()
        files, rec_rows, record_s = record(connectors, episodes, seed, runs)
        mcap_bytes = sum(p.stat().st_size for p in files)
        payloads = compressed_payloads(files)

        messages, images = raw_read_decode(files)  # untimed warm-ups, and the counts every repeat must match
        imdecode_only(payloads)
        added, rows, skipped = to_shards(files, Path(tmp) / "warmup", rate_hz)
        times: dict[str, list[float]] = {"raw_decode": [], "raw_ros2_only": [], "imdecode_only": [], "shards": []}
        for r in range(repeats):
            seconds, counts = timed(lambda: raw_read_decode(files))
            if counts != (messages, images):
                raise RuntimeError(f"raw read + decode saw {counts}, the warm-up {(messages, images)}")
            times["raw_decode"].append(seconds)
            times["raw_ros2_only"].append(timed(lambda: raw_read_decode(files, imdecode=False))[0])
            times["imdecode_only"].append(timed(lambda: imdecode_only(payloads))[0])
            seconds, out = timed(lambda r=r: to_shards(files, Path(tmp) / f"dataset_{r}", rate_hz))
            if out[:2] != (added, rows):
                raise RuntimeError(f"repeat {r} wrote {out[:2]} (episodes, rows), the warm-up {(added, rows)}")
            times["shards"].append(seconds)

        root = Path(tmp) / "dataset_0"
        init_s, ds = [], None
        access_s, loader_first_s, loader_s = [], [], []
        rng = np.random.default_rng(seed)
        for r in range(repeats):
            seconds, ds = timed(lambda: WindowDataset(root))
            init_s.append(seconds)
            if r == 0:
                random_access(ds, rng.integers(0, len(ds), min(windows, 50)))  # warm-up
            access_s.append(timed(lambda ds=ds: random_access(ds, rng.integers(0, len(ds), windows)))[0])
            first, rest = loader_run(ds, batches, seed + r)
            loader_first_s.append(first)
            loader_s.append(rest)
        n_windows = len(ds)
        item = ds[0]
        images_per_window = sum(t.shape[0] if t.dim() == 4 else 1  # (steps, C, H, W) or a (C, H, W) reference
                                for name, t in item.items() if name.startswith("observation.images."))

    med = {name: statistics.median(t) for name, t in times.items()}
    mb = mcap_bytes / 1e6
    raw_eps, raw_img = episodes / med["raw_decode"], images / med["raw_decode"]
    shards_eps = episodes / med["shards"]
    access, loader, loader_first = (statistics.median(t) for t in (access_s, loader_s, loader_first_s))
    access_wps, loader_wps = windows / access, BATCH_SIZE * batches / loader
    return {
        "connectors": connectors,
        "episodes": episodes,
        "seed": seed,
        "repeats": repeats,
        "rate_hz": rate_hz,
        "successes": sum(r["success"] for r in rec_rows),
        "record_wall_s": record_s,  # untimed setup, for reference
        "mcap_bytes": mcap_bytes,
        "messages": messages,
        "compressed_images": images,
        "raw_decode_s": med["raw_decode"],
        "raw_decode_episodes_per_s": raw_eps,
        "raw_decode_mb_per_s": mb / med["raw_decode"],
        "raw_decode_msgs_per_s": messages / med["raw_decode"],
        "raw_decode_images_per_s": raw_img,
        "raw_ros2_only_episodes_per_s": episodes / med["raw_ros2_only"],
        "raw_ros2_only_mb_per_s": mb / med["raw_ros2_only"],
        "imdecode_only_images_per_s": images / med["imdecode_only"],
        "imdecode_share_of_raw_decode": med["imdecode_only"] / med["raw_decode"],
        "shards_s": med["shards"],
        "shards_episodes_added": added,
        "shards_rows": rows,
        "shards_skipped": skipped,
        "shards_episodes_per_s": shards_eps,
        "shards_mb_per_s": mb / med["shards"],
        "shards_over_raw_decode": shards_eps / raw_eps,
        "shards_goal": GOAL_SHARDS_OVER_RAW,
        "shards_meets_goal": shards_eps / raw_eps >= GOAL_SHARDS_OVER_RAW,
        "dataset_windows": n_windows,
        "dataset_init_s": statistics.median(init_s),
        "images_per_window": images_per_window,
        "random_access_windows": windows,
        "random_access_windows_per_s": access_wps,
        "random_access_ms_per_window": 1e3 * access / windows,
        "random_access_images_per_s": access_wps * images_per_window,
        "random_access_over_raw_decode_images": access_wps * images_per_window / raw_img,
        "random_access_over_imdecode_only": access_wps * images_per_window * med["imdecode_only"] / images,
        "loader_batch_size": BATCH_SIZE,
        "loader_num_workers": NUM_WORKERS,
        "loader_batches": batches,
        "loader_first_batch_s": loader_first,
        "loader_windows_per_s": loader_wps,
        "loader_images_per_s": loader_wps * images_per_window,
        "loader_over_raw_decode_images": loader_wps * images_per_window / raw_img,
        "loader_over_imdecode_only": loader_wps * images_per_window * med["imdecode_only"] / images,
        "repeat_s": {**times, "dataset_init": init_s, "random_access": access_s, "loader_first_batch": loader_first_s,
                     "loader": loader_s},
    }


def table(f: dict) -> str:
    """The figures as text; the last column is each speed over the raw read + decode baseline's
    (context rows: over ``cv2.imdecode`` alone)."""
    ipw, raw_img = f["images_per_window"], f["raw_decode_images_per_s"]
    rows = [
        ("episodes (recorded, untimed)", f"{f['episodes']}", "episodes", f"{f['successes']} successes"),
        ("MCAP bytes in", f"{f['mcap_bytes'] / 1e6:.2f}", "MB", ""),
        ("messages / compressed images", f"{f['messages']} / {f['compressed_images']}", "msgs / images", ""),
        ("raw read + decode (baseline)", f"{f['raw_decode_episodes_per_s']:.1f}", "episodes/s", "1.000x raw"),
        ("raw read + decode (baseline)", f"{f['raw_decode_mb_per_s']:.2f}", "MB/s", "1.000x raw"),
        ("raw read + decode (baseline)", f"{raw_img:.0f}", "images/s", "1.000x raw"),
        ("  context: raw read + ROS 2 decode, no imdecode", f"{f['raw_ros2_only_episodes_per_s']:.1f}",
         "episodes/s", f"{f['raw_ros2_only_episodes_per_s'] / f['raw_decode_episodes_per_s']:.3f}x raw"),
        ("  context: cv2.imdecode alone", f"{f['imdecode_only_images_per_s']:.0f}", "images/s",
         f"{f['imdecode_share_of_raw_decode']:.3f} of raw's time"),
        ("MCAP -> shards (read, segment, add, commit)", f"{f['shards_episodes_per_s']:.1f}", "episodes/s",
         f"{f['shards_over_raw_decode']:.3f}x raw"),
        ("MCAP -> shards (read, segment, add, commit)", f"{f['shards_mb_per_s']:.2f}", "MB/s",
         f"{f['shards_over_raw_decode']:.3f}x raw"),
        ("MCAP -> shards: goal", f">= {f['shards_goal']:.2f}", "x raw episodes/s",
         "met" if f["shards_meets_goal"] else "NOT met"),
        ("dataset: WindowDataset(root) build", f"{1e3 * f['dataset_init_s']:.1f}", "ms",
         f"{f['dataset_windows']} windows"),
        ("dataset: ds[i] random access", f"{f['random_access_windows_per_s']:.0f}", "windows/s", ""),
        ("dataset: ds[i] random access", f"{f['random_access_ms_per_window']:.3f}", "ms/window", ""),
        (f"dataset: ds[i], windows/s x {ipw} images", f"{f['random_access_images_per_s']:.0f}", "images/s",
         f"{f['random_access_over_raw_decode_images']:.3f}x raw"),
        ("  context: ds[i] images/s over imdecode alone", f"{f['random_access_over_imdecode_only']:.3f}", "x speed",
         f"{f['random_access_over_imdecode_only']:.3f}x imdecode"),
        (f"dataset: DataLoader({BATCH_SIZE}, {NUM_WORKERS} workers)", f"{f['loader_windows_per_s']:.0f}",
         "windows/s", ""),
        (f"dataset: DataLoader, windows/s x {ipw} images", f"{f['loader_images_per_s']:.0f}", "images/s",
         f"{f['loader_over_raw_decode_images']:.3f}x raw"),
        ("  context: DataLoader images/s over imdecode alone", f"{f['loader_over_imdecode_only']:.3f}", "x speed",
         f"{f['loader_over_imdecode_only']:.3f}x imdecode"),
        ("dataset: DataLoader first batch (start-up)", f"{1e3 * f['loader_first_batch_s']:.0f}", "ms", ""),
    ]
    lines = format_table(rows)
    lines.append("")
    lines.append(f"{', '.join(f['connectors'])}: {f['episodes']} scripted episodes from seed {f['seed']} "
                 f"(recorded in {f['record_wall_s']:.1f} s, untimed); {f['shards_episodes_added']} added as "
                 f"{f['shards_rows']} rows at {f['rate_hz']:g} Hz; median of {f['repeats']} repeats.")
    lines.append(f"Image ratios: windows/s x {ipw} images decoded per window (2 wrist + 4 tactile + 2 tactile "
                 f"references, each also made float32 CHW) over the raw baseline's {f['compressed_images']} "
                 f"imdecoded images / its whole read + decode time.")
    lines += [f"skipped {s}" for s in f["shards_skipped"]]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12, help="scripted episodes to record (default 12)")
    parser.add_argument("--connectors", default="te_mini_umnl_6,usb_a",
                        help="comma-separated connector names or spec paths (default te_mini_umnl_6,usb_a)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each measurement (default 3)")
    parser.add_argument("--windows", type=int, default=1000, help="random ds[i] fetches per repeat (default 1000)")
    parser.add_argument("--batches", type=int, default=4,
                        help=f"DataLoader batches of {BATCH_SIZE} timed per repeat, after the first (default 4)")
    parser.add_argument("--rate", type=float, default=POLICY_RATE_HZ,
                        help="shard rows per second, as cdp-segment --rate")
    parser.add_argument("--tmpdir", default=None, help="where the temp dir of files goes (default: the system's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    connectors = [c for c in args.connectors.split(",") if c]
    if not connectors:
        parser.error("--connectors names none")
    for name in ("episodes", "repeats", "windows", "batches"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")
    figures = measure(connectors, args.episodes, args.seed, args.repeats, args.windows, args.batches, args.rate,
                      args.tmpdir)
    print(json.dumps(figures) if args.json else table(figures))


if __name__ == "__main__":
    main()
