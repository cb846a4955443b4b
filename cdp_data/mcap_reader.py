"""Reading an episode — a sim log or a real ROS 2 bag — into time-stamped streams of the topic contract.

An episode is a ``.mcap`` file or a rosbag2 bag folder (``cdp_data.bags``). Streams are aligned on
``header.stamp`` (the sensor time), not on log time; headerless messages (the demonstrator's phase,
a robot's outcome, the simulator's latch and grasp slip force) use log time. Each contract stream
comes from exactly one channel, and its values are turned into the contract's axes and units by the
topic map.

The file is read record by record, each bounded by its own length and checked (chunk CRCs, the
data-section CRC when written, the summary's CRC, statistics and chunk index against the data).
A file cut short is read up to its last whole record: ``Episode.recovery`` says what was recovered
and what was lost, and ``Episode.cut_short`` whether recorded messages are missing. Everything else
that is wrong with a file raises ``EpisodeFileError`` with the file and the problem.
"""

from __future__ import annotations

import contextlib
import io
import json
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import lz4.frame
import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, Metadata, Schema, Statistics
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

from cdp_data.bags import bag_part_problem, is_bag, read_bag
from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_writer import EPISODE_METADATA
from cdp_data.topics import CONTRACT, DEFAULT_TOPIC_MAP, STREAMS, VIEWER_STREAMS, TopicMap

MCAP_MAGIC = b"\x89MCAP0\r\n"
RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "32FC1": 1}
LABEL_STREAMS = ("phase", "outcome")
SCALAR_STREAMS = {"latch": np.bool_, "grasp_slip_force": np.float64}  # one value per message, each a ``data`` field


@dataclass
class Series:
    """A numeric stream: ``values[i]`` was measured at ``stamps_ns[i]``; n × 3 per vector, or n values of a scalar
    stream (``SCALAR_STREAMS``)."""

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
    recovery: str | None = None  # set when the file was not whole: what was recovered and what was lost
    cut_short: bool = False  # recorded messages are missing from the file's end: the episode stops early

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
    """Read and check one episode (a ``.mcap`` file or a bag folder). ``required`` defaults to the contract's
    required streams."""
    path = Path(path)
    required = tuple(k for k, s in CONTRACT.items() if s.required) if required is None else required
    raw = _read_bag(path) if is_bag(path) else _read_records(path)
    metadata = raw.metadata or _metadata_message(path, raw)
    episode = Episode(path=path, metadata=metadata, recovery=raw.recovery, cut_short=raw.cut_short)
    streams = _stream_channels(path, raw, topic_map)
    for key in required:
        if key not in streams:
            found = _what_the_file_has(raw, topic_map, key) + (f"; {raw.recovery}" if raw.recovery else "")
            raise EpisodeFileError(path, f"missing required topic {topic_map.topic(key)} (stream '{key}'){found}")
    decoders = DecoderFactory()
    decode = {c.id: _decoder(path, decoders, raw.schemas[c.schema_id], c) for c in streams.values()}
    key_of = {c.id: key for key, c in streams.items()}
    collected: dict[str, list] = {key: [] for key in streams}
    for message in raw.messages:
        if message.channel_id not in key_of:
            continue
        try:
            decoded = decode[message.channel_id](message.data)
        except Exception as err:  # the decoder raises assorted errors on malformed CDR
            raise EpisodeFileError(path, f"malformed message on {raw.channels[message.channel_id].topic} at log "
                                         f"time {message.log_time} ns ({err})") from None
        collected[key_of[message.channel_id]].append((message, decoded))
    for key, items in collected.items():
        topic = topic_map.topic(key)
        try:
            _add_stream(episode, key, items, topic, topic_map)
        except AttributeError as err:  # a schema named like a contract type but defining other fields
            raise EpisodeFileError(path, f"messages on {topic} lack the fields of {STREAMS[key].types[0]} "
                                         f"({err})") from None
    return episode


