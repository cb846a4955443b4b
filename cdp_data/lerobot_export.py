"""Export segmented episodes as a LeRobot v3.0 dataset, so LeRobot users can train on our data without edits.

Mapping (LeRobot policies read ``observation.state`` and same-size ``observation.images.*``):

- ``observation.state`` (12): TCP position (3), virtual target (3), wrist wrench (6: Fx Fy Fz Tx Ty Tz), named
  as the env's LeRobot layout names them (``cdp_sim.lerobot_env.STATE_NAMES``);
- ``observation.images.wrist``: the wrist camera;
- ``observation.images.tactile_left`` / ``_right``: the GelSight pads, resized to the wrist image's size
  (raw, not first-frame-subtracted: a LeRobot policy would subtract ``frame 0`` itself);
- ``action`` (3): the (dx, dy, dz) increment to the virtual target, metres;
- ``phase_index``: the segmented phase, an index into the feature's ``categories`` (``PHASE_NAMES``);
- one task per connector: its display name in a sentence (``cdp_sim.lerobot_env.task_description``), the
  connector's name beside it in ``meta/tasks.parquet``.

Images are VP9 MP4 videos (one per camera and export run; PyAV and any FFmpeg decode VP9, and browsers play it), or,
with ``video=False``, images stored in the data Parquet as a datasets ``Image()`` feature, which LeRobot reads with no
video decoder at all. ``fps`` is an integer, as LeRobot types it. The episodes table carries each episode's
statistics (``stats/<feature>/<min|max|mean|std|count|q01…q99>``) and ``meta/stats.json`` is their count-weighted
aggregate, as LeRobot computes both.

A dataset we wrote carries ``"contactdp"`` in ``meta/info.json`` (its sources and image sizes). An export
into it adds episodes as new data, video and episode-metadata files (LeRobot v3 reads every file of
each folder), keeping the old files as they are; ``replace=True`` starts it afresh instead. Anything
else in a non-empty directory is refused. The new dataset is built in a uniquely named sibling
directory (the old one's files hard-linked into it) and swapped with the old one in one rename, so an
interrupted export leaves the old dataset as it was. Where the system has no such rename, the old
dataset is first moved aside to ``.<name>.*.previous``: the next export points to it if a kill came between.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from cdp_data.errors import DatasetError, IncompatibleEpisode
from cdp_data.mcap_reader import Episode
from cdp_data.segment import PHASE_NAMES, Segmentation
from cdp_data.shards import IMAGE_SOURCES, episode_columns, image_shape, shape_mismatch
from cdp_sim.lerobot_env import STATE_NAMES, task_description

CODEBASE_VERSION = "v3.0"
MARKER = "contactdp"
INFO_FILE = "meta/info.json"
STATS_FILE = "meta/stats.json"
TASKS_FILE = "meta/tasks.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000
ROBOT_TYPE = "contactdp_sim"
DATASET_DIRS = ("data", "videos", "meta")
VIDEO_CODEC = ("vp09", "vp9")  # OpenCV's fourcc, and the codec's name as FFmpeg (and info.json) call it
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # LeRobot's DEFAULT_FEATURES


def _decode(payload: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)  # BGR, as VideoWriter wants


def _our_info(root: Path) -> dict | None:
    """``meta/info.json`` of a LeRobot dataset we wrote at ``root`` (exports from before the marker are
    known by their robot type); None for a missing or empty directory."""
    if root.exists() and not root.is_dir():
        raise DatasetError(root, "not a directory")
    if not root.exists() or not any(root.iterdir()):
        return None
    try:
        info = json.loads((root / INFO_FILE).read_text())
    except FileNotFoundError:
        info = None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(root / INFO_FILE, f"unreadable ({err})") from None
    if not (isinstance(info, dict) and (MARKER in info or info.get("robot_type") == ROBOT_TYPE)):
        raise DatasetError(root, "not empty and not a LeRobot dataset written by cdp-segment; refusing to write "
                                 "into it: choose a new or empty directory")
    return info


def _next_file(episodes: list[dict], prefix: str) -> tuple[int, int]:
    """(chunk, file) index of the first file after those that ``episodes`` use under ``prefix``."""
    if not episodes:
        return 0, 0
    used = max(e[f"{prefix}/chunk_index"] * CHUNKS_SIZE + e[f"{prefix}/file_index"] for e in episodes)
    return divmod(int(used) + 1, CHUNKS_SIZE)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories in one step (Linux renameat2 RENAME_EXCHANGE); False where the system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError, TypeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.is_symlink():
        os.symlink(os.readlink(src), dst)
        return
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def vector_stats(values: np.ndarray) -> dict:
    """LeRobot's statistics of a feature over frames (rows): per dimension, and its frame count."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
    stats |= {name: np.quantile(v, q, axis=0) for name, q in QUANTILES.items()}
    return {**{k: s.tolist() for k, s in stats.items()}, "count": [len(v)]}


