"""Reading an episode — a sim log or a real ROS 2 bag — into time-stamped streams of the topic contract.

Streams are aligned on ``header.stamp`` (the sensor time), not on log time; headerless messages
(the demonstrator's phase) use log time. A file cut short by a crash is read up to its last complete
chunk and the loss is reported in ``Episode.recovery``. Everything else that is wrong with a file
raises ``EpisodeFileError`` with the file and the problem.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_writer import EPISODE_METADATA
from cdp_data.topics import CONTRACT, DEFAULT_TOPIC_MAP, TopicMap

MCAP_MAGIC = b"\x89MCAP0\r\n"
RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "32FC1": 1}


@dataclass
class Series:
    """A numeric stream: ``values[i]`` was measured at ``stamps_ns[i]``."""

    stamps_ns: np.ndarray
    values: np.ndarray


@dataclass
class ImageSeries:
    """An image stream, kept encoded; ``frame(i)`` decodes one image to RGB uint8 (or float32 depth)."""

    stamps_ns: np.ndarray
    payloads: list[bytes]
    encodings: list[str]  # "jpeg", "png", or a raw encoding such as "rgb8"
    sizes: list[tuple[int, int]]  # (width, height)

    def frame(self, i: int) -> np.ndarray:
        encoding, payload = self.encodings[i], self.payloads[i]
        width, height = self.sizes[i]
        if encoding in RAW_ENCODINGS:
            if encoding == "32FC1":
                return np.frombuffer(payload, dtype="<f4").reshape(height, width).copy()
            pixels = np.frombuffer(payload, dtype=np.uint8).reshape(height, width, RAW_ENCODINGS[encoding])
            if encoding == "bgr8":
                return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
            if encoding == "mono8":
                return np.repeat(pixels, 3, axis=2)
            return pixels.copy()
        bgr = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def __len__(self) -> int:
        return len(self.payloads)


@dataclass
class Labels:
    stamps_ns: np.ndarray
    values: list[str]


@dataclass
class Episode:
    path: Path
    metadata: dict
    series: dict[str, Series] = field(default_factory=dict)
    images: dict[str, ImageSeries] = field(default_factory=dict)
    labels: dict[str, Labels] = field(default_factory=dict)
    recovery: str | None = None  # set when the file was truncated and only partly recovered

    @property
    def start_ns(self) -> int:
        return int(min(s.stamps_ns[0] for s in self._all_streams()))

    @property
    def end_ns(self) -> int:
        return int(max(s.stamps_ns[-1] for s in self._all_streams()))

    def _all_streams(self):
        return [*self.series.values(), *self.images.values()]

    def has(self, key: str) -> bool:
        return key in self.series or key in self.images or key in self.labels

    def synchronized(self, rate_hz: float) -> SynchronizedSteps:
        """Steps at ``rate_hz`` from the episode start; each stream holds its latest sample (zero-order hold)."""
        period = int(round(1e9 / rate_hz))
        times = np.arange(self.start_ns, self.end_ns + 1, period, dtype=np.int64)
        index = {key: _hold_index(s.stamps_ns, times) for key, s in [*self.series.items(), *self.images.items(),
                                                                     *self.labels.items()]}
        return SynchronizedSteps(self, times, index)


def _hold_index(stamps_ns: np.ndarray, times_ns: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(stamps_ns, times_ns, side="right") - 1, 0, len(stamps_ns) - 1)


@dataclass
class SynchronizedSteps:
    """``index[key][k]`` is the sample of stream ``key`` in effect at ``times_ns[k]``."""

    episode: Episode
    times_ns: np.ndarray
    index: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.times_ns)

    def values(self, key: str) -> np.ndarray:
        return self.episode.series[key].values[self.index[key]]

    def labels(self, key: str) -> list[str]:
        values = self.episode.labels[key].values
        return [values[i] for i in self.index[key]]

    def window(self, key: str, k: int, duration_s: float) -> np.ndarray:
        """The high-rate samples of ``key`` in the ``duration_s`` before step ``k``, at their own rate."""
        s = self.episode.series[key]
        t = self.times_ns[k]
        lo = np.searchsorted(s.stamps_ns, t - int(duration_s * 1e9), side="right")
        hi = np.searchsorted(s.stamps_ns, t, side="right")
        return s.values[lo:hi]


def read_episode(path: str | Path, topic_map: TopicMap = DEFAULT_TOPIC_MAP,
                 required: tuple[str, ...] | None = None) -> Episode:
    """Read and check one episode file. ``required`` defaults to the contract's required streams."""
    path = Path(path)
    required = tuple(k for k, s in CONTRACT.items() if s.required) if required is None else required
    raw = _read_records(path)
    episode = Episode(path=path, metadata=raw.metadata, recovery=raw.recovery)
    decoders = DecoderFactory()
    collected: dict[str, list] = {}
    for message in raw.messages:
        channel = raw.channels[message.channel_id]
        key = topic_map.key_for(channel.topic)
        if key is None:
            continue  # not part of the contract: other topics of a real bag are ignored
        schema = raw.schemas.get(channel.schema_id)
        spec = CONTRACT[key]
        if schema is None or schema.name not in spec.types or schema.encoding != "ros2msg":
            name = schema.name if schema else "no schema"
            raise EpisodeFileError(path, f"unknown schema '{name}' on topic {channel.topic} "
                                         f"(stream '{key}' takes {' or '.join(spec.types)})")
        decode = decoders.decoder_for(channel.message_encoding, schema)
        if decode is None:
            raise EpisodeFileError(path, f"cannot decode '{channel.message_encoding}' messages on {channel.topic}")
        try:
            decoded = decode(message.data)
        except Exception as err:  # the decoder raises assorted errors on malformed CDR
            raise EpisodeFileError(path, f"malformed message on {channel.topic} at log time "
                                         f"{message.log_time} ns ({err})") from None
        collected.setdefault(key, []).append((message, decoded))
    for key in required:
        if key not in collected:
            raise EpisodeFileError(path, f"missing required topic {topic_map.topic(key)} (stream '{key}')")
    for key, items in collected.items():
        _add_stream(episode, key, items, topic_map.topic(key))
    return episode


