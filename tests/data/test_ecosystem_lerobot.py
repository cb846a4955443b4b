"""Our datasets as LeRobot and 🤗 datasets read them, checked against LeRobot v3's own definitions (without LeRobot).

``LEROBOT_V3`` below is LeRobot's published layout, as ``lerobot/datasets/utils.py`` (v0.4.4, the newest for
Python 3.11) defines it: ``create_empty_dataset_info``, ``DEFAULT_FEATURES``, the path templates,
``get_hf_features_from_features`` (a feature's Parquet type), ``compute_episode_stats`` and
``LeRobotDatasetMetadata.save_episode`` (the episodes table), and ``video_utils.get_video_info``.
"""

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from PIL import Image

from cdp_data import lerobot_export
from cdp_data.collect import Job, record_episode
from cdp_data.dataset import WindowDataset
from cdp_data.errors import DatasetError
from cdp_data.lerobot_export import LeRobotWriter
from cdp_data.segment import PHASE_NAMES
from cdp_data.segment_cli import main as segment_main
from cdp_data.segment_cli import segment_into
from cdp_data.shards import TACTILE, WRIST, ShardWriter
from cdp_sim import lerobot_env
from cdp_sim.config import SimConfig
from cdp_sim.connectors import load_connector

LEROBOT_V3 = {
    "info": {"codebase_version": str, "robot_type": (str, type(None)), "total_episodes": int, "total_frames": int,
             "total_tasks": int, "chunks_size": int, "data_files_size_in_mb": int, "video_files_size_in_mb": int,
             "fps": int, "splits": dict, "data_path": str, "video_path": (str, type(None)), "features": dict},
    "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    "episodes_path": "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "default_features": {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                         "task_index": "int64"},
    "video_info": {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map", "video.fps",
                   "video.channels", "has_audio"},
    "episode_columns": {"episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
                        "data/chunk_index": pa.int64(), "data/file_index": pa.int64(),
                        "dataset_from_index": pa.int64(), "dataset_to_index": pa.int64(),
                        "meta/episodes/chunk_index": pa.int64(), "meta/episodes/file_index": pa.int64()},
    "video_columns": {"chunk_index": pa.int64(), "file_index": pa.int64(), "from_timestamp": pa.float64(),
                      "to_timestamp": pa.float64()},
    "stats": ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"),
}
IMAGE_STORAGE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets' Image() in Arrow


def parquet_type(feature: dict) -> pa.DataType:
    """A feature's column type, as LeRobot's get_hf_features_from_features makes it."""
    if feature["dtype"] == "image":
        return IMAGE_STORAGE
    scalar = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    return scalar if feature["shape"] == [1] else pa.list_(scalar, feature["shape"][0])


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> list[Path]:
    out = tmp_path_factory.mktemp("demos")
    for connector in ("te_mini_umnl_6", "usb_a"):
        record_episode(Job(connector, 0, "scripted"), out, SimConfig())
    return sorted(out.glob("*.mcap"))


def export(demos: list[Path], out: Path, video: bool = True) -> Path:
    """Two runs into one dataset, as two cdp-segment calls would add them."""
    for part in (demos[:1], demos[1:]):
        summary = segment_into(LeRobotWriter(out, 10.0, [WRIST, *TACTILE], video=video), part)
        assert summary.added == 1, summary.skipped
    return out


def check_against_lerobot_v3(root: Path) -> dict:
    info = json.loads((root / "meta/info.json").read_text())
    for key, kind in LEROBOT_V3["info"].items():
        assert isinstance(info[key], kind), key
    assert info["codebase_version"] == "v3.0" and info["data_path"] == LEROBOT_V3["data_path"]
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    features = info["features"]
    for name, dtype in LEROBOT_V3["default_features"].items():
        assert features[name] == {"dtype": dtype, "shape": [1], "names": None}, name
    for name, feature in features.items():
        assert "/" not in name and all(isinstance(s, int) for s in feature["shape"]), name
        assert feature["dtype"] in ("video", "image", "string") or np.dtype(feature["dtype"]), name
        if feature["dtype"] == "video":
            assert set(feature["info"]) == LEROBOT_V3["video_info"] and feature["info"]["video.fps"] == info["fps"]
    data = pq.read_table(root / "data")
    columns = {name: parquet_type(f) for name, f in features.items() if f["dtype"] != "video"}
    assert {f.name: f.type for f in data.schema} == columns
    assert len(data) == info["total_frames"] and np.array_equal(data["index"].to_numpy(), np.arange(len(data)))
    episodes = pq.read_table(root / "meta/episodes")
    types = {f.name: f.type for f in episodes.schema}
    for name, kind in LEROBOT_V3["episode_columns"].items():
        assert types[name] == kind, name
    for key in (k for k, f in features.items() if f["dtype"] == "video"):
        for name, kind in LEROBOT_V3["video_columns"].items():
            assert types[f"videos/{key}/{name}"] == kind
    assert episodes.num_rows == info["total_episodes"]
    for name, feature in features.items():  # each episode's statistics, as compute_episode_stats shapes them
        shape = [3, 1, 1] if feature["dtype"] in ("video", "image") else feature["shape"]
        for stat in LEROBOT_V3["stats"]:
            values = np.array(episodes[f"stats/{name}/{stat}"].to_pylist())
            assert values.shape == (episodes.num_rows, *([1] if stat == "count" else shape)), (name, stat)
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task" and tasks["task_index"].tolist() == list(range(info["total_tasks"]))
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats) == set(features) and all(set(s) == set(LEROBOT_V3["stats"]) for s in stats.values())
    return info


