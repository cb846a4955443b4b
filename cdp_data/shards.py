"""Training shards: episodes as Parquet rows at a fixed policy rate, plus a dataset manifest.

Layout of a dataset directory::

    manifest.json                  schema version, rate, features, normalization stats, episode table
    data/shard-00000.parquet       one file per `cdp-segment` run that added episodes; a row group per episode
    labels/episode-000000.parquet  an episode's phase labels, named by its episode index (a sidecar: the raw
                                   MCAP is never rewritten); datasets made before keep ``labels/<stem>.parquet``

Columns follow LeRobot's naming. Images are stored encoded: the wrist camera as the JPEG recorded
in the episode (not re-encoded), tactile pads as PNG (lossless, because the policy subtracts the
first frame), each a plain binary column that 🤗 datasets reads as an ``Image()`` feature once cast
(``cast_column(name, Image())``). Vectors are fixed-size lists of float32. ``task_index`` numbers the
manifest's ``tasks`` (one per connector, its text as the LeRobot export's), beside ``connector``.
``privileged.plug_in_hand`` is the simulator's ground truth of where the plug tip sits in the gripper
(a training target, never a policy input);
it is NaN for episodes that do not record it, such as real robots' bags. A bag without an action
topic gets the increments of consecutive target (else TCP) poses as actions, and one without target
poses its TCP as the state's target (``action_source``; cdp-segment says so). Adding episodes writes new
files only, never one the manifest lists; the manifest is replaced atomically last, so an interrupted
run leaves the previous dataset as it was. An episode whose images differ in size from the
dataset's is refused (``IncompatibleEpisode``), and so is a directory that is not a dataset.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cdp_data.errors import DatasetError, IncompatibleEpisode
from cdp_data.mcap_reader import Episode, SynchronizedSteps
from cdp_data.segment import Segmentation
from cdp_sim.lerobot_env import task_description
from cdp_sim.sensors import TACTILE_FINGERS

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
WRIST = "observation.images.wrist"
TACTILE = tuple(f"observation.images.tactile_{finger}" for finger in TACTILE_FINGERS)
VECTOR_FEATURES = {"observation.wrench": 6, "observation.state": 6, "action": 3}
PLUG_IN_HAND = "privileged.plug_in_hand"
IMAGE_SOURCES = {WRIST: ("wrist_image", "jpeg"),
                 **{f"observation.images.tactile_{f}": (f"tactile_{f}_image", "png") for f in TACTILE_FINGERS}}
ROW_GROUP_ROWS = 256


def vector_features(plug_in_hand: bool) -> dict[str, int]:
    """The fixed-size float columns (name -> size) of a dataset with or without the in-hand ground truth."""
    return {**VECTOR_FEATURES, PLUG_IN_HAND: 3} if plug_in_hand else VECTOR_FEATURES


def arrow_schema(image_features: list[str], plug_in_hand: bool = True, task_index: bool = True) -> pa.Schema:
    fields = [pa.field(name, pa.binary()) for name in image_features]
    fields += [pa.field(name, pa.list_(pa.float32(), n)) for name, n in vector_features(plug_in_hand).items()]
    fields += [pa.field("timestamp", pa.float32()), pa.field("frame_index", pa.int64()),
               pa.field("episode_index", pa.int64()), pa.field("index", pa.int64()),
               pa.field("phase", pa.dictionary(pa.int32(), pa.string())),
               pa.field("connector", pa.dictionary(pa.int32(), pa.string()))]
    fields += [pa.field("task_index", pa.int64())] if task_index else []
    return pa.schema(fields, metadata={"contactdp.schema_version": str(SCHEMA_VERSION)})


def _encoded_frames(episode: Episode, steps: SynchronizedSteps, key: str, fmt: str) -> list[bytes]:
    images = episode.images[key]
    out = []
    for i in steps.index[key]:
        if images.encodings[i] == fmt:
            out.append(images.payloads[i])
        else:
            ext = ".jpg" if fmt == "jpeg" else ".png"
            out.append(cv2.imencode(ext, cv2.cvtColor(images.frame(i), cv2.COLOR_RGB2BGR))[1].tobytes())
    return out


ACTION_SOURCES = ("action", "target_pose", "tcp_pose")


def action_source(episode: Episode) -> str:
    """Where an episode's actions come from: its action stream; in a bag without one, the increments of
    consecutive virtual targets, else of consecutive measured TCP poses (what the arm did, not what it was told)."""
    return next(key for key in ACTION_SOURCES if key in episode.series)


def _actions(episode: Episode, steps: SynchronizedSteps) -> np.ndarray:
    """The increment commanded at each step; zero after the last command (the final observation)."""
    times = steps.times_ns
    source = action_source(episode)
    if source == "action":
        action = episode.series["action"]
        values = steps.values("action").copy()
        values[times < action.stamps_ns[0]] = 0.0
        period = np.median(np.diff(times)) if len(times) > 1 else 0
        values[times > action.stamps_ns[-1] + period / 2] = 0.0
        return values
    poses = steps.values(source)
    return np.vstack([np.diff(poses, axis=0), np.zeros((1, 3))])


def episode_columns(episode: Episode, seg: Segmentation, image_features: list[str]) -> dict[str, list | np.ndarray]:
    """One row per synchronized step of a segmented episode (without the dataset-wide indices)."""
    steps = seg.steps
    tcp = steps.values("tcp_pose")
    target = steps.values("target_pose") if "target_pose" in episode.series else tcp
    columns: dict = {name: _encoded_frames(episode, steps, *IMAGE_SOURCES[name]) for name in image_features}
    columns["observation.wrench"] = steps.values("wrench").astype(np.float32)
    columns["observation.state"] = np.hstack([tcp, target]).astype(np.float32)
    columns["action"] = _actions(episode, steps).astype(np.float32)
    columns[PLUG_IN_HAND] = (steps.values("plug_in_hand") if "plug_in_hand" in episode.series
                             else np.full((len(steps), 3), np.nan)).astype(np.float32)
    columns["timestamp"] = ((seg.times_ns - seg.times_ns[0]) / 1e9).astype(np.float32)
    columns["frame_index"] = np.arange(len(seg.times_ns), dtype=np.int64)
    columns["phase"] = seg.phases
    return columns


def episode_task(episode: Episode, connector: str) -> str:
    """The task text of an episode (``cdp_sim.lerobot_env.task_description``): its connector's display name, from
    the spec the episode recorded, else the shipped connector's, else the connector's name."""
    spec = episode.metadata.get("connector_spec")
    return task_description(spec["display_name"] if isinstance(spec, dict) and "display_name" in spec else connector)


def _table(columns: dict, schema: pa.Schema, episode_index: int, first_index: int, connector: str,
           task_index: int) -> pa.Table:
    n = len(columns["frame_index"])
    arrays = []
    for f in schema:
        name = f.name
        if isinstance(f.type, pa.FixedSizeListType):
            flat = pa.array(np.asarray(columns[name], dtype=np.float32).ravel(), pa.float32())
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, f.type.list_size))
        elif name == "episode_index":
            arrays.append(pa.array(np.full(n, episode_index, dtype=np.int64)))
        elif name == "index":
            arrays.append(pa.array(np.arange(first_index, first_index + n, dtype=np.int64)))
        elif name == "connector":
            arrays.append(pa.array([connector] * n).dictionary_encode())
        elif name == "task_index":
            arrays.append(pa.array(np.full(n, task_index, dtype=np.int64)))
        elif name == "phase":
            arrays.append(pa.array(columns["phase"]).dictionary_encode())
        else:
            arrays.append(pa.array(columns[name], f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


@dataclass
class RunningStats:
    """Per-dimension min/max/mean/std that can be merged across incremental runs."""

    count: int
    total: np.ndarray
    total_sq: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray

    @classmethod
    def of(cls, values: np.ndarray) -> RunningStats:
        v = np.asarray(values, dtype=np.float64)
        return cls(len(v), v.sum(0), (v**2).sum(0), v.min(0), v.max(0))

    def merged(self, other: RunningStats) -> RunningStats:
        return RunningStats(self.count + other.count, self.total + other.total, self.total_sq + other.total_sq,
                            np.minimum(self.minimum, other.minimum), np.maximum(self.maximum, other.maximum))

    def as_dict(self) -> dict:
        mean = self.total / self.count
        std = np.sqrt(np.maximum(self.total_sq / self.count - mean**2, 0.0))
        return {"min": self.minimum.tolist(), "max": self.maximum.tolist(), "mean": mean.tolist(),
                "std": std.tolist(), "count": self.count, "sum": self.total.tolist(), "sum_sq": self.total_sq.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> RunningStats:
        return cls(int(d["count"]), np.array(d["sum"]), np.array(d["sum_sq"]), np.array(d["min"]), np.array(d["max"]))


def load_manifest(root: Path) -> dict | None:
    path = root / MANIFEST
    return json.loads(path.read_text()) if path.is_file() else None


def image_shape(episode: Episode, feature: str) -> list[int]:
    """The (height, width, channels) an image feature of ``episode`` has in a dataset (always colour)."""
    width, height = episode.images[IMAGE_SOURCES[feature][0]].sizes[0]
    return [height, width, 3]


def shape_mismatch(episode: Episode, shapes: dict[str, list[int]]) -> str | None:
    """Why ``episode``'s images do not fit a dataset whose image features have ``shapes``, or None."""
    for feature, expected in shapes.items():
        shape = image_shape(episode, feature)
        if shape != list(expected):
            return (f"{feature} is {'x'.join(map(str, shape))} (height x width x channels), "
                    f"the dataset's is {'x'.join(map(str, expected))}")
    return None


