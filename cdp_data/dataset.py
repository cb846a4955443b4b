"""A PyTorch ``Dataset`` of training windows from a shard dataset (see ``cdp_data.shards``).

Each item holds ``n_obs_steps`` observations ending at a frame and ``horizon`` actions starting at
the first of them (as in Diffusion Policy), edge-padded at episode boundaries; ``action_is_pad``
marks the padded actions. Window index arrays are computed once; images stay encoded in memory and
are decoded when an item is fetched. Tactile items come with ``…_reference``: the episode's first
tactile frame, for the policy's o(t) − o(0). Where the dataset has the simulator's
``privileged.plug_in_hand``, items carry it for the observation steps, with the episode's first
value as its ``…_reference`` (an auxiliary training target).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch

from cdp_data.shards import PLUG_IN_HAND, TACTILE, load_manifest, vector_features


def decode_image(payload: bytes) -> np.ndarray:
    """Encoded bytes → float32 CHW RGB in [0, 1]."""
    bgr = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1), dtype=np.float32) / 255.0


class WindowDataset(torch.utils.data.Dataset):
    def __init__(self, root: str | Path, n_obs_steps: int = 2, horizon: int = 16,
                 connectors: Iterable[str] | None = None, outcomes: Iterable[str] | None = ("success",),
                 phases: Iterable[str] | None = None, image_features: Iterable[str] | None = None,
                 episodes: Iterable[int] | None = None):
        self.root = Path(root)
        manifest = load_manifest(self.root)
        if manifest is None:
            raise FileNotFoundError(f"{self.root}: no manifest.json (not a dataset made by cdp-segment)")
        self.manifest = manifest
        self.stats = manifest["stats"]
        available = [f for f in manifest["features"] if f.startswith("observation.images.")]
        self.image_features = list(available if image_features is None else image_features)
        missing = sorted(set(self.image_features) - set(available))
        if missing:
            raise KeyError(f"{self.root}: dataset has no feature {missing[0]} (has {', '.join(available)})")
        vectors = vector_features(PLUG_IN_HAND in manifest["features"])
        columns = [*self.image_features, *vectors, "episode_index", "frame_index", "phase"]
        tables = [pq.read_table(self.root / shard, columns=columns) for shard in manifest["shards"]]
        self._vectors = {name: np.concatenate([np.asarray(t.column(name).combine_chunks().flatten())
                                               .reshape(-1, n) for t in tables]).astype(np.float32)
                         for name, n in vectors.items()}
        self._images = {name: [b for t in tables for b in t.column(name).to_pylist()] for name in self.image_features}
        self._phase = np.array([p for t in tables for p in t.column("phase").to_pylist()], dtype=object)
        episode_of_row = np.concatenate([t.column("episode_index").to_numpy() for t in tables])
        self._episode_of_row = episode_of_row

        keep = {e["episode_index"] for e in manifest["episodes"]
                if (connectors is None or e["connector"] in set(connectors))
                and (outcomes is None or e["outcome"] in set(outcomes))
                and (episodes is None or e["episode_index"] in set(episodes))}
        starts, stops, obs_idx, act_idx = [], [], [], []
        row = 0
        for e in manifest["episodes"]:
            n = e["length"]
            if e["episode_index"] in keep:
                frames = np.arange(row, row + n)
                obs = frames[:, None] + np.arange(-n_obs_steps + 1, 1)[None, :]
                act = frames[:, None] + np.arange(-n_obs_steps + 1, -n_obs_steps + 1 + horizon)[None, :]
                obs_idx.append(np.clip(obs, row, row + n - 1))
                act_idx.append(act)
                starts.append(np.full(n, row))
                stops.append(np.full(n, row + n))
            row += n
        if not obs_idx:
            raise ValueError(f"{self.root}: no episode matches the filters")
        self.obs_index = np.concatenate(obs_idx)
        raw_act = np.concatenate(act_idx)
        start, stop = np.concatenate(starts)[:, None], np.concatenate(stops)[:, None]
        self.action_is_pad = (raw_act < start) | (raw_act >= stop)
        self.action_index = np.clip(raw_act, start, stop - 1)
        self.first_row = start[:, 0]
        if phases is not None:
            wanted = np.isin(self._phase[self.obs_index[:, -1]], list(phases))
            self.obs_index, self.action_index = self.obs_index[wanted], self.action_index[wanted]
            self.action_is_pad, self.first_row = self.action_is_pad[wanted], self.first_row[wanted]

    def __len__(self) -> int:
        return len(self.obs_index)

    @property
    def has_plug_in_hand(self) -> bool:
        """Whether any row holds the simulator's in-hand plug pose (NaN where an episode has none)."""
        return PLUG_IN_HAND in self._vectors and bool(np.isfinite(self._vectors[PLUG_IN_HAND]).any())

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        obs, act = self.obs_index[i], self.action_index[i]
        item: dict[str, torch.Tensor] = {}
        for name in self.image_features:
            frames = self._images[name]
            item[name] = torch.from_numpy(np.stack([decode_image(frames[r]) for r in obs]))
            if name in TACTILE:
                item[f"{name}_reference"] = torch.from_numpy(decode_image(frames[self.first_row[i]]))
        item["observation.wrench"] = torch.from_numpy(self._vectors["observation.wrench"][obs])
        item["observation.state"] = torch.from_numpy(self._vectors["observation.state"][obs])
        item["action"] = torch.from_numpy(self._vectors["action"][act])
        item["action_is_pad"] = torch.from_numpy(self.action_is_pad[i])
        if PLUG_IN_HAND in self._vectors:
            item[PLUG_IN_HAND] = torch.from_numpy(self._vectors[PLUG_IN_HAND][obs])
            item[f"{PLUG_IN_HAND}_reference"] = torch.from_numpy(self._vectors[PLUG_IN_HAND][self.first_row[i]])
        item["episode_index"] = torch.tensor(int(self._episode_of_row[obs[-1]]))
        return item
