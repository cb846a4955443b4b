"""Fuzzing the episode reader: truncations, bit flips and deleted chunks of a valid episode file.

The property: ``read_episode`` raises ``EpisodeFileError`` (one line naming the file) or returns an
episode whose every stream is the original's, or a prefix of it when the file was cut short and says
so. Never another exception, never a wrong value accepted.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from cdp_data import ros2
from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_reader import Episode, read_episode
from cdp_data.mcap_writer import EPISODE_METADATA, EpisodeWriter

CHUNK, MESSAGE_INDEX, METADATA, DATA_END = 0x06, 0x07, 0x0C, 0x0F


def _episode_file(path: Path) -> Path:
    """Every kind of contract stream, in five chunks, with the episode metadata."""
    writer = EpisodeWriter(path)
    rng = np.random.default_rng(3)
    for k in range(200):  # 0.4 s of the controller-rate streams at 500 Hz, the policy streams at 25 Hz
        t = ros2.STAMP_BASE_NS + k * 2_000_000
        writer.write("wrench", ros2.wrench_stamped(t, "ft", rng.normal(size=6)), t)
        writer.write("tcp_pose", ros2.pose_stamped(t, "world", rng.normal(size=3)), t)
        if k % 20 == 0:
            rgb = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
            jpeg, png = (cv2.imencode(ext, rgb)[1].tobytes() for ext in (".jpg", ".png"))
            writer.write("wrist_image", ros2.compressed_image(t, "cam", "jpeg", jpeg), t)
            writer.write("tactile_left_image", ros2.compressed_image(t, "gel", "png", png), t)
            writer.write("tactile_left_depth", ros2.float_image(t, "gel", rng.random((6, 8))), t)
            writer.write("action", ros2.vector3_stamped(t, "world", rng.normal(size=3)), t)
            writer.write("phase", ros2.string(f"phase {k}"), t)
        if k % 40 == 39:
            writer.flush()
    writer.add_metadata(EPISODE_METADATA, {"connector": "c1", "seed": "7", "outcome": "success"})
    return writer.finish()


def _record_spans(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level record of a valid file."""
    spans, pos = [], 8
    while pos < len(data) - 8:
        end = pos + 9 + int.from_bytes(data[pos + 1:pos + 9], "little")
        spans.append((data[pos], pos, end))
        pos = end
    return spans


def _streams(episode: Episode) -> dict[str, tuple[np.ndarray, list]]:
    streams = {k: (s.stamps_ns, list(s.values)) for k, s in episode.series.items()}
    streams |= {k: (s.stamps_ns, s.payloads) for k, s in episode.images.items()}
    return streams | {k: (s.stamps_ns, s.values) for k, s in episode.labels.items()}


def _check(path: Path, original: Episode, metadata_may_differ: bool) -> str:
    try:
        episode = read_episode(path)
    except EpisodeFileError as err:
        assert str(err).startswith(f"{path}: ") and "\n" not in str(err)
        return "refused"
    whole = not episode.cut_short
    assert whole == (episode.recovery is None or "no message was lost" in episode.recovery), episode.recovery
    expected = _streams(original)
    for key, (stamps, values) in _streams(episode).items():
        n = len(stamps)
        assert n == len(expected[key][0]) or (not whole and n < len(expected[key][0])), key
        np.testing.assert_array_equal(stamps, expected[key][0][:n], err_msg=key)
        for got, want in zip(values, expected[key][1][:n], strict=True):
            assert np.array_equal(got, want), key
    if whole:
        assert set(_streams(episode)) == set(expected)
        assert metadata_may_differ or episode.metadata == original.metadata
        return "read whole" if episode.recovery is None else "recovered whole"
    return "recovered a prefix"


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> tuple[bytes, Episode]:
    path = _episode_file(tmp_path_factory.mktemp("fuzz") / "episode.mcap")
    original = read_episode(path)
    assert original.recovery is None and len(original.series["wrench"].values) == 200
    return path.read_bytes(), original


def test_truncated_files_are_recovered_as_prefixes_or_refused(valid, tmp_path):
    data, original = valid
    rng = np.random.default_rng(0)
    boundaries = [b for _, start, _ in _record_spans(data) for b in (start - 1, start, start + 1, start + 20)]
    outcomes = set()
    for length in sorted({*boundaries, *rng.integers(0, len(data), 120).tolist()}):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:length])
        outcomes.add(_check(path, original, metadata_may_differ=False))
    assert outcomes == {"refused", "recovered a prefix", "recovered whole"}


def test_bit_flips_are_detected_or_harmless(valid, tmp_path):
    data, original = valid
    spans = _record_spans(data)
    # Without a data-section CRC nothing guards the metadata record's own bytes.
    metadata = next((s, e) for op, s, e in spans if op == METADATA)
    data_crc = next(int.from_bytes(data[s + 9:e], "little") for op, s, e in spans if op == DATA_END)
    rng = np.random.default_rng(1)
    heads = [p for _, start, _ in spans for p in range(start, start + 9)]
    positions = [*rng.choice(heads, 60, replace=False).tolist(), *rng.integers(0, len(data), 240).tolist()]
    outcomes = []
    for position in positions:
        flipped = bytearray(data)
        flipped[position] ^= 1 << int(rng.integers(0, 8))
        path = tmp_path / "flipped.mcap"
        path.write_bytes(bytes(flipped))
        in_metadata = metadata[0] <= position < metadata[1] and not data_crc
        outcomes.append(_check(path, original, metadata_may_differ=in_metadata))
    assert outcomes.count("refused") > len(positions) // 2


def test_deleted_chunks_and_byte_ranges_are_refused_not_read_as_a_whole_episode(valid, tmp_path):
    data, original = valid
    spans = _record_spans(data)
    chunks = [(s, e) for op, s, e in spans if op == CHUNK]
    assert len(chunks) == 5
    deletions = list(chunks)
    for start, end in chunks:  # the chunk with the message indexes that follow it
        follows = [e for op, s, e in spans if op == MESSAGE_INDEX and s >= end]
        deletions.append((start, follows[0] if follows else end))
    rng = np.random.default_rng(2)
    for _ in range(40):
        start = int(rng.integers(8, len(data) - 1))
        deletions.append((start, min(len(data), start + int(rng.integers(1, 2000)))))
    for start, end in deletions:
        path = tmp_path / "deleted.mcap"
        path.write_bytes(data[:start] + data[end:])
        outcome = _check(path, original, metadata_may_differ=True)
        if (start, end) in chunks:
            assert outcome == "refused", (start, end)