def _metadata_message(path: Path, raw: _RawEpisode) -> dict:
    """The episode facts from the ``/episode/metadata`` message, for a file that lost its metadata record (as a
    conversion to a rosbag2 folder does); empty when it has neither."""
    topic = VIEWER_STREAMS["episode_metadata"].topic
    channels = {c.id: c for c in raw.channels.values() if c.topic == topic and c.schema_id in raw.schemas
                and raw.schemas[c.schema_id].name == "std_msgs/msg/String"}
    last = next((m for m in reversed(raw.messages) if m.channel_id in channels), None)
    if last is None:
        return {}
    channel = channels[last.channel_id]
    try:
        facts = json.loads(_decoder(path, DecoderFactory(), raw.schemas[channel.schema_id], channel)(last.data).data)
    except (ValueError, AttributeError) as err:
        raise EpisodeFileError(path, f"unreadable episode facts on {topic} ({err})") from None
    if not isinstance(facts, dict):
        raise EpisodeFileError(path, f"unreadable episode facts on {topic} (not a JSON object)")
    return {k: _json_or_str(v) if isinstance(v, str) else v for k, v in facts.items()}


def _stream_channels(path: Path, raw: _RawEpisode, topic_map: TopicMap) -> dict[str, Channel]:
    """The one channel of each contract stream that has messages; a second channel on its topic (another
    publisher or another type) is an error, never merged into the stream."""
    counts = Counter(m.channel_id for m in raw.messages)
    found: dict[str, list[Channel]] = {}
    for channel_id in sorted(counts):
        channel = raw.channels[channel_id]
        key = topic_map.key_for(channel.topic)
        if key is not None:  # other topics of a real bag are not part of the contract
            found.setdefault(key, []).append(channel)
    for key, channels in found.items():
        if len(channels) > 1:
            listed = " and ".join(f"channel {c.id} ({_schema_name(raw, c)}, {counts[c.id]} messages)"
                                  for c in channels)
            raise EpisodeFileError(path, f"{len(channels)} channels on {channels[0].topic} (stream '{key}'): "
                                         f"{listed}; a stream is read from one channel, never merged")
        channel, spec = channels[0], STREAMS[key]
        schema = raw.schemas.get(channel.schema_id)
        if schema is None or schema.name not in spec.types or schema.encoding != "ros2msg":
            mapped = f"; {topic_map.source} maps this topic to '{key}'" if topic_map.source != "default" else ""
            raise EpisodeFileError(path, f"unknown schema '{_schema_name(raw, channel)}' on topic {channel.topic} "
                                         f"(stream '{key}' takes {' or '.join(spec.types)}){mapped}")
    return {key: channels[0] for key, channels in found.items()}


def _schema_name(raw: _RawEpisode, channel: Channel) -> str:
    schema = raw.schemas.get(channel.schema_id)
    return schema.name if schema else "no schema"


def _what_the_file_has(raw: _RawEpisode, topic_map: TopicMap, key: str) -> str:
    """For a missing stream: its topic's channel without messages, or the unmapped topics of its type."""
    topic = topic_map.topic(key)
    if any(c.topic == topic for c in raw.channels.values()):
        return f"; the file's channel on {topic} holds no messages"
    carrying = {m.channel_id for m in raw.messages}
    mapped = set(topic_map.topics.values())
    offers = sorted({f"{_schema_name(raw, c)} on {c.topic}" for c in raw.channels.values()
                     if c.id in carrying and c.topic not in mapped and _schema_name(raw, c) in STREAMS[key].types})
    return f"; the file has {', '.join(offers)}" if offers else ""


def _decoder(path: Path, decoders: DecoderFactory, schema: Schema, channel: Channel):
    try:
        with contextlib.redirect_stderr(io.StringIO()):  # the ROS IDL parser also prints what it raises
            decode = decoders.decoder_for(channel.message_encoding, schema)
    except Exception as err:  # the schema parser raises assorted errors on a malformed definition
        raise EpisodeFileError(path, f"unreadable schema '{schema.name}' on {channel.topic} ({err})") from None
    if decode is None:
        raise EpisodeFileError(path, f"cannot decode '{channel.message_encoding}' messages on {channel.topic}")
    return decode


# ----------------------------------------------------------------------------- records

_RECORD_HEAD = 1 + 8  # opcode, length
_FOOTER_RECORD = _RECORD_HEAD + 8 + 8 + 4  # summary start, summary offset start, summary CRC
_SUMMARY_ONLY = {Opcode.FOOTER, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.STATISTICS,
                 Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET}
_IN_CHUNKS = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE}
_OPCODES = {int(op): op for op in Opcode}  # records of later MCAP versions have other opcodes, and are skipped


