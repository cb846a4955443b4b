"""Crash-safe writing of one episode as a ROS 2 MCAP file.

The file is written under ``<name>.partial`` and renamed into place by ``finish``. The writer closes
an MCAP chunk and flushes (fsync) whenever the message stamps have advanced ``flush_interval_s`` of
sim time since the last flush, so a killed recorder leaves a ``.partial`` file whose complete chunks
the reader can recover, losing at most that much sim time. Flushing follows the stamps, never the
wall clock, so the same episode gives the same bytes however busy the machine is.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from mcap.writer import CompressionType, Writer

from cdp_data import ros2
from cdp_data.topics import WRITTEN_STREAMS

PARTIAL_SUFFIX = ".partial"
EPISODE_METADATA = "contactdp.episode"
FORMAT_VERSION = "1"


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL_SUFFIX)


def metadata_strings(values: dict) -> dict[str, str]:
    """A metadata record's values as MCAP holds them: strings as they are, anything else as JSON."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


class EpisodeWriter:
    def __init__(self, path: str | Path, flush_interval_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = partial_path(self.path)
        self._file = self._partial.open("wb")
        self._writer = Writer(self._file, chunk_size=512 * 1024, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile="ros2", library=f"contactdp/{FORMAT_VERSION}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._flush_interval_ns = int(round(flush_interval_s * 1e9))
        self._last_flush_ns: int | None = None  # where the interval counts from: the first stamp, then each flush's
        self.message_count = 0

    def _channel(self, key: str, msgtype: str) -> int:
        if key not in self._channels:
            if msgtype not in self._schemas:
                self._schemas[msgtype] = self._writer.register_schema(
                    msgtype, "ros2msg", ros2.schema_text(msgtype).encode())
            self._channels[key] = self._writer.register_channel(
                WRITTEN_STREAMS[key].topic, "cdr", self._schemas[msgtype],
                metadata={"offered_qos_profiles": ros2.OFFERED_QOS_PROFILES})
        return self._channels[key]

    def write(self, key: str, message, stamp_ns: int) -> None:
        """Write a stream's message (``cdp_data.topics.WRITTEN_STREAMS``); log and publish time are its stamp (sim
        time)."""
        msgtype = message.__msgtype__
        if msgtype not in WRITTEN_STREAMS[key].types:
            raise ValueError(f"stream '{key}' takes {WRITTEN_STREAMS[key].types}, not {msgtype}")
        self._writer.add_message(self._channel(key, msgtype), log_time=stamp_ns, publish_time=stamp_ns,
                                 data=ros2.serialize(message), sequence=self.message_count)
        self.message_count += 1
        if self._last_flush_ns is None:
            self._last_flush_ns = stamp_ns
        if stamp_ns - self._last_flush_ns >= self._flush_interval_ns:
            self.flush()
            self._last_flush_ns = stamp_ns

    def flush(self) -> None:
        self._writer.flush()
        os.fsync(self._file.fileno())

    def add_metadata(self, name: str, values: dict) -> None:
        """MCAP metadata holds strings: non-string values are stored as JSON (``metadata_strings``)."""
        self._writer.add_metadata(name, metadata_strings(values))

    def finish(self) -> Path:
        """Write the summary, then move the file to its final name."""
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._partial, self.path)
        return self.path

    def abort(self) -> None:
        """Close without finishing: the ``.partial`` file stays, clearly marked as incomplete."""
        if not self._file.closed:
            self._writer.flush()
            self._file.close()