def _read_manifest(root: Path) -> dict | None:
    try:
        manifest = load_manifest(root)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(root / MANIFEST, f"unreadable ({err})") from None
    if manifest is not None and not (isinstance(manifest, dict) and {"schema_version", "rate_hz", "features",
                                                                     "stats", "episodes", "shards"} <= manifest.keys()):
        raise DatasetError(root / MANIFEST, "not a cdp-segment manifest (missing its tables)")
    return manifest


def _holds_only_an_interrupted_first_run(root: Path) -> bool:
    """Whether ``root`` holds nothing but the shards and labels of a first run killed before its manifest."""
    for path in root.rglob("*"):
        parts = path.relative_to(root).parts
        if parts in (("data",), ("labels",)) and path.is_dir():
            continue
        if len(parts) == 2 and parts[0] in ("data", "labels") and path.suffix in (".parquet", ".tmp"):
            continue
        if parts != (f".{MANIFEST}.tmp",):
            return False
    return True


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


class ShardWriter:
    """Adds segmented episodes to a dataset directory: one new shard per run, then a new manifest."""

    def __init__(self, root: str | Path, rate_hz: float, image_features: list[str]):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(self.root, "not a directory")
        existing = _read_manifest(self.root)
        if existing is None and self.root.is_dir() and not _holds_only_an_interrupted_first_run(self.root):
            raise DatasetError(self.root, "not empty and not a cdp-segment dataset (no manifest.json); "
                                          "refusing to write into it: choose a new or empty directory")
        self.manifest = existing or {
            "schema_version": SCHEMA_VERSION, "rate_hz": rate_hz, "features": {}, "stats": {},
            "episodes": [], "shards": []}
        if self.manifest["schema_version"] != SCHEMA_VERSION:
            raise DatasetError(self.root / MANIFEST, f"schema version {self.manifest['schema_version']}, "
                                                     f"this cdp-segment writes {SCHEMA_VERSION}")
        if abs(self.manifest["rate_hz"] - rate_hz) > 1e-9:
            raise DatasetError(self.root / MANIFEST, f"dataset rate is {self.manifest['rate_hz']} Hz, not {rate_hz} Hz")
        known = [f for f in self.manifest["features"] if f.startswith("observation.images.")]
        self.image_features = known or image_features
        # Set by the dataset, or else by the first episode added; every later episode must match.
        self.image_shapes = {f: self.manifest["features"][f]["shape"] for f in known
                             if "shape" in self.manifest["features"][f]}
        # A dataset made before the column existed keeps its schema.
        self.plug_in_hand = existing is None or PLUG_IN_HAND in existing["features"]
        self.task_index = existing is None or "task_index" in existing["features"]
        self.schema = arrow_schema(self.image_features, self.plug_in_hand, self.task_index)
        self._tasks = {t["task"]: t for t in self.manifest.get("tasks", [])}
        self._sources = {e["source"] for e in self.manifest["episodes"]}
        self._tables: list[pa.Table] = []
        self._new_episodes: list[dict] = []
        self._labels: dict[str, pa.Table] = {}
        self._stats = {k: RunningStats.from_dict(v) for k, v in self.manifest["stats"].items()}
        self._next_episode = len(self.manifest["episodes"])
        self._next_row = sum(e["length"] for e in self.manifest["episodes"])
        shard_no = len(self.manifest["shards"])
        self.shard_name = f"data/shard-{shard_no:05d}.parquet"

    def has_source(self, source: str) -> bool:
        return source in self._sources

    def missing_images(self, episode: Episode) -> list[str]:
        return [IMAGE_SOURCES[f][0] for f in self.image_features if IMAGE_SOURCES[f][0] not in episode.images]

    def add(self, episode: Episode, seg: Segmentation, source: str) -> dict:
        """Take a segmented episode into the next commit; ``IncompatibleEpisode`` if it does not fit."""
        if missing := self.missing_images(episode):
            raise IncompatibleEpisode(f"no {missing[0]} stream, which the dataset has")
        shapes = {f: self.image_shapes.get(f) or image_shape(episode, f) for f in self.image_features}
        if mismatch := shape_mismatch(episode, shapes):
            raise IncompatibleEpisode(mismatch)
        columns = episode_columns(episode, seg, self.image_features)
        connector = seg.facts["connector"]
        text = episode_task(episode, connector)
        task = self._tasks.setdefault(text, {"task_index": len(self._tasks), "task": text, "connector": connector})
        table = _table(columns, self.schema, self._next_episode, self._next_row, connector, task["task_index"])
        n = table.num_rows
        for name in VECTOR_FEATURES:
            stats = RunningStats.of(columns[name])
            self._stats[name] = self._stats[name].merged(stats) if name in self._stats else stats
        phases = {}
        for phase, t in zip(seg.phases, columns["timestamp"], strict=True):
            span = phases.setdefault(phase, [float(t), float(t)])
            span[1] = float(t)
        label_name = f"labels/episode-{self._next_episode:06d}.parquet"
        row = {"episode_index": self._next_episode, "connector": connector, "task_index": task["task_index"],
               "outcome": seg.facts["outcome"],
               "termination_reason": seg.facts["termination_reason"], "duration_s": seg.facts["duration_s"],
               "fz_mean_n": seg.facts["fz_mean_n"], "fz_max_n": seg.facts["fz_max_n"], "phases": phases,
               "row_from": self._next_row, "row_to": self._next_row + n, "length": n, "shard": self.shard_name,
               "labels": label_name, "source": source}
        self._tables.append(table)
        self._labels[label_name] = pa.table({"timestamp": columns["timestamp"],
                                             "phase": pa.array(seg.phases).dictionary_encode()})
        self._new_episodes.append(row)
        self.image_shapes = shapes
        self._sources.add(source)
        self._next_episode += 1
        self._next_row += n
        return row

    def _committed_files(self) -> set[str]:
        return {*self.manifest["shards"], *(e["labels"] for e in self.manifest["episodes"])}

    def commit(self) -> None:
        """Write the shard and labels under temporary names, rename them, then replace the manifest."""
        if not self._tables:
            return
        if clash := sorted({self.shard_name, *self._labels} & self._committed_files()):
            raise DatasetError(self.root / clash[0], "already part of the dataset; not overwritten")
        (self.root / "data").mkdir(parents=True, exist_ok=True)
        (self.root / "labels").mkdir(parents=True, exist_ok=True)

        def write_shard(tmp: Path) -> None:
            with pq.ParquetWriter(tmp, self.schema, compression="zstd", write_page_checksum=True) as writer:
                for table in self._tables:  # a row group per episode (split when long)
                    writer.write_table(table, row_group_size=ROW_GROUP_ROWS)

        _atomic_write(self.root / self.shard_name, write_shard)
        for name, table in self._labels.items():
            _atomic_write(self.root / name, lambda tmp, t=table: pq.write_table(t, tmp, compression="zstd",
                                                                             write_page_checksum=True))
        manifest = dict(self.manifest)
        manifest["features"] = {
            **{name: {"dtype": "image", "encoding": IMAGE_SOURCES[name][1], "shape": self.image_shapes[name]}
               for name in self.image_features},
            **{name: {"dtype": "float32", "shape": [n]} for name, n in vector_features(self.plug_in_hand).items()},
            "timestamp": {"dtype": "float32", "shape": [1]}, "phase": {"dtype": "string"},
            "connector": {"dtype": "string"}, **({"task_index": {"dtype": "int64"}} if self.task_index else {})}
        if self.task_index:
            manifest["tasks"] = list(self._tasks.values())
        manifest["stats"] = {k: v.as_dict() for k, v in self._stats.items()}
        manifest["episodes"] = manifest["episodes"] + self._new_episodes
        manifest["shards"] = manifest["shards"] + [self.shard_name]
        _atomic_write(self.root / MANIFEST, lambda tmp: tmp.write_text(json.dumps(manifest, indent=1)))
        self.manifest = manifest
        self._tables, self._new_episodes, self._labels = [], [], {}