def image_stats(frames_rgb: np.ndarray) -> dict:
    """LeRobot's statistics of an image feature: per channel over every pixel, in [0, 1], shaped (3, 1, 1);
    ``count`` is the number of frames. Quantiles are exact on the 8-bit values."""
    pixels = frames_rgb.reshape(-1, 3)
    hist = np.stack([np.bincount(pixels[:, c], minlength=256) for c in range(3)]).astype(np.float64)
    levels = np.arange(256) / 255.0
    mean = hist @ levels / len(pixels)
    std = np.sqrt(np.maximum(hist @ levels**2 / len(pixels) - mean**2, 0.0))
    cdf = np.cumsum(hist, axis=1) / len(pixels)
    stats = {"min": pixels.min(0) / 255.0, "max": pixels.max(0) / 255.0, "mean": mean, "std": std}
    stats |= {name: np.argmax(cdf >= q - 1e-12, axis=1) / 255.0 for name, q in QUANTILES.items()}
    as_chw = lambda a: [[[float(x)]] for x in a]  # noqa: E731
    return {**{k: as_chw(s) for k, s in stats.items()}, "count": [len(frames_rgb)]}


def aggregate_stats(per_episode: list[dict]) -> dict:
    """A feature's dataset statistics from its episodes': LeRobot's count-weighted aggregate (quantiles too)."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    total = counts.sum()
    stacked = {k: np.array([s[k] for s in per_episode], dtype=np.float64) for k in per_episode[0] if k != "count"}
    weights = counts.reshape(-1, *[1] * (stacked["mean"].ndim - 1))
    mean = (stacked["mean"] * weights).sum(0) / total
    variance = ((stacked["std"] ** 2 + (stacked["mean"] - mean) ** 2) * weights).sum(0) / total
    out = {"min": stacked["min"].min(0), "max": stacked["max"].max(0), "mean": mean, "std": np.sqrt(variance)}
    out |= {k: (stacked[k] * weights).sum(0) / total for k in QUANTILES if k in stacked}
    return {**{k: v.tolist() for k, v in out.items()}, "count": [int(total)]}


def hf_features(features: dict) -> dict:
    """The datasets ``Features`` (as ``to_dict`` writes them) of a LeRobot feature table's Parquet columns, as
    LeRobot's ``get_hf_features_from_features`` makes them."""
    out = {}
    for name, feature in features.items():
        if feature["dtype"] == "video":
            continue
        if feature["dtype"] == "image":
            out[name] = {"_type": "Image"}
        elif feature["shape"] == [1]:
            out[name] = {"dtype": feature["dtype"], "_type": "Value"}
        else:
            out[name] = {"feature": {"dtype": feature["dtype"], "_type": "Value"}, "length": feature["shape"][0],
                         "_type": "List"}
    return out