class _BadRecord(Exception):
    """A record that is whole but wrong; ``str`` is the problem."""


class _Fields:
    """The fields of one record, read up to its end and no further (mcap's record parsers read through this)."""

    def __init__(self, data: memoryview, start: int, end: int):
        self._data, self.count, self._end = data, start, end

    def read(self, n: int) -> bytes:
        if n < 0 or self.count + n > self._end:
            raise _BadRecord("a field runs past the end of the record")
        value = bytes(self._data[self.count:self.count + n])
        self.count += n
        return value

    def read1(self) -> int:
        return self.read(1)[0]

    def read2(self) -> int:
        return struct.unpack("<H", self.read(2))[0]

    def read4(self) -> int:
        return struct.unpack("<I", self.read(4))[0]

    def read8(self) -> int:
        return struct.unpack("<Q", self.read(8))[0]

    def read_prefixed_string(self) -> str:
        return self.read(self.read4()).decode()


def _record_name(opcode: int) -> str:
    return _OPCODES[opcode].name.lower().replace("_", " ") if opcode in _OPCODES else f"unknown (opcode 0x{opcode:02x})"


def _records(data: memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, offset, record end) of the records between ``start`` and ``end``, which must tile it."""
    pos = start
    while pos < end:
        if pos + _RECORD_HEAD > end:
            raise _BadRecord(f"a record at byte {pos} is cut off by the end of its section")
        record_end = pos + _RECORD_HEAD + int.from_bytes(data[pos + 1:pos + _RECORD_HEAD], "little")
        if record_end > end:
            raise _BadRecord(f"the {_record_name(data[pos])} record at byte {pos} runs past the end of its section")
        yield data[pos], pos, record_end
        pos = record_end


@dataclass(frozen=True)
class _Cut:
    """The record a truncated file ends in (opcode None: the file ends between two records)."""

    offset: int
    opcode: int | None = None
    have: int = 0  # bytes of the record in the file
    size: int | None = None  # bytes the whole record has; None when the file ends inside its opcode and length
    span_ns: tuple[int, int] | None = None  # a cut chunk's message log times, from its header


@dataclass
class _DataSection:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: dict | None = None
    chunk_offsets: list[int] = field(default_factory=list)
    end: int | None = None  # just past the data-end record; None when the file stops before it
    cut: _Cut | None = None


@dataclass
class _RawEpisode:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: dict
    recovery: str | None
    cut_short: bool


def _read_bag(path: Path) -> _RawEpisode:
    bag = read_bag(path)
    return _RawEpisode(bag.schemas, bag.channels, bag.messages, bag.metadata, recovery=None, cut_short=False)


def _read_records(path: Path) -> _RawEpisode:
    if path.is_dir():
        raise EpisodeFileError(path, "a directory that is not a rosbag2 bag (no metadata.yaml): an episode is a "
                                     ".mcap file or a bag folder")
    if not path.is_file():
        raise EpisodeFileError(path, "no such file or bag folder")
    if problem := bag_part_problem(path):
        raise EpisodeFileError(path, problem)
    data = memoryview(path.read_bytes())
    if not data:
        raise EpisodeFileError(path, "empty file (0 bytes)")
    if data[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise EpisodeFileError(path, "not an MCAP file (bad magic bytes)")
    footer_at = _footer_offset(data)
    try:
        section = _read_data_section(data, finished=footer_at is not None)
        whole = section.cut is None or section.cut.opcode == Opcode.DATA_END
        problem = _summary_problem(data, section, footer_at) if whole else None
    except _BadRecord as err:
        raise EpisodeFileError(path, f"corrupt MCAP: {err}") from None
    messages = section.messages
    if not whole and not messages:
        raise EpisodeFileError(path, f"truncated file with no complete chunk to recover "
                                     f"({_describe_cut(section.cut, None)})")
    recovery = _lossy_note(section) if not whole else None if problem is None else (
        f"{problem}; its data section was read whole, to its data-end record ({len(messages)} messages logged "
        f"over {_span_s(messages):.2f} s), so no message was lost")
    return _RawEpisode(section.schemas, section.channels, messages, section.metadata or {}, recovery, not whole)


def _footer_offset(data: memoryview) -> int | None:
    """Where the footer record of a file written to its end starts; None when the file stops short of one."""
    at = len(data) - len(MCAP_MAGIC) - _FOOTER_RECORD
    if at < len(MCAP_MAGIC) or data[-len(MCAP_MAGIC):] != MCAP_MAGIC or data[at] != Opcode.FOOTER:
        return None
    return at if int.from_bytes(data[at + 1:at + _RECORD_HEAD], "little") == _FOOTER_RECORD - _RECORD_HEAD else None


def _read_data_section(data: memoryview, finished: bool) -> _DataSection:
    """The data section's records up to its data-end record. A record running past the end of a file
    without footer is where it was cut; in a file with one, it is corruption."""
    section = _DataSection()
    pos = len(MCAP_MAGIC)
    while section.end is None:
        if pos + _RECORD_HEAD > len(data):
            if finished:
                raise _BadRecord(f"the data section runs into the end of the file at byte {pos}")
            section.cut = _Cut(pos, data[pos] if pos < len(data) else None, len(data) - pos)
            return section
        opcode = data[pos]
        end = pos + _RECORD_HEAD + int.from_bytes(data[pos + 1:pos + _RECORD_HEAD], "little")
        if end > len(data):
            if finished:
                raise _BadRecord(f"the {_record_name(opcode)} record at byte {pos} runs past the end of the file")
            section.cut = _Cut(pos, opcode, len(data) - pos, end - pos,
                               _cut_chunk_span(data, pos) if opcode == Opcode.CHUNK else None)
            return section
        if (opcode == Opcode.HEADER) != (pos == len(MCAP_MAGIC)):
            raise _BadRecord(f"the file must open with one header record (a {_record_name(opcode)} record "
                             f"at byte {pos})")
        try:
            _read_data_record(section, data, opcode, pos, end)
        except _BadRecord as err:
            raise _BadRecord(f"{_record_name(opcode)} record at byte {pos}: {err}") from None
        except UnicodeDecodeError:
            raise _BadRecord(f"{_record_name(opcode)} record at byte {pos}: a text field is not UTF-8") from None
        pos = end
    return section


def _read_data_record(section: _DataSection, data: memoryview, opcode: int, pos: int, end: int) -> None:
    fields = _Fields(data, pos + _RECORD_HEAD, end)
    if opcode == Opcode.HEADER:
        Header.read(fields)
    elif opcode in _IN_CHUNKS:
        _add_record(section, opcode, fields, end - pos - _RECORD_HEAD)
    elif opcode == Opcode.CHUNK:
        chunk_data = memoryview(_unpacked_chunk(Chunk.read(fields)))
        for inner, at, inner_end in _records(chunk_data, 0, len(chunk_data)):
            if inner in _IN_CHUNKS:
                _add_record(section, inner, _Fields(chunk_data, at + _RECORD_HEAD, inner_end),
                            inner_end - at - _RECORD_HEAD)
            elif inner in _OPCODES:
                raise _BadRecord(f"it holds a {_record_name(inner)} record")
        section.chunk_offsets.append(pos)
    elif opcode == Opcode.METADATA:
        record = Metadata.read(fields)
        if record.name == EPISODE_METADATA:
            if section.metadata is not None:
                raise _BadRecord("a second episode metadata record")
            section.metadata = {k: _json_or_str(v) for k, v in record.metadata.items()}
    elif opcode == Opcode.DATA_END:
        crc = DataEnd.read(fields).data_section_crc
        if crc and zlib.crc32(data[:pos]) != crc:
            raise _BadRecord("the data section fails its CRC check")
        section.end = end
    elif opcode in _SUMMARY_ONLY:
        raise _BadRecord("it belongs in the summary section, after the data-end record")
    # Message indexes, attachments and records of later MCAP versions hold nothing an episode needs.


def _add_record(section: _DataSection, opcode: int, fields: _Fields, length: int) -> None:
    if opcode == Opcode.SCHEMA:
        schema = Schema.read(fields)
        if schema.id == 0:
            raise _BadRecord("schema id 0 is reserved")
        _define(section.schemas, schema.id, schema, "schema")
    elif opcode == Opcode.CHANNEL:
        channel = Channel.read(fields)
        if channel.schema_id and channel.schema_id not in section.schemas:
            raise _BadRecord(f"channel {channel.id} refers to schema {channel.schema_id}, not defined before it")
        _define(section.channels, channel.id, channel, "channel")
    else:
        message = Message.read(fields, length)
        if message.channel_id not in section.channels:
            raise _BadRecord(f"a message on channel {message.channel_id}, not defined before it")
        section.messages.append(message)


def _define(table: dict, key: int, record, kind: str) -> None:
    if table.get(key, record) != record:
        raise _BadRecord(f"{kind} {key} is defined twice, differently")
    table[key] = record


def _unpacked_chunk(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed and checked against its size and CRC."""
    size = chunk.uncompressed_size
    try:
        if chunk.compression == "zstd":
            records = bytearray()
            for piece in zstandard.ZstdDecompressor().read_to_iter(chunk.data):
                records += piece
                if len(records) > size:
                    break
        elif chunk.compression == "lz4":
            records = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            records = chunk.data
        else:
            raise _BadRecord(f"unknown compression '{chunk.compression}'")
    except (zstandard.ZstdError, RuntimeError) as err:  # lz4 raises RuntimeError on damaged frames
        raise _BadRecord(f"its {chunk.compression} data do not decompress ({err})") from None
    if len(records) != size:
        raise _BadRecord(f"it decompresses to {'more than ' * (len(records) > size)}{len(records)} bytes, "
                         f"its header says {size}")
    if chunk.uncompressed_crc and zlib.crc32(records) != chunk.uncompressed_crc:
        raise _BadRecord("its records fail their CRC check")
    return bytes(records)


