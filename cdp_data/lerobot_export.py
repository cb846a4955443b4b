"""Export segmented episodes as a LeRobot v3.0 dataset, so LeRobot users can train on our data.

Mapping (LeRobot policies read ``observation.state`` and same-size ``observation.images.*``):

- ``observation.state`` (12): TCP position (3), virtual target (3), wrist wrench (6: Fx Fy Fz Tx Ty Tz);
- ``observation.images.wrist``: the wrist camera, an MP4 per export run;
- ``observation.images.tactile_left`` / ``_right``: the GelSight pads, resized to the wrist image's size
  (raw, not first-frame-subtracted: a LeRobot policy would subtract ``frame 0`` itself);
- ``action`` (3): the (dx, dy, dz) increment to the virtual target, metres;
- one task per connector ("insert the <connector> plug into its socket").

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

from cdp_data.errors import DatasetError, IncompatibleEpisode
from cdp_data.mcap_reader import Episode
from cdp_data.segment import Segmentation
from cdp_data.shards import IMAGE_SOURCES, episode_columns, image_shape, shape_mismatch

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
STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "target_x", "target_y", "target_z", "fx", "fy", "fz", "tx", "ty", "tz"]
DATASET_DIRS = ("data", "videos", "meta")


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


def _next_file(episodes: pd.DataFrame, prefix: str) -> tuple[int, int]:
    """(chunk, file) index of the first file after those that ``episodes`` use under ``prefix``."""
    if episodes.empty:
        return 0, 0
    used = episodes[f"{prefix}/chunk_index"] * CHUNKS_SIZE + episodes[f"{prefix}/file_index"]
    return divmod(int(used.max()) + 1, CHUNKS_SIZE)


def _merged_stats(old: dict, new: dict) -> dict:
    """LeRobot's per-feature min/max/mean/std of two disjoint sets of frames, weighted by their counts."""
    n_old, n_new = old["count"][0], new["count"][0]
    n = n_old + n_new
    mean_old, mean_new = np.asarray(old["mean"]), np.asarray(new["mean"])
    mean = (n_old * mean_old + n_new * mean_new) / n
    second = (n_old * (np.asarray(old["std"]) ** 2 + mean_old**2) + n_new * (np.asarray(new["std"]) ** 2 + mean_new**2))
    return {"min": np.minimum(old["min"], new["min"]).tolist(), "max": np.maximum(old["max"], new["max"]).tolist(),
            "mean": mean.tolist(), "std": np.sqrt(np.maximum(second / n - mean**2, 0.0)).tolist(), "count": [n]}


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


