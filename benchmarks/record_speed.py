"""How fast an episode is written to MCAP by the recorder and read back by ``read_episode``.

Goal: recording must not be what bounds data collection (write time well under the episode's
simulated duration), and reading must keep up with training, close to what the mcap libraries allow.

Run from the repository root::

    python benchmarks/record_speed.py                  # one te_mini_umnl_6 episode, 5 repeats, a table
    python benchmarks/record_speed.py --repeats 3 --json  # one JSON object of the figures

One scripted episode is run once, recorded by an ``EpisodeRecorder`` while a second observer keeps
deep copies of the reset's (obs, info) and of every ``Transition`` (copies, because an observation
may alias the renderer's buffer). Writing is then timed without the simulator: the captured
transitions are replayed into a fresh ``EpisodeRecorder`` (``on_reset``, ``on_step`` for each,
``finish``) ``--repeats`` times into a temp dir; this includes JPEG/PNG encoding, CDR serialisation,
zstd chunk compression and the writer's fsyncs, so it depends on the file system of ``--tmpdir``.
Reading is timed on the live-recorded file: ``read_episode`` (our reader: CRC-checked records, ROS 2
decode of every message, the contract's checks, streams built), against two baselines measured in the
same run on the same file: raw ``mcap.reader.make_reader(f).iter_messages()`` without decoding, and
the same with ``mcap_ros2.decoder.DecoderFactory`` decoding every message (``iter_decoded_messages``).
Reads are interleaved per repeat after one untimed warm-up of each; every figure is the median of
the repeats. MB is 10**6 bytes of the file (the compressed size on disk), messages exclude metadata.
Each replayed file is checked to hold the live recording's messages (topic, log time, bytes) and
metadata; chunk boundaries may differ, as the live writer also closes a chunk each wall second.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from _table import format_table
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from cdp_data.mcap_reader import read_episode
from cdp_data.recorder import EpisodeRecorder
from cdp_sim.config import SimConfig
from cdp_sim.demonstrator import ScriptedDemonstrator
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import EpisodeResult, Transition, run_episode


class Capture:
    """An observer that keeps the episode in memory, to replay it into a recorder later."""

    def __init__(self) -> None:
        self.reset: tuple[dict, dict] | None = None
        self.steps: list[Transition] = []

    def on_reset(self, obs: dict, info: dict) -> None:
        self.reset = copy.deepcopy((obs, info))

    def on_step(self, step: Transition) -> None:
        self.steps.append(copy.deepcopy(step))


def make_recorder(path: Path, demonstrator: ScriptedDemonstrator) -> EpisodeRecorder:
    description = demonstrator.describe()  # as cdp_data.collect records it
    return EpisodeRecorder(path, driver=demonstrator.name, driver_config_hash=description["config_hash"],
                           thresholds=description.get("thresholds"))


def replay(capture: Capture, path: Path, demonstrator: ScriptedDemonstrator, result: EpisodeResult,
           cfg: SimConfig) -> int:
    """Write the captured episode to ``path``; returns the number of messages written."""
    recorder = make_recorder(path, demonstrator)
    recorder.on_reset(*capture.reset)
    for step in capture.steps:
        recorder.on_step(step)
    recorder.finish(result, cfg)
    return recorder.writer.message_count


def contents(path: Path) -> tuple[list, list]:
    """The messages (topic, log time, data) and metadata records of an MCAP file, in file order."""
    with path.open("rb") as f:
        reader = make_reader(f)
        messages = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
        return messages, [(r.name, r.metadata) for r in reader.iter_metadata()]


def raw_read(path: Path) -> int:
    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def raw_decode_read(path: Path) -> int:
    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())


def our_read(path: Path) -> int:
    episode = read_episode(path)
    return (sum(len(s.values) for s in episode.series.values()) + sum(len(s) for s in episode.images.values())
            + sum(len(s.values) for s in episode.labels.values()))


def timed(fn: Callable[[], int]) -> tuple[float, int]:
    start = time.perf_counter()
    n = fn()
    return time.perf_counter() - start, n


def measure(connector: str, seed: int, repeats: int, tmpdir: str | None) -> dict:
    cfg = SimConfig()
    env = InsertionEnv(connector, cfg)
    demonstrator = ScriptedDemonstrator(env.cfg.controller)
    with tempfile.TemporaryDirectory(prefix="record_speed_", dir=tmpdir) as tmp:
        live = Path(tmp) / "live.mcap"
        recorder, capture = make_recorder(live, demonstrator), Capture()
        try:
            result = run_episode(env, demonstrator, seed, observers=[recorder, capture])
        except BaseException:
            recorder.writer.abort()
            raise
        finally:
            env.close()
        recorder.finish(result, env.cfg)
        messages, size = recorder.writer.message_count, live.stat().st_size
        live_contents = contents(live)

        write_s, same = [], True
        for i in range(repeats):
            path = Path(tmp) / f"replay_{i}.mcap"
            seconds, n = timed(lambda path=path: replay(capture, path, demonstrator, result, env.cfg))
            if n != messages:
                raise RuntimeError(f"replay wrote {n} messages, the live recording {messages}")
            same &= contents(path) == live_contents
            path.unlink()
            write_s.append(seconds)

        readers = {"raw": raw_read, "raw_decode": raw_decode_read, "ours": our_read}
        read_s: dict[str, list[float]] = {name: [] for name in readers}
        for name, fn in readers.items():  # untimed warm-up; each must see every message
            if (n := fn(live)) != messages:
                raise RuntimeError(f"{name} read {n} of {messages} messages")
        for _ in range(repeats):
            for name, fn in readers.items():
                read_s[name].append(timed(lambda fn=fn: fn(live))[0])

    mb = size / 1e6
    write = statistics.median(write_s)
    read = {name: statistics.median(times) for name, times in read_s.items()}
    return {
        "connector": connector,
        "seed": seed,
        "repeats": repeats,
        "success": result.success,
        "policy_steps": result.steps,
        "messages": messages,
        "file_bytes": size,
        "sim_duration_s": result.duration_s,
        "episode_wall_s": result.wall_s,  # the live run: simulation and recording together
        "replay_matches_live": same,
        "write_s": write,
        "write_msgs_per_s": messages / write,
        "write_mb_per_s": mb / write,
        "write_over_sim_duration": write / result.duration_s,
        "read_s": read,
        "read_msgs_per_s": {name: messages / s for name, s in read.items()},
        "read_mb_per_s": {name: mb / s for name, s in read.items()},
        "ours_over_raw": read["raw"] / read["ours"],  # speed ratios: below 1 is slower than the baseline
        "ours_over_raw_decode": read["raw_decode"] / read["ours"],
        "raw_decode_over_raw": read["raw"] / read["raw_decode"],
        "repeat_s": {"write": write_s, **read_s},
    }


def table(f: dict) -> str:
    """The figures as text; the last column is each speed over a baseline's (or time over sim time)."""
    msgs, mbs, raw = f["read_msgs_per_s"], f["read_mb_per_s"], f["read_msgs_per_s"]["raw"]
    rows = [
        ("messages per episode", f"{f['messages']}", "messages", ""),
        ("file size", f"{f['file_bytes'] / 1e6:.2f}", "MB", ""),
        ("simulated episode duration", f"{f['sim_duration_s']:.2f}", "sim s", ""),
        ("write: replay into EpisodeRecorder", f"{f['write_msgs_per_s']:.0f}", "msg/s",
         f"{f['write_msgs_per_s'] / raw:.3f}x raw"),
        ("write: replay into EpisodeRecorder", f"{f['write_mb_per_s']:.2f}", "MB/s",
         f"{f['write_msgs_per_s'] / raw:.3f}x raw"),
        ("write: time per episode", f"{1e3 * f['write_s']:.1f}", "ms",
         f"{f['write_over_sim_duration']:.3f}x sim time"),
        ("read: raw mcap iter_messages (baseline)", f"{msgs['raw']:.0f}", "msg/s", "1.000x raw"),
        ("read: raw mcap iter_messages (baseline)", f"{mbs['raw']:.2f}", "MB/s", "1.000x raw"),
        ("read: raw mcap + ros2 decode (baseline 2)", f"{msgs['raw_decode']:.0f}", "msg/s",
         f"{f['raw_decode_over_raw']:.3f}x raw"),
        ("read: raw mcap + ros2 decode (baseline 2)", f"{mbs['raw_decode']:.2f}", "MB/s",
         f"{f['raw_decode_over_raw']:.3f}x raw"),
        ("read: read_episode (decode + checks)", f"{msgs['ours']:.0f}", "msg/s", f"{f['ours_over_raw']:.3f}x raw"),
        ("read: read_episode (decode + checks)", f"{mbs['ours']:.2f}", "MB/s", f"{f['ours_over_raw']:.3f}x raw"),
        ("read: read_episode vs raw + decode", f"{f['ours_over_raw_decode']:.3f}", "x speed",
         f"{f['ours_over_raw_decode']:.3f}x raw+decode"),
    ]
    lines = format_table(rows)
    lines.append("")
    lines.append(f"{f['connector']}, seed {f['seed']}: {'success' if f['success'] else 'failure'} in "
                 f"{f['policy_steps']} policy steps, live episode wall {f['episode_wall_s']:.2f} s (sim + recording); "
                 f"median of {f['repeats']} repeats; replayed files "
                 f"{'match' if f['replay_matches_live'] else 'DIFFER from'} the live recording")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed writes and reads of each kind (default 5)")
    parser.add_argument("--connector", default="te_mini_umnl_6", help="connector name or spec path")
    parser.add_argument("--seed", type=int, default=0, help="seed of the recorded episode")
    parser.add_argument("--tmpdir", default=None, help="where the temp dir of files goes (default: the system's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    figures = measure(args.connector, args.seed, args.repeats, args.tmpdir)
    print(json.dumps(figures) if args.json else table(figures))


if __name__ == "__main__":
    main()