def _cut_chunk_span(data: memoryview, pos: int) -> tuple[int, int] | None:
    """A cut chunk's message log times, when the file still holds the header fields that say them."""
    times = data[pos + _RECORD_HEAD:pos + _RECORD_HEAD + 16]
    return struct.unpack("<QQ", times) if len(times) == 16 else None


def _summary_problem(data: memoryview, section: _DataSection, footer_at: int | None) -> str | None:
    """Why the summary section cannot vouch for the data section (None when it does); ``_BadRecord``
    when it contradicts it (a chunk removed, bytes inserted)."""
    if section.cut is not None:
        return "incomplete file: it ends inside its data-end record, after all of its data"
    if footer_at is None:
        if section.end == len(data):
            return "incomplete file: it stops after its data section, without summary and footer"
        return "incomplete file: its summary section is cut off (no footer)"
    footer = Footer.read(_Fields(data, footer_at + _RECORD_HEAD, footer_at + _FOOTER_RECORD))
    # The summary CRC covers the summary records and the footer up to the CRC itself.
    if footer.summary_crc and zlib.crc32(data[section.end:footer_at + _FOOTER_RECORD - 4]) != footer.summary_crc:
        return "damaged file: its summary section fails its CRC check"
    if (footer.summary_start or footer_at) != section.end:
        raise _BadRecord(f"the footer puts the summary section at byte {footer.summary_start or footer_at}, but the "
                         f"data section ends at byte {section.end}: bytes were removed from or added to the file")
    statistics, indexed = None, []
    for opcode, pos, end in _records(data, section.end, footer_at):
        fields = _Fields(data, pos + _RECORD_HEAD, end)
        try:
            if opcode == Opcode.STATISTICS:
                statistics = Statistics.read(fields)
            elif opcode == Opcode.CHUNK_INDEX:
                indexed.append(ChunkIndex.read(fields).chunk_start_offset)
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                record = (Schema if opcode == Opcode.SCHEMA else Channel).read(fields)
                known = section.schemas if opcode == Opcode.SCHEMA else section.channels
                if known.get(record.id, record) != record:
                    raise _BadRecord(f"{_record_name(opcode)} {record.id} differs from the data section's")
        except (_BadRecord, UnicodeDecodeError) as err:
            raise _BadRecord(f"summary {_record_name(opcode)} record at byte {pos}: {err}") from None
    if statistics is not None:
        counts = Counter(m.channel_id for m in section.messages)
        recorded = {k: v for k, v in statistics.channel_message_counts.items() if v}
        if (statistics.message_count, statistics.chunk_count, recorded) != (len(section.messages),
                                                                             len(section.chunk_offsets), counts):
            raise _BadRecord(f"the summary counts {statistics.message_count} messages in {statistics.chunk_count} "
                             f"chunks, but the data section holds {len(section.messages)} in "
                             f"{len(section.chunk_offsets)}: part of the data is missing or was altered")
    if indexed and sorted(indexed) != section.chunk_offsets:
        raise _BadRecord("the summary's chunk index does not match the chunks of the data section")
    return None


