"""Writing datasets never loses or rewrites what is there, and says truthfully what it did (issue 24)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdp_data import ros2
from cdp_data.mcap_reader import read_episode
from cdp_data.mcap_writer import EpisodeWriter
from cdp_data.segment_cli import main as segment_main


def _episode(path: Path, seconds: float = 2.0, size: tuple[int, int] = (32, 32)) -> Path:
    """Approach, a contact from 0.95 s to 1.45 s, insertion to the end; a wrist JPEG (``size``: height, width)
    every 0.1 s; messages in time order, as a recorder writes them."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = EpisodeWriter(path)
    jpeg = cv2.imencode(".jpg", np.full((*size, 3), 128, np.uint8))[1].tobytes()
    for i in range(round(seconds * 100) + 1):
        t_s = i / 100
        t = ros2.STAMP_BASE_NS + round(t_s * 1e9)
        fz = 2.0 if 0.95 <= t_s < 1.45 else 0.0
        writer.write("wrench", ros2.wrench_stamped(t, "ft", np.array([0, 0, fz, 0, 0, 0.0])), t)
        writer.write("tcp_pose", ros2.pose_stamped(t, "world", np.array([0, 0, 0.01 - 0.002 * t_s])), t)
        if i % 10 == 0:
            writer.write("wrist_image", ros2.compressed_image(t, "cam", "jpeg", jpeg), t)
    return writer.finish()


def _segment(*args) -> object:
    return CliRunner().invoke(segment_main, [*map(str, args), "--no-tactile"])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------- LeRobot export (item 1)

def test_lerobot_export_refuses_foreign_nonempty_dir(tmp_path):
    episode = _episode(tmp_path / "runs" / "a_s000000.mcap")
    out = tmp_path / "out"
    (out / "notes").mkdir(parents=True)
    (out / "notes" / "todo.txt").write_text("mine")
    before = sorted(p.name for p in tmp_path.iterdir())
    result = _segment(episode, "--out", out, "--format", "lerobot")
    assert result.exit_code == 2, result.output
    assert result.stderr == (f"cdp-segment: error: {out}: not empty and not a LeRobot dataset written by "
                             f"cdp-segment; refusing to write into it: choose a new or empty directory\n")
    assert _files(out) == {"notes/todo.txt": b"mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no build directory left beside it


def _lerobot_frames(out: Path) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    info = json.loads((out / "meta/info.json").read_text())
    data = pd.concat([pd.read_parquet(p) for p in sorted(out.glob("data/*/*.parquet"))], ignore_index=True)
    episodes = pd.concat([pd.read_parquet(p) for p in sorted(out.glob("meta/episodes/*/*.parquet"))],
                         ignore_index=True)
    return info, data, episodes


def _video_frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.grab():
        count += 1
    return count


@pytest.mark.parametrize("atomic_exchange", [True, False])
def test_lerobot_export_adds_to_its_own_dataset_keeping_every_old_file(tmp_path, monkeypatch, atomic_exchange):
    import cdp_data.lerobot_export as lerobot_export

    if not atomic_exchange:  # a system without renameat2: the old dataset is renamed aside, then removed
        monkeypatch.setattr(lerobot_export, "_exchange", lambda a, b: False)
    first = [_episode(tmp_path / "runs" / f"a_s00000{i}.mcap", seconds=1.8 + i) for i in range(2)]
    later = _episode(tmp_path / "more" / "a_s000000.mcap", seconds=2.4)  # the same file name as a first one
    out = tmp_path / "out"
    assert _segment(*first, "--out", out, "--format", "lerobot").exit_code == 0
    (out / "notes").mkdir()
    (out / "notes" / "todo.txt").write_text("mine")
    (tmp_path / ".out.tmp").mkdir()  # the name today's exporter used for its build directory
    (tmp_path / ".out.tmp" / "keep.txt").write_text("mine too")
    old = _files(out)

    result = _segment(later, *first, "--out", out, "--format", "lerobot")
    assert result.exit_code == 0, result.output
    assert "1 episodes added (25 rows at 10 Hz)" in result.output and "2 already in the dataset" in result.output
    new = _files(out)
    rewritten = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}
    assert {k: v for k, v in new.items() if k in old and k not in rewritten} == \
        {k: v for k, v in old.items() if k not in rewritten}  # old data, videos, episode table, notes: as they were
    assert (tmp_path / ".out.tmp" / "keep.txt").read_text() == "mine too"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.tmp", "more", "out", "runs"]

    info, data, episodes = _lerobot_frames(out)
    assert info["total_episodes"] == 3 and info["total_frames"] == len(data) == 19 + 29 + 25
    assert episodes["episode_index"].tolist() == [0, 1, 2] and episodes["length"].tolist() == [19, 29, 25]
    assert data["index"].tolist() == list(range(len(data)))
    assert sorted(data["episode_index"].unique()) == [0, 1, 2]
    added = episodes.iloc[2]
    assert (added["data/file_index"], added["videos/observation.images.wrist/file_index"]) == (1, 1)
    assert added["videos/observation.images.wrist/from_timestamp"] == 0.0
    assert added["dataset_from_index"] == 48 and added["dataset_to_index"] == 73
    for file_index, frames in ((0, 48), (1, 25)):
        video = out / info["video_path"].format(video_key="observation.images.wrist", chunk_index=0,
                                                file_index=file_index)
        assert _video_frame_count(video) == frames
    stats = json.loads((out / "meta/stats.json").read_text())
    state = np.stack(data["observation.state"].to_numpy())
    assert stats["observation.state"]["count"] == [73]
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), atol=1e-6)


