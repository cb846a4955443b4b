"""Export segmented episodes as a LeRobot v3.0 dataset, so LeRobot users can train on our data.

Mapping (LeRobot policies read ``observation.state`` and same-size ``observation.images.*``):

- ``observation.state`` (12): TCP position (3), virtual target (3), wrist wrench (6: Fx Fy Fz Tx Ty Tz);
- ``observation.images.wrist``: the wrist camera, one MP4 for all episodes;
- ``observation.images.tactile_left`` / ``_right``: the GelSight pads, resized to the wrist image's size
  (raw, not first-frame-subtracted: a LeRobot policy would subtract ``frame 0`` itself);
- ``action`` (3): the (dx, dy, dz) increment to the virtual target, metres;
- one task per connector ("insert the <connector> plug into its socket").

The dataset is built in a temporary directory and renamed into place, so an interrupted export
leaves nothing half-written.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from cdp_data.mcap_reader import Episode
from cdp_data.segment import Segmentation
from cdp_data.shards import IMAGE_SOURCES, episode_columns

CODEBASE_VERSION = "v3.0"
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_FILE = "videos/{key}/chunk-000/file-000.mp4"
STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "target_x", "target_y", "target_z", "fx", "fy", "fz", "tx", "ty", "tz"]


def _decode(payload: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)  # BGR, as VideoWriter wants


class LeRobotWriter:
    def __init__(self, root: str | Path, rate_hz: float, image_features: list[str]):
        self.root = Path(root)
        self.fps = rate_hz
        self.image_features = image_features
        self._tmp = self.root.with_name(f".{self.root.name}.tmp")
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._frames: list[pd.DataFrame] = []
        self._episodes: list[dict] = []
        self._videos: dict[str, cv2.VideoWriter] = {}
        self._size: tuple[int, int] | None = None
        self._tasks: dict[str, int] = {}
        self._image_sums = {k: [np.zeros(3), np.zeros(3), np.full(3, np.inf), np.full(3, -np.inf), 0]
                            for k in image_features}
        self._total = 0

    def has_source(self, source: str) -> bool:
        return False  # an export is written whole, every time

    def missing_images(self, episode: Episode) -> list[str]:
        return [IMAGE_SOURCES[f][0] for f in self.image_features if IMAGE_SOURCES[f][0] not in episode.images]

    def _video(self, key: str) -> cv2.VideoWriter:
        if key not in self._videos:
            path = self._tmp / VIDEO_FILE.format(key=key)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._videos[key] = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self._size)
        return self._videos[key]

    def add(self, episode: Episode, seg: Segmentation, source: str) -> None:
        columns = episode_columns(episode, seg, self.image_features)
        n = len(columns["frame_index"])
        connector = seg.facts["connector"]
        task = f"insert the {connector} plug into its socket"
        task_index = self._tasks.setdefault(task, len(self._tasks))
        index = len(self._episodes)
        for key in self.image_features:
            frames = [_decode(b) for b in columns[key]]
            if self._size is None:
                self._size = (frames[0].shape[1], frames[0].shape[0])
            frames = [f if (f.shape[1], f.shape[0]) == self._size
                      else cv2.resize(f, self._size, interpolation=cv2.INTER_AREA) for f in frames]
            for f in frames:
                self._video(key).write(f)
            pixels = np.stack(frames)[..., ::-1].reshape(-1, 3) / 255.0
            s = self._image_sums[key]
            s[0] += pixels.sum(0)
            s[1] += (pixels**2).sum(0)
            s[2], s[3] = np.minimum(s[2], pixels.min(0)), np.maximum(s[3], pixels.max(0))
            s[4] += len(pixels)
        state = np.hstack([columns["observation.state"], columns["observation.wrench"]]).astype(np.float32)
        self._frames.append(pd.DataFrame({
            "observation.state": list(state), "action": list(columns["action"]),
            "timestamp": columns["timestamp"], "frame_index": columns["frame_index"],
            "episode_index": np.full(n, index, dtype=np.int64),
            "index": np.arange(self._total, self._total + n, dtype=np.int64),
            "task_index": np.full(n, task_index, dtype=np.int64)}))
        row = {"episode_index": index, "tasks": [task], "length": n,
               "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": self._total, "dataset_to_index": self._total + n,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for key in self.image_features:
            row[f"videos/{key}/chunk_index"] = 0
            row[f"videos/{key}/file_index"] = 0
            row[f"videos/{key}/from_timestamp"] = self._total / self.fps
            row[f"videos/{key}/to_timestamp"] = (self._total + n) / self.fps
        self._episodes.append(row)
        self._total += n

    def commit(self) -> None:
        if not self._episodes:
            return
        for video in self._videos.values():
            video.release()
        data = pd.concat(self._frames, ignore_index=True)
        (self._tmp / DATA_FILE).parent.mkdir(parents=True, exist_ok=True)
        data.to_parquet(self._tmp / DATA_FILE, index=False)
        (self._tmp / EPISODES_FILE).parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(self._episodes).to_parquet(self._tmp / EPISODES_FILE, index=False)
        pd.DataFrame({"task_index": list(self._tasks.values())},
                     index=pd.Index(list(self._tasks), name="task")).to_parquet(self._tmp / "meta/tasks.parquet")
        w, h = self._size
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
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": "contactdp_sim",
                "total_episodes": len(self._episodes),
                "total_frames": self._total, "total_tasks": len(self._tasks), "chunks_size": 1000,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": self.fps,
                "splits": {"train": f"0:{len(self._episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                "features": features}
        (self._tmp / "meta/info.json").write_text(json.dumps(info, indent=4))
        stats = {}
        for name in ("observation.state", "action"):
            v = np.stack(data[name].to_numpy()).astype(np.float64)
            stats[name] = {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
                           "std": v.std(0).tolist(), "count": [len(v)]}
        for key, (total, total_sq, lo, hi, count) in self._image_sums.items():
            mean = total / count
            std = np.sqrt(np.maximum(total_sq / count - mean**2, 0))
            as_chw = lambda a: [[[float(x)]] for x in a]  # noqa: E731
            stats[key] = {"min": as_chw(lo), "max": as_chw(hi), "mean": as_chw(mean), "std": as_chw(std),
                          "count": [int(count)]}
        (self._tmp / "meta/stats.json").write_text(json.dumps(stats, indent=4))
        if self.root.exists():
            shutil.rmtree(self.root)
        os.replace(self._tmp, self.root)