def _span_s(messages: list[Message]) -> float:
    return (max(m.log_time for m in messages) - min(m.log_time for m in messages)) / 1e9


def _describe_cut(cut: _Cut, start_ns: int | None) -> str:
    if cut.opcode is None:
        return f"the file ends at byte {cut.offset}"
    kind = "chunk" if cut.opcode == Opcode.CHUNK else f"{_record_name(cut.opcode)} record"
    if cut.size is None:
        return f"a {kind} cut off after {cut.have} bytes, inside its opcode and length"
    what = f"a {kind} cut off after {cut.have} of its {cut.size} bytes"
    if cut.span_ns is not None and start_ns is not None:
        first, last = ((t - start_ns) / 1e9 for t in cut.span_ns)
        what += f", holding messages logged {first:.2f}–{last:.2f} s"
    return what


def _lossy_note(section: _DataSection) -> str:
    messages, chunks = section.messages, len(section.chunk_offsets)
    start = min(m.log_time for m in messages)
    last = (max(m.log_time for m in messages) - start) / 1e9
    got = f"recovered {len(messages)} messages logged 0.00–{last:.2f} s"
    if chunks:
        got += f" from {chunks} whole chunk{'s' * (chunks > 1)}"
    cut = section.cut
    if cut.opcode is None:
        return (f"truncated file: {got}; {_describe_cut(cut, start)} without its data-end record, so whatever was "
                f"recorded after {last:.2f} s is lost")
    return f"truncated file: {got}; lost {_describe_cut(cut, start)}, and whatever was recorded after it"


