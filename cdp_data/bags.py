"""rosbag2 bags: a bag folder (``metadata.yaml`` and its storage files) is one episode.

What a path names (``episode_paths``): a bag folder is one episode, and so is a bare ``.mcap`` file;
any other directory holds the ``.mcap`` files and the bag folders directly inside it (a run, or a
folder of bags). Bag folders are read by rosbags (``metadata.yaml``, split files, zstd file or
message compression, mcap or sqlite3 storage) into the records the episode reader checks and decodes
as it does a bare file's. A bare ``.mcap`` is read by ``cdp_data.mcap_reader`` itself, which recovers
what a truncated file still holds; a file that is only part of a bag (one of its split files, or one
whose messages are compressed) is refused with the folder to read instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Message, Schema
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader

from cdp_data import ros2
from cdp_data.errors import EpisodeFileError

BAG_METADATA = "metadata.yaml"
_SCHEMA_ENCODINGS = {MessageDefinitionFormat.MSG: "ros2msg", MessageDefinitionFormat.IDL: "ros2idl"}


def is_bag(path: Path) -> bool:
    """Whether ``path`` is a rosbag2 bag folder."""
    return path.is_dir() and (path / BAG_METADATA).is_file()


def episode_paths(path: Path) -> list[Path]:
    """The episodes ``path`` names: itself for a bag folder or a file; for any other directory, the
    ``.mcap`` files and bag folders directly inside it, by name."""
    if not path.is_dir() or is_bag(path):
        return [path]
    return sorted(p for p in path.iterdir() if (p.suffix == ".mcap" and p.is_file()) or is_bag(p))


@dataclass
class BagRecords:
    """A bag's schemas, channels and messages as MCAP records (one channel per rosbag2 connection, messages
    decompressed, in file order), and its ``custom_data`` as episode metadata."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)


def read_bag(path: Path) -> BagRecords:
    """Every message of the bag folder ``path``; ``EpisodeFileError`` when rosbags cannot read it."""
    records = BagRecords()
    try:
        with Reader(path) as reader:
            schema_of: dict[str, int] = {}
            for connection in reader.connections:
                if connection.msgtype not in schema_of:
                    schema_of[connection.msgtype] = len(schema_of) + 1
                    records.schemas[schema_of[connection.msgtype]] = _schema(schema_of[connection.msgtype],
                                                                              connection)
                records.channels[connection.id] = Channel(connection.id, connection.topic, "cdr", {},
                                                          schema_of[connection.msgtype])
            for sequence, (connection, log_time, data) in enumerate(reader.messages()):
                records.messages.append(Message(connection.id, log_time, bytes(data), log_time, sequence))
            custom = reader.storage.metadata.custom or {}
    except Exception as err:  # rosbags raises assorted errors on damaged metadata, storage files or compression
        raise EpisodeFileError(path, f"unreadable rosbag2 bag ({type(err).__name__}: {err})") from None
    records.metadata = {str(k): _json_or_str(str(v)) for k, v in custom.items()}
    return records


def _schema(schema_id: int, connection) -> Schema:
    """The connection's own message definition; the standard one where the bag stores none (sqlite3 bags of
    older ROS 2 releases), and no schema for a type the standard set lacks."""
    definition = connection.msgdef
    if definition.format in _SCHEMA_ENCODINGS:
        return Schema(schema_id, definition.data.encode(), _SCHEMA_ENCODINGS[definition.format], connection.msgtype)
    try:
        return Schema(schema_id, ros2.schema_text(connection.msgtype).encode(), "ros2msg", connection.msgtype)
    except Exception:  # rosbags' TypesysError: a type outside the standard set
        return Schema(schema_id, b"", "", connection.msgtype)


def bag_part_problem(path: Path) -> str | None:
    """Why the ``.mcap`` file ``path`` cannot be read on its own as an episode: it is one of the split files
    of the bag folder it sits in, or that bag compresses its messages. None for a bare file, a bag's only
    file, and a file whose folder rosbags cannot open (a crashed recording: its pieces are read as they are)."""
    folder = path.parent
    if not is_bag(folder):
        return None
    try:
        with Reader(folder) as reader:
            files = [storage.path.name for storage in reader.storage.storages]
            compression = reader.compression_mode
    except Exception:  # rosbags raises assorted errors on a damaged bag
        return None
    if path.name not in files:
        return None
    if len(files) > 1:
        return (f"one of the {len(files)} split files of the rosbag2 bag {folder} (see its {BAG_METADATA}): give "
                "the bag folder, which is one episode")
    if compression == "message":
        return (f"its messages are zstd-compressed (compression_mode: message in {folder / BAG_METADATA}): give the "
                "bag folder, which is one episode")
    return None


def _json_or_str(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value