def test_lerobot_export_follows_lerobot_v3_layout_and_field_types(demos, tmp_path):
    root = export(demos, tmp_path / "lerobot")
    info = check_against_lerobot_v3(root)
    assert info["fps"] == 10 and info["video_path"] == LEROBOT_V3["video_path"] and info["total_episodes"] == 2
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "vp9"
    assert info["features"]["phase_index"]["categories"] == list(PHASE_NAMES)
    data = pd.read_parquet(root / "data")
    episodes = pd.read_parquet(root / "meta/episodes").set_index("episode_index")
    for key in (WRIST, *TACTILE):  # VP9 that FFmpeg decodes, one frame per row, at each episode's offset
        frames = 0
        for c, f in sorted(set(zip(episodes[f"videos/{key}/chunk_index"], episodes[f"videos/{key}/file_index"],
                                   strict=True))):
            capture = cv2.VideoCapture(str(root / LEROBOT_V3["video_path"].format(video_key=key, chunk_index=c,
                                                                                  file_index=f)))
            assert int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") in (b"VP90", b"vp09")
            while capture.grab():
                frames += 1
        assert frames == len(data)
    first = data[data["episode_index"] == 0]
    state = np.stack(first["observation.state"])
    np.testing.assert_allclose(episodes.loc[0, "stats/observation.state/mean"], state.mean(0), rtol=1e-6)
    np.testing.assert_allclose(episodes.loc[0, "stats/observation.state/q50"], np.median(state, 0), rtol=1e-6)
    assert episodes.loc[0, "stats/observation.state/count"].tolist() == [len(first)]
    phases = [PHASE_NAMES[i] for i in first["phase_index"]]
    assert phases[0] == "approach" and phases[-1] == "success" and "alignment" in phases
    stats = json.loads((root / "meta/stats.json").read_text())
    all_states = np.stack(data["observation.state"])
    np.testing.assert_allclose(stats["observation.state"]["mean"], all_states.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], all_states.std(0), rtol=1e-5, atol=1e-9)
    assert stats["observation.images.wrist"]["count"] == [len(data)]


def test_lerobot_export_as_images_needs_no_video_decoder(demos, tmp_path):
    root = export(demos, tmp_path / "lerobot", video=False)
    info = check_against_lerobot_v3(root)
    assert info["video_path"] is None and not (root / "videos").exists()
    assert {info["features"][k]["dtype"] for k in (WRIST, *TACTILE)} == {"image"}
    data = pq.read_table(root / "data")
    features = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert features[WRIST] == {"_type": "Image"} and features["observation.state"]["length"] == 12
    for key in (WRIST, *TACTILE):
        image = Image.open(io.BytesIO(data[key][0].as_py()["bytes"]))
        assert image.size == (96, 96) and image.mode == "RGB"
    with pytest.raises(DatasetError, match="stores its cameras as images, not videos"):
        LeRobotWriter(root, 10.0, [WRIST, *TACTILE], video=True)


def test_tasks_are_the_connectors_display_names_as_the_env_gives_them(demos, tmp_path):
    root = export(demos, tmp_path / "lerobot")
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    expected = {name: lerobot_env.task_description(load_connector(name)) for name in ("te_mini_umnl_6", "usb_a")}
    assert dict(zip(tasks["connector"], tasks.index, strict=True)) == expected
    assert "TE Mini-Universal MATE-N-LOK" in expected["te_mini_umnl_6"]
    assert lerobot_export.STATE_NAMES is lerobot_env.STATE_NAMES  # one definition, in the lower layer
    episodes = pd.read_parquet(root / "meta/episodes")
    assert [list(t) for t in episodes["tasks"]] == [[expected["te_mini_umnl_6"]], [expected["usb_a"]]]


def test_lerobot_export_refuses_a_frame_rate_that_is_not_whole(demos, tmp_path):
    result = CliRunner().invoke(segment_main, [str(demos[0]), "--out", str(tmp_path / "lr"), "--format", "lerobot",
                                               "--rate", "7.5"])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert result.stderr == (f"cdp-segment: error: {tmp_path / 'lr'}: a LeRobot dataset has a whole number of frames "
                             "per second, not 7.5: choose another --rate\n")
    assert not (tmp_path / "lr").exists()


def test_shards_number_tasks_beside_connectors(demos, tmp_path):
    writer = ShardWriter(tmp_path / "ds", 10.0, [WRIST, *TACTILE])
    segment_into(writer, demos)
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert [(t["task_index"], t["connector"]) for t in manifest["tasks"]] == [(0, "te_mini_umnl_6"), (1, "usb_a")]
    assert manifest["tasks"][1]["task"] == lerobot_env.task_description("usb_a")
    table = pq.read_table(tmp_path / "ds" / "data", columns=["connector", "task_index", WRIST])
    by_connector = dict(zip(table["connector"].to_pylist(), table["task_index"].to_pylist(), strict=True))
    assert by_connector == {"te_mini_umnl_6": 0, "usb_a": 1}
    assert table.schema.field(WRIST).type == pa.binary()  # encoded bytes: datasets' Image() once cast (data.md)
    assert len(WindowDataset(tmp_path / "ds", outcomes=None)) == table.num_rows


def test_segment_cli_exports_cameras_as_images_on_request_and_only_for_lerobot(demos, tmp_path):
    out = tmp_path / "lerobot"
    result = CliRunner().invoke(segment_main, [str(demos[0]), "--out", str(out), "--format", "lerobot",
                                               "--lerobot-images"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "meta/info.json").read_text())["video_path"] is None and not (out / "videos").exists()
    refused = CliRunner().invoke(segment_main, [str(demos[0]), "--out", str(tmp_path / "ds"), "--lerobot-images"])
    assert refused.exit_code == 2 and "--lerobot-images applies to --format lerobot only" in refused.output