@dataclass
class _RawEpisode:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: dict
    recovery: str | None


def _read_records(path: Path) -> _RawEpisode:
    if not path.is_file():
        raise EpisodeFileError(path, "no such file")
    data = path.read_bytes()
    if not data:
        raise EpisodeFileError(path, "empty file (0 bytes)")
    if not data.startswith(MCAP_MAGIC):
        raise EpisodeFileError(path, "not an MCAP file (bad magic bytes)")
    schemas, channels, messages, metadata = {}, {}, [], {}
    chunks, footer, problem = 0, False, None
    reader = StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                # A chunk is unpacked only once read whole, so a truncated one is dropped whole.
                for sub in breakup_chunk(record, validate_crc=True):
                    _collect(sub, schemas, channels, messages)
                chunks += 1
            elif isinstance(record, Footer):
                footer = True
            elif record.__class__.__name__ == "Metadata" and record.name == EPISODE_METADATA:
                metadata = {k: _json_or_str(v) for k, v in record.metadata.items()}
            else:
                _collect(record, schemas, channels, messages)
    except (McapError, struct.error, ValueError, EOFError) as err:
        problem = str(err) or err.__class__.__name__
    if footer and problem is None:
        return _RawEpisode(schemas, channels, messages, metadata, None)
    if not messages:
        raise EpisodeFileError(path, f"truncated or corrupt MCAP with no complete chunk to recover ({problem})")
    span = (max(m.log_time for m in messages) - min(m.log_time for m in messages)) / 1e9
    recovery = (f"truncated file: recovered {len(messages)} messages from {chunks} complete chunks "
                f"({span:.2f} s); the rest is lost")
    return _RawEpisode(schemas, channels, messages, metadata, recovery)