def _arrow_type(feature: dict) -> pa.DataType:
    if feature["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    return scalar if feature["shape"] == [1] else pa.list_(scalar, feature["shape"][0])


def _png(bgr: np.ndarray) -> bytes:
    return cv2.imencode(".png", bgr)[1].tobytes()


class LeRobotWriter:
    def __init__(self, root: str | Path, rate_hz: float, image_features: list[str], replace: bool = False,
                 video: bool = True):
        self.root = Path(root)
        if rate_hz <= 0 or abs(rate_hz - round(rate_hz)) > 1e-9:
            raise DatasetError(self.root, f"a LeRobot dataset has a whole number of frames per second, not "
                                          f"{rate_hz:g}: choose another --rate")
        self.fps = int(round(rate_hz))
        self.replace = replace
        self.video = video
        target = self.root.resolve()
        if not target.exists() and (left := sorted(target.parent.glob(f".{target.name}.*.previous"))):
            raise DatasetError(self.root, f"missing, and an interrupted export left the previous dataset in "
                                          f"{left[0]}: move it back to {self.root} (or delete it) first")
        info = _our_info(self.root)
        self._base = None if replace else info
        self.image_features = image_features
        self._sources, self._source_shapes, self._tasks = set(), {}, {}
        self._old_episodes: list[dict] = []
        self._first_episode = self._first_frame = 0
        if self._base is not None:
            self._read_base()
        self._columns: list[dict] = []
        self._new_sources: list[str] = []
        self._total = 0  # frames added by this run

    def _read_base(self) -> None:
        """What an append needs of the dataset it adds to: its layout, sources, image sizes, tasks and the
        statistics of its episodes."""
        info = self._base
        if MARKER not in info:
            raise DatasetError(self.root / INFO_FILE, "written by an older cdp-segment that did not record its "
                                                      "sources; rebuild it with --replace")
        try:
            fps = info["fps"]
            self._first_episode, self._first_frame = int(info["total_episodes"]), int(info["total_frames"])
            features = info["features"]
            self.image_features = [k for k, f in features.items() if f["dtype"] in ("video", "image")]
            stored_as_video = any(features[k]["dtype"] == "video" for k in self.image_features)
            self._sources = set(info[MARKER]["sources"])
            self._source_shapes = dict(info[MARKER]["source_image_shapes"])
            self._old_episodes = [row for p in sorted(self.root.glob("meta/episodes/*/*.parquet"))
                                  for row in pq.read_table(p).to_pylist()]
            tasks = pd.read_parquet(self.root / TASKS_FILE)
            self._tasks = {task: (int(row["task_index"]), str(row.get("connector", "")))
                           for task, row in tasks.iterrows()}
        except (OSError, ValueError, KeyError, TypeError, pa.ArrowException) as err:
            raise DatasetError(self.root, f"cannot read the LeRobot dataset to add to ({err})") from None
        if fps != self.fps:
            raise DatasetError(self.root / INFO_FILE, f"dataset rate is {fps!r} frames per second, not {self.fps}")
        if "phase_index" not in features or not all("stats/action/mean" in e for e in self._old_episodes):
            raise DatasetError(self.root / INFO_FILE, "written by an older cdp-segment (no phase_index, or no "
                                                      "statistics per episode); rebuild it with --replace")
        if self.image_features and stored_as_video != self.video:
            have, want = ("videos", "images") if stored_as_video else ("images", "videos")
            raise DatasetError(self.root / INFO_FILE, f"the dataset stores its cameras as {have}, not {want}; "
                                                      f"add to it as {have}, or rebuild it with --replace")

    def has_source(self, source: str) -> bool:
        return source in self._sources

    def missing_images(self, episode: Episode) -> list[str]:
        return [IMAGE_SOURCES[f][0] for f in self.image_features if IMAGE_SOURCES[f][0] not in episode.images]

    def add(self, episode: Episode, seg: Segmentation, source: str) -> None:
        """Take a segmented episode into the next commit; ``IncompatibleEpisode`` if it does not fit."""
        if missing := self.missing_images(episode):
            raise IncompatibleEpisode(f"no {missing[0]} stream, which the dataset has")
        shapes = {f: self._source_shapes.get(f) or image_shape(episode, f) for f in self.image_features}
        if mismatch := shape_mismatch(episode, shapes):
            raise IncompatibleEpisode(mismatch)
        columns = episode_columns(episode, seg, self.image_features)
        connector = seg.facts["connector"]
        spec = episode.metadata.get("connector_spec")
        task = task_description(spec["display_name"] if isinstance(spec, dict) and "display_name" in spec
                                else connector)
        self._tasks.setdefault(task, (len(self._tasks), connector))
        columns["task"] = task
        self._columns.append(columns)
        self._source_shapes = shapes
        self._sources.add(source)
        self._new_sources.append(source)
        self._total += len(columns["frame_index"])

    def commit(self) -> None:
        """Build the new dataset beside the old one, then swap it into place."""
        if not self._columns:
            return
        target = self.root.resolve()
        target.parent.mkdir(parents=True, exist_ok=True)
        built = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".building", dir=target.parent))
        try:
            if target.exists():
                self._carry_over(target, built)
            self._write(built)
        except BaseException:
            shutil.rmtree(built, ignore_errors=True)
            raise
        if not target.exists() or not any(target.iterdir()):
            os.replace(built, target)
            return
        if _exchange(built, target):
            shutil.rmtree(built)  # now the previous dataset; whatever it held that is kept is linked into the new
            return
        previous = built.with_suffix(".previous")  # a kill before the next rename leaves the dataset here
        os.rename(target, previous)
        os.rename(built, target)
        shutil.rmtree(previous)

    def _carry_over(self, old: Path, built: Path) -> None:
        """Link into ``built`` what the new dataset keeps of ``old``: on an append, all but the metadata it
        rewrites; on a replace, only what is not part of the dataset (such as notes kept beside it)."""
        rewritten = {INFO_FILE, STATS_FILE, TASKS_FILE}
        for folder, dirs, files in os.walk(old):
            rel = Path(folder).relative_to(old)
            if self.replace and rel == Path("."):
                dirs[:] = [d for d in dirs if d not in DATASET_DIRS]
            (built / rel).mkdir(parents=True, exist_ok=True)
            for name in [*files, *(d for d in dirs if (Path(folder) / d).is_symlink())]:
                if self.replace or (rel / name).as_posix() not in rewritten:
                    _link_or_copy(Path(folder) / name, built / rel / name)

    def _size(self) -> tuple[int, int]:
        """(height, width) of every camera in the dataset: the wrist's, the first camera."""
        h, w = self._source_shapes[self.image_features[0]][:2]
        return h, w

    def _frames(self, columns: dict, key: str) -> list[np.ndarray]:
        """An episode's frames of camera ``key`` (BGR), at the dataset's size."""
        h, w = self._size()
        frames = [_decode(b) for b in columns[key]]
        return [f if f.shape[:2] == (h, w) else cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames]

    def _write(self, built: Path) -> None:
        data_chunk, data_file = _next_file(self._old_episodes, "data")
        meta_chunk, meta_file = _next_file(self._old_episodes, "meta/episodes")
        video_files = {key: _next_file(self._old_episodes, f"videos/{key}")
                       for key in self.image_features} if self.video else {}
        features = self._features()
        writers = {key: self._video_writer(built / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f))
                   for key, (c, f) in video_files.items()}
        tables, episodes, row = [], [], 0
        for i, columns in enumerate(self._columns):
            n = len(columns["frame_index"])
            index, first = self._first_episode + i, self._first_frame + row
            frame = {
                "observation.state": np.hstack([columns["observation.state"], columns["observation.wrench"]]),
                "action": columns["action"], "timestamp": columns["timestamp"], "frame_index": columns["frame_index"],
                "episode_index": np.full(n, index), "index": np.arange(first, first + n),
                "task_index": np.full(n, self._tasks[columns["task"]][0]),
                "phase_index": np.array([PHASE_NAMES.index(p) for p in columns["phase"]])}
            episode = {"episode_index": index, "tasks": [columns["task"]], "length": n,
                       "data/chunk_index": data_chunk, "data/file_index": data_file,
                       "dataset_from_index": first, "dataset_to_index": first + n,
                       "meta/episodes/chunk_index": meta_chunk, "meta/episodes/file_index": meta_file}
            stats = {name: vector_stats(values) for name, values in frame.items()}
            for key in self.image_features:
                images = self._frames(columns, key)
                stats[key] = image_stats(np.stack(images)[..., ::-1])
                if self.video:
                    for image in images:
                        writers[key].write(image)
                    c, f = video_files[key]
                    episode |= {f"videos/{key}/chunk_index": c, f"videos/{key}/file_index": f,
                                f"videos/{key}/from_timestamp": row / self.fps,
                                f"videos/{key}/to_timestamp": (row + n) / self.fps}
                else:  # recorded images of the dataset's size as they are (the wrist's JPEG); others as PNG
                    as_recorded = tuple(self._source_shapes[key][:2]) == self._size()
                    frame[key] = [{"bytes": b, "path": None}
                                  for b in (columns[key] if as_recorded else [_png(im) for im in images])]
            tables.append(pa.table({name: pa.array(list(values) if features[name]["shape"] != [1] else values,
                                                    _arrow_type(features[name]))
                                    for name, values in frame.items()}))
            episodes.append(episode | {f"stats/{name}/{k}": v for name, s in stats.items() for k, v in s.items()})
            row += n
        for writer in writers.values():
            writer.release()
        schema = pa.schema([pa.field(name, _arrow_type(features[name])) for name in tables[0].column_names],
                           metadata={"huggingface": json.dumps({"info": {"features": hf_features(
                               {name: features[name] for name in tables[0].column_names})}})})
        data_path = built / DATA_PATH.format(chunk_index=data_chunk, file_index=data_file)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables).cast(schema), data_path)
        episodes_path = built / EPISODES_PATH.format(chunk_index=meta_chunk, file_index=meta_file)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(episodes).to_parquet(episodes_path, index=False)
        indices, connectors = zip(*self._tasks.values(), strict=True)
        pd.DataFrame({"task_index": np.array(indices, dtype=np.int64), "connector": list(connectors)},
                     index=pd.Index(list(self._tasks), name="task")).to_parquet(built / TASKS_FILE)
        every = [*self._old_episodes, *episodes]
        stats = {name: aggregate_stats([{k.rsplit("/", 1)[1]: v for k, v in e.items()
                                         if k.startswith(f"stats/{name}/")} for e in every])
                 for name in features if f"stats/{name}/mean" in every[0]}
        (built / STATS_FILE).write_text(json.dumps(stats, indent=4))
        (built / INFO_FILE).write_text(json.dumps(self._info(features), indent=4))

    def _video_writer(self, path: Path) -> cv2.VideoWriter:
        path.parent.mkdir(parents=True, exist_ok=True)
        h, w = self._size()
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_CODEC[0]), self.fps, (w, h))
        if not writer.isOpened():
            raise DatasetError(path, f"this OpenCV cannot write {VIDEO_CODEC[1]} video; export the cameras as images "
                                     "instead (cdp-segment --format lerobot --lerobot-images)")
        return writer

    def _features(self) -> dict:
        h, w = self._size() if self.image_features else (0, 0)
        video_info = {"video.height": h, "video.width": w, "video.codec": VIDEO_CODEC[1], "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3, "has_audio": False}
        camera = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                  "info": video_info} if self.video else {"dtype": "image", "shape": [h, w, 3],
                                                          "names": ["height", "width", "channels"]}
        return {
            **{key: camera for key in self.image_features},
            "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
            "action": {"dtype": "float32", "shape": [3], "names": ["dx", "dy", "dz"]},
            **{name: {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
               for name in INDEX_FEATURES},
            "phase_index": {"dtype": "int64", "shape": [1], "names": None, "categories": list(PHASE_NAMES)},
        }

    def _info(self, features: dict) -> dict:
        total_episodes = self._first_episode + len(self._columns)
        sources = [*(self._base[MARKER]["sources"] if self._base else []), *self._new_sources]
        return {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
                "total_episodes": total_episodes, "total_frames": self._first_frame + self._total,
                "total_tasks": len(self._tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": self.fps,
                "splits": {"train": f"0:{total_episodes}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.video and self.image_features else None,
                "features": features,
                MARKER: {"writer": "cdp-segment", "sources": sources, "source_image_shapes": self._source_shapes}}