def _json_or_str(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def _stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def _add_stream(episode: Episode, key: str, items: list, topic: str, topic_map: TopicMap) -> None:
    path = episode.path
    if key in LABEL_STREAMS or key in SCALAR_STREAMS:  # no header: stamped by log time
        stamps = np.array([m.log_time for m, _ in items], dtype=np.int64)
        _check_stamps(path, topic, stamps)
        if key in LABEL_STREAMS:
            episode.labels[key] = Labels(stamps, [_label(key, d.data) for _, d in items])
            return
        array = np.array([d.data for _, d in items], dtype=SCALAR_STREAMS[key])
    else:
        stamps = _header_stamps(path, topic, [d for _, d in items])
        if key.endswith("_image") or key.endswith("_depth"):
            episode.images[key] = _image_series(path, topic, stamps, [d for _, d in items])
            return
        array = np.array([_vectors(key, d) for _, d in items], dtype=np.float64)
    bad = ~np.isfinite(array).reshape(len(array), -1).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise EpisodeFileError(path, f"non-finite reading (NaN/inf) on {topic} at message {i} "
                                     f"(stamp {stamps[i] / 1e9:.6f} s)")
    episode.series[key] = Series(stamps, topic_map.to_contract(key, array))


def _header_stamps(path: Path, topic: str, msgs: list) -> np.ndarray:
    nanosec = np.array([int(d.header.stamp.nanosec) for d in msgs])
    if (nanosec >= 10**9).any():
        i = int(np.flatnonzero(nanosec >= 10**9)[0])
        raise EpisodeFileError(path, f"invalid header.stamp on {topic} at message {i} (nanosec {nanosec[i]} >= 10^9)")
    stamps = np.array([_stamp(d) for d in msgs], dtype=np.int64)
    _check_stamps(path, topic, stamps)
    return stamps


def _vectors(key: str, msg) -> tuple[float, ...]:
    """A numeric stream's message as its 3-vectors, one after the other."""
    if key == "wrench":
        force, torque = msg.wrench.force, msg.wrench.torque
        return force.x, force.y, force.z, torque.x, torque.y, torque.z
    if key in ("tcp_pose", "target_pose", "plug_in_hand"):
        return msg.pose.position.x, msg.pose.position.y, msg.pose.position.z
    return msg.vector.x, msg.vector.y, msg.vector.z  # action, grasp_slip


def _label(key: str, data) -> str:
    """A label as the project spells it: a Bool outcome is ``success`` or ``failure``."""
    if key == "outcome" and isinstance(data, bool):
        return "success" if data else "failure"
    return str(data)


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