def _collect(record, schemas, channels, messages) -> None:
    if isinstance(record, Schema):
        schemas[record.id] = record
    elif isinstance(record, Channel):
        channels[record.id] = record
    elif isinstance(record, Message):
        messages.append(record)


def _json_or_str(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def _stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def _add_stream(episode: Episode, key: str, items: list, topic: str) -> None:
    path = episode.path
    if key == "phase":
        stamps = np.array([m.log_time for m, _ in items], dtype=np.int64)
        _check_stamps(path, topic, stamps)
        episode.labels[key] = Labels(stamps, [str(d.data) for _, d in items])
        return
    stamps = np.array([_stamp(d) for _, d in items], dtype=np.int64)
    _check_stamps(path, topic, stamps)
    if key.endswith("_image") or key.endswith("_depth"):
        episode.images[key] = _image_series(path, topic, stamps, [d for _, d in items])
        return
    if key == "wrench":
        values = [(d.wrench.force.x, d.wrench.force.y, d.wrench.force.z,
                   d.wrench.torque.x, d.wrench.torque.y, d.wrench.torque.z) for _, d in items]
    elif key in ("tcp_pose", "target_pose", "plug_in_hand"):
        values = [(d.pose.position.x, d.pose.position.y, d.pose.position.z) for _, d in items]
    else:  # action
        values = [(d.vector.x, d.vector.y, d.vector.z) for _, d in items]
    array = np.array(values, dtype=np.float64)
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise EpisodeFileError(path, f"non-finite reading (NaN/inf) on {topic} at message {i} "
                                     f"(stamp {stamps[i] / 1e9:.6f} s)")
    episode.series[key] = Series(stamps, array)


def _check_stamps(path: Path, topic: str, stamps: np.ndarray) -> None:
    steps = np.diff(stamps)
    if (steps < 0).any():
        i = int(np.flatnonzero(steps < 0)[0]) + 1
        raise EpisodeFileError(path, f"non-monotonic header.stamp on {topic} at message {i}")
    if (steps == 0).any():
        i = int(np.flatnonzero(steps == 0)[0]) + 1
        raise EpisodeFileError(path, f"duplicated header.stamp on {topic} at message {i} "
                                     f"({stamps[i] / 1e9:.6f} s)")


def _image_series(path: Path, topic: str, stamps: np.ndarray, msgs: list) -> ImageSeries:
    payloads, encodings, sizes = [], [], []
    for i, d in enumerate(msgs):
        if hasattr(d, "format"):  # CompressedImage
            payload = bytes(d.data)
            fmt = "png" if "png" in d.format.lower() else "jpeg"
            try:
                size = Image.open(io.BytesIO(payload)).size  # reads the header only
            except Exception:
                raise EpisodeFileError(path, f"undecodable {fmt} image on {topic} at message {i}") from None
        else:
            fmt = d.encoding
            if fmt not in RAW_ENCODINGS:
                raise EpisodeFileError(path, f"unsupported image encoding '{fmt}' on {topic} "
                                             f"(accepted: {', '.join(RAW_ENCODINGS)})")
            payload, size = bytes(d.data), (int(d.width), int(d.height))
            row = size[0] * (4 if fmt == "32FC1" else RAW_ENCODINGS[fmt])
            if int(d.step) != row or len(payload) != row * size[1]:
                raise EpisodeFileError(path, f"image on {topic} at message {i} has step {d.step} and "
                                             f"{len(payload)} bytes, expected {row} and {row * size[1]}")
            if fmt == "32FC1" and not np.isfinite(np.frombuffer(payload, dtype="<f4")).all():
                raise EpisodeFileError(path, f"non-finite reading (NaN/inf) in {topic} at message {i}")
        if sizes and size != sizes[0]:
            raise EpisodeFileError(path, f"image size changes mid-episode on {topic}: {sizes[0][0]}x{sizes[0][1]} "
                                         f"then {size[0]}x{size[1]} at message {i}")
        payloads.append(payload)
        encodings.append(fmt)
        sizes.append(size)
    return ImageSeries(stamps, payloads, encodings, sizes)