def test_lerobot_replace_flag_rebuilds_the_dataset_but_keeps_what_is_not_part_of_it(tmp_path):
    first = [_episode(tmp_path / "runs" / f"a_s00000{i}.mcap") for i in range(2)]
    out = tmp_path / "out"
    assert _segment(*first, "--out", out, "--format", "lerobot").exit_code == 0
    (out / "README.md").write_text("mine")
    result = _segment(first[0], "--out", out, "--format", "lerobot", "--replace")
    assert result.exit_code == 0, result.output
    info, data, _ = _lerobot_frames(out)
    assert info["total_episodes"] == 1 and len(data) == 21
    assert (out / "README.md").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "runs"]
    shards = _segment(first[0], "--out", tmp_path / "ds", "--replace")
    assert shards.exit_code == 2
    assert "cdp-segment: error: --replace applies to --format lerobot only" in shards.stderr


def test_interrupted_lerobot_export_leaves_the_old_dataset_as_it_was(tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert _segment(_episode(tmp_path / "runs" / "a_s000000.mcap"), "--out", out, "--format", "lerobot").exit_code == 0
    old = _files(out)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pd.DataFrame, "to_parquet", killed)
    result = _segment(_episode(tmp_path / "runs" / "b_s000000.mcap"), "--out", out, "--format", "lerobot")
    assert result.exit_code != 0
    assert _files(out) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "runs"]


def test_lerobot_export_refuses_to_start_afresh_beside_the_dataset_an_interrupted_swap_set_aside(tmp_path):
    out = tmp_path / "out"
    assert _segment(_episode(tmp_path / "runs" / "a_s000000.mcap"), "--out", out, "--format", "lerobot").exit_code == 0
    aside = tmp_path / ".out.abc123.previous"
    out.rename(aside)  # where a kill between the two renames of the fallback swap leaves it
    result = _segment(tmp_path / "runs", "--out", out, "--format", "lerobot")
    assert result.exit_code == 2 and not out.exists()
    assert result.stderr == (f"cdp-segment: error: {out}: missing, and an interrupted export left the previous "
                             f"dataset in {aside}: move it back to {out} (or delete it) first\n")