class LeRobotWriter:
    def __init__(self, root: str | Path, rate_hz: float, image_features: list[str], replace: bool = False):
        self.root = Path(root)
        self.fps = rate_hz
        self.replace = replace
        target = self.root.resolve()
        if not target.exists() and (left := sorted(target.parent.glob(f".{target.name}.*.previous"))):
            raise DatasetError(self.root, f"missing, and an interrupted export left the previous dataset in "
                                          f"{left[0]}: move it back to {self.root} (or delete it) first")
        info = _our_info(self.root)
        self._base = None if replace else info
        self.image_features = image_features
        self._sources, self._source_shapes, self._tasks = set(), {}, {}
        self._old_episodes = pd.DataFrame()
        self._first_episode = self._first_frame = 0
        if self._base is not None:
            self._read_base()
        self._columns: list[dict] = []
        self._new_sources: list[str] = []
        self._total = 0  # frames added by this run

    def _read_base(self) -> None:
        """What an append needs of the dataset it adds to: its layout, sources, image sizes and tasks."""
        info = self._base
        if MARKER not in info:
            raise DatasetError(self.root / INFO_FILE, "written by an older cdp-segment that did not record its "
                                                      "sources; rebuild it with --replace")
        try:
            fps = float(info["fps"])
            self._first_episode, self._first_frame = int(info["total_episodes"]), int(info["total_frames"])
            self.image_features = [k for k, f in info["features"].items() if f["dtype"] == "video"]
            self._sources = set(info[MARKER]["sources"])
            self._source_shapes = dict(info[MARKER]["source_image_shapes"])
            self._old_episodes = pd.concat([pd.read_parquet(p)
                                            for p in sorted(self.root.glob("meta/episodes/*/*.parquet"))])
            tasks = pd.read_parquet(self.root / TASKS_FILE)
            self._tasks = dict(zip(tasks.index, tasks["task_index"].astype(int), strict=True))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DatasetError(self.root, f"cannot read the LeRobot dataset to add to ({err})") from None
        if abs(fps - self.fps) > 1e-9:
            raise DatasetError(self.root / INFO_FILE, f"dataset rate is {fps:g} Hz, not {self.fps:g} Hz")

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
        n = len(columns["frame_index"])
        task = f"insert the {seg.facts['connector']} plug into its socket"
        self._tasks.setdefault(task, len(self._tasks))
        columns["task"] = task
        self._columns.append(columns)
        self._source_shapes = shapes
        self._sources.add(source)
        self._new_sources.append(source)
        self._total += n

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

    def _write(self, built: Path) -> None:
        data_chunk, data_file = _next_file(self._old_episodes, "data")
        meta_chunk, meta_file = _next_file(self._old_episodes, "meta/episodes")
        video_files = {key: _next_file(self._old_episodes, f"videos/{key}") for key in self.image_features}
        h, w = self._source_shapes[self.image_features[0]][:2]  # the wrist's, the first camera
        image_stats = {key: self._write_video(built / VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f),
                                              key, (w, h)) for key, (c, f) in video_files.items()}
        frames, episodes, row = [], [], 0
        for i, columns in enumerate(self._columns):
            n = len(columns["frame_index"])
            index, first = self._first_episode + i, self._first_frame + row
            state = np.hstack([columns["observation.state"], columns["observation.wrench"]]).astype(np.float32)
            frames.append(pd.DataFrame({
                "observation.state": list(state), "action": list(columns["action"]),
                "timestamp": columns["timestamp"], "frame_index": columns["frame_index"],
                "episode_index": np.full(n, index, dtype=np.int64),
                "index": np.arange(first, first + n, dtype=np.int64),
                "task_index": np.full(n, self._tasks[columns["task"]], dtype=np.int64)}))
            episode = {"episode_index": index, "tasks": [columns["task"]], "length": n,
                       "data/chunk_index": data_chunk, "data/file_index": data_file,
                       "dataset_from_index": first, "dataset_to_index": first + n,
                       "meta/episodes/chunk_index": meta_chunk, "meta/episodes/file_index": meta_file}
            for key, (c, f) in video_files.items():
                episode |= {f"videos/{key}/chunk_index": c, f"videos/{key}/file_index": f,
                            f"videos/{key}/from_timestamp": row / self.fps,
                            f"videos/{key}/to_timestamp": (row + n) / self.fps}
            episodes.append(episode)
            row += n
        data = pd.concat(frames, ignore_index=True)
        for path, frame in ((DATA_PATH.format(chunk_index=data_chunk, file_index=data_file), data),
                            (EPISODES_PATH.format(chunk_index=meta_chunk, file_index=meta_file),
                             pd.DataFrame(episodes))):
            (built / path).parent.mkdir(parents=True, exist_ok=True)
            frame.to_parquet(built / path, index=False)
        pd.DataFrame({"task_index": list(self._tasks.values())},
                     index=pd.Index(list(self._tasks), name="task")).to_parquet(built / TASKS_FILE)
        stats = {name: _vector_stats(np.stack(data[name].to_numpy())) for name in ("observation.state", "action")}
        stats |= image_stats
        if self._base is not None:
            old = json.loads((self.root / STATS_FILE).read_text())
            stats = {name: _merged_stats(old[name], s) for name, s in stats.items()}
        (built / STATS_FILE).write_text(json.dumps(stats, indent=4))
        (built / INFO_FILE).write_text(json.dumps(self._info(h, w), indent=4))

    def _write_video(self, path: Path, key: str, size: tuple[int, int]) -> dict:
        """Write this run's frames of ``key`` as one MP4; returns their LeRobot pixel statistics."""
        path.parent.mkdir(parents=True, exist_ok=True)
        video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, size)
        total, total_sq, lo, hi, count = np.zeros(3), np.zeros(3), np.full(3, np.inf), np.full(3, -np.inf), 0
        for columns in self._columns:
            frames = [_decode(b) for b in columns[key]]
            frames = [f if (f.shape[1], f.shape[0]) == size else cv2.resize(f, size, interpolation=cv2.INTER_AREA)
                      for f in frames]
            for f in frames:
                video.write(f)
            pixels = np.stack(frames)[..., ::-1].reshape(-1, 3) / 255.0
            total, total_sq = total + pixels.sum(0), total_sq + (pixels**2).sum(0)
            lo, hi, count = np.minimum(lo, pixels.min(0)), np.maximum(hi, pixels.max(0)), count + len(pixels)
        video.release()
        mean = total / count
        std = np.sqrt(np.maximum(total_sq / count - mean**2, 0))
        as_chw = lambda a: [[[float(x)]] for x in a]  # noqa: E731
        return {"min": as_chw(lo), "max": as_chw(hi), "mean": as_chw(mean), "std": as_chw(std), "count": [int(count)]}

    def _info(self, h: int, w: int) -> dict:
        video_info = {"video.height": h, "video.width": w, "video.codec": "mp4v", "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3, "has_audio": False}
        features = {key: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                          "info": video_info} for key in self.image_features}
        features |= {
            "observation.state": {"dtype": "float32", "shape": [12], "names": STATE_NAMES},
            "action": {"dtype": "float32", "shape": [3], "names": ["dx", "dy", "dz"]},
            **{name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in (
                ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                ("index", "int64"), ("task_index", "int64"))}}
        total_episodes = self._first_episode + len(self._columns)
        sources = [*(self._base[MARKER]["sources"] if self._base else []), *self._new_sources]
        return {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
                "total_episodes": total_episodes, "total_frames": self._first_frame + self._total,
                "total_tasks": len(self._tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": self.fps,
                "splits": {"train": f"0:{total_episodes}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
                "features": features,
                MARKER: {"writer": "cdp-segment", "sources": sources, "source_image_shapes": self._source_shapes}}


def _vector_stats(v: np.ndarray) -> dict:
    v = v.astype(np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [len(v)]}