def test_lerobot_export_from_before_the_marker_is_only_replaced_never_appended_to(tmp_path):
    out = tmp_path / "out"
    episode = _episode(tmp_path / "runs" / "a_s000000.mcap")
    assert _segment(episode, "--out", out, "--format", "lerobot").exit_code == 0
    info = json.loads((out / "meta/info.json").read_text())
    del info["contactdp"]  # as today's exporter writes it
    (out / "meta/info.json").write_text(json.dumps(info))
    old = _files(out)
    result = _segment(episode, "--out", out, "--format", "lerobot")
    assert result.exit_code == 2 and _files(out) == old
    assert result.stderr == (f"cdp-segment: error: {out / 'meta/info.json'}: written by an older cdp-segment that "
                             f"did not record its sources; rebuild it with --replace\n")
    assert _segment(episode, "--out", out, "--format", "lerobot", "--replace").exit_code == 0
    assert json.loads((out / "meta/info.json").read_text())["contactdp"]["sources"] == [str(episode.resolve())]


# ----------------------------------------------------------------- shards (items 1, 2)

def test_shard_writer_refuses_foreign_nonempty_dir(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = _segment(_episode(tmp_path / "a_s000000.mcap"), "--out", out)
    assert result.exit_code == 2
    assert result.stderr == (f"cdp-segment: error: {out}: not empty and not a cdp-segment dataset (no manifest.json); "
                             f"refusing to write into it: choose a new or empty directory\n")
    assert _files(out) == {"notes.txt": b"mine"}


def test_shard_dataset_whose_first_run_was_killed_before_its_manifest_can_be_written_again(tmp_path, monkeypatch):
    import cdp_data.shards as shards

    out = tmp_path / "out"
    episode = _episode(tmp_path / "a_s000000.mcap")
    real = shards._atomic_write

    def crash_on_manifest(path, write):
        if path.name == "manifest.json":
            raise KeyboardInterrupt
        real(path, write)

    monkeypatch.setattr(shards, "_atomic_write", crash_on_manifest)
    assert _segment(episode, "--out", out).exit_code != 0
    assert (out / "data").is_dir() and not (out / "manifest.json").exists()
    monkeypatch.setattr(shards, "_atomic_write", real)
    result = _segment(episode, "--out", out)
    assert result.exit_code == 0, result.output
    assert len(json.loads((out / "manifest.json").read_text())["episodes"]) == 1


def test_episodes_with_the_same_file_name_get_labels_of_their_own(tmp_path):
    short = _episode(tmp_path / "v" / "te_mini_umnl_6_s000000.mcap", seconds=1.8)
    long = _episode(tmp_path / "vf" / "te_mini_umnl_6_s000000.mcap", seconds=2.8)
    out = tmp_path / "ds"
    result = _segment(short.parent, long.parent, "--out", out)
    assert result.exit_code == 0, result.output
    episodes = json.loads((out / "manifest.json").read_text())["episodes"]
    assert [e["length"] for e in episodes] == [19, 29]
    assert len({e["labels"] for e in episodes}) == 2
    for e in episodes:
        labels = pq.read_table(out / e["labels"])
        assert labels.num_rows == e["length"]
        rows = pq.read_table(out / e["shard"]).to_pandas().query(f"episode_index == {e['episode_index']}")
        assert labels.column("phase").to_pylist() == rows["phase"].astype(str).tolist()


def test_interrupted_segment_run_changes_no_file_of_the_old_dataset(tmp_path, monkeypatch):
    import cdp_data.shards as shards

    out = tmp_path / "ds"
    assert _segment(_episode(tmp_path / "v" / "e_s000000.mcap", seconds=1.8), "--out", out).exit_code == 0
    old = _files(out)
    real = shards._atomic_write

    def crash_on_manifest(path, write):
        if path.name == "manifest.json":
            raise KeyboardInterrupt
        real(path, write)

    monkeypatch.setattr(shards, "_atomic_write", crash_on_manifest)
    same_name = _episode(tmp_path / "vf" / "e_s000000.mcap", seconds=2.8)
    assert _segment(same_name, "--out", out).exit_code != 0
    assert {k: v for k, v in _files(out).items() if k in old} == old


def test_a_file_the_dataset_lists_is_never_overwritten_by_a_new_episode(tmp_path):
    out = tmp_path / "ds"
    assert _segment(_episode(tmp_path / "v" / "e_s000000.mcap"), "--out", out).exit_code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    legacy = "labels/episode-000001.parquet"  # what an older cdp-segment named the labels of "episode-000001.mcap"
    (out / manifest["episodes"][0]["labels"]).rename(out / legacy)
    manifest["episodes"][0]["labels"] = legacy
    (out / "manifest.json").write_text(json.dumps(manifest))
    old = _files(out)
    result = _segment(_episode(tmp_path / "vf" / "e_s000000.mcap"), "--out", out)
    assert result.exit_code == 2
    assert result.stderr == f"cdp-segment: error: {out / legacy}: already part of the dataset; not overwritten\n"
    assert _files(out) == old


# ----------------------------------------------------------------- image shapes (item 7)

@pytest.mark.parametrize("fmt", ["parquet", "lerobot"])
def test_episode_with_another_image_size_is_skipped_and_the_dataset_keeps_its_shape(tmp_path, fmt):
    small = _episode(tmp_path / "runs" / "small_s000000.mcap")
    big = _episode(tmp_path / "runs" / "big_s000000.mcap", size=(48, 64))
    out = tmp_path / "out"
    reason = ("skipped big_s000000.mcap: observation.images.wrist is 48x64x3 (height x width x channels), "
              "the dataset's is 32x32x3")
    together = _segment(small, big, "--out", out, "--format", fmt)  # in one run
    assert together.exit_code == 0, together.output
    assert "1 episodes added" in together.output and reason in together.output
    later = _segment(big, "--out", out, "--format", fmt)  # into the dataset made before
    assert later.exit_code == 1 and reason in later.output
    if fmt == "parquet":
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["features"]["observation.images.wrist"]["shape"] == [32, 32, 3]
        assert len(manifest["episodes"]) == 1
    else:
        info = json.loads((out / "meta/info.json").read_text())
        assert info["features"]["observation.images.wrist"]["shape"] == [32, 32, 3] and info["total_episodes"] == 1


# ----------------------------------------------------------------- nothing added (item 10), recovery (item 9)

def test_segment_exits_nonzero_when_no_episode_could_be_used(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "zero_s000000.mcap").write_bytes(b"")
    out = tmp_path / "ds"
    result = _segment(runs, "--out", out)
    assert result.exit_code == 1
    assert "skipped zero_s000000.mcap: empty file (0 bytes)" in result.stdout and "->" not in result.stdout
    assert result.stderr == (f"cdp-segment: error: no episode added to {out}: "
                             f"none of the 1 episode files could be used\n")
    assert not out.exists()
    episode = _episode(runs / "a_s000000.mcap")
    assert _segment(episode, "--out", out).exit_code == 0
    again = _segment(episode, "--out", out)
    assert again.exit_code == 0 and f"0 episodes added to {out}; 1 already in the dataset\n" in again.stdout


@pytest.mark.parametrize("fmt", ["parquet", "lerobot"])
def test_episode_recovered_from_a_truncated_file_is_reported_as_added_with_the_readers_note(tmp_path, fmt):
    whole = _episode(tmp_path / "whole" / "cut_s000000.mcap", seconds=3.0)
    cut = tmp_path / "runs" / "cut_s000000.mcap"
    cut.parent.mkdir()
    data = whole.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.99)])
    recovery = read_episode(cut).recovery
    assert recovery
    result = _segment(cut, "--out", tmp_path / "out", "--format", fmt)
    assert result.exit_code == 0, result.output
    assert "1 episodes added" in result.output and "skipped" not in result.output
    assert f"added cut_s000000.mcap: {recovery}\n" in result.output
