"""Real robot bags end to end (issue 28): rosbag2 folders, a robot's conventions and thresholds in one
settings file, outcomes and actions from poses, and the worked example of docs/robot_bags.md run as written.

The bags are written here by rosbags, as another team's recorder would: its own topic names, a raw
``bgr8`` camera at 15 Hz, the wrench at 250 Hz with the sensor's z pointing down, the TCP at 125 Hz,
no action or target topic, an unrelated joint-state topic, split into files or zstd-compressed.
"""

import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from ruamel.yaml import YAML

from cdp_data import ros2
from cdp_data.errors import EpisodeFileError, TopicMapError
from cdp_data.inspect_cli import main as inspect_main
from cdp_data.mcap_reader import read_episode
from cdp_data.mcap_writer import EpisodeWriter
from cdp_data.metrics import episode_metrics
from cdp_data.report_cli import main as report_main
from cdp_data.robot import load_robot_settings
from cdp_data.segment import SegmentConfig, segment_episode
from cdp_data.segment_cli import main as segment_main
from cdp_data.topics import topic_map_from_tables

DOC = Path(__file__).parents[2] / "docs" / "robot_bags.md"
CLIS = {"cdp-inspect": inspect_main, "cdp-segment": segment_main, "cdp-report": report_main}

# The bag's known timing (s from its start) and geometry (world frame, m).
CONTACT_S, RELEASE_S, MATED_S, END_S = 1.0, 2.0, 2.8, 3.0
START_Z, TOP_Z, MATED_Z = 0.0300, 0.0200, 0.0131
PRESS_N, INSERT_N = 2.0, 0.8
TOPICS = {"wrench": ("/ur/wrench", "geometry_msgs/msg/WrenchStamped"),
          "tcp": ("/ur/tcp_pose", "geometry_msgs/msg/PoseStamped"),
          "camera": ("/realsense/color/image_raw", "sensor_msgs/msg/Image"),
          "joints": ("/ur/joint_states", "sensor_msgs/msg/JointState")}
SENSOR_Z_DOWN = np.array([1, -1, -1, 1, -1, -1])  # the sensor turned 180° about x: y and z point the other way
ROBOT_TOPICS = ('[topics.wrench]\ntopic = "/ur/wrench"\naxes = ["x", "-y", "-z"]\n[topics.tcp_pose]\n'
                'topic = "/ur/tcp_pose"\n[topics.wrist_image]\ntopic = "/realsense/color/image_raw"\n')


def _stamp(t_s: float) -> int:
    return ros2.STAMP_BASE_NS + round(t_s * 1e9)


def tcp_position(t_s: float, mated_z: float = MATED_Z) -> np.ndarray:
    """Down to the socket, aligned on it (0.5 mm in x) while pressing, then inserted down to ``mated_z``."""
    x = 0.4005 - 0.0005 * np.clip((t_s - CONTACT_S) / (RELEASE_S - CONTACT_S), 0, 1)
    if t_s < CONTACT_S:
        z = START_Z - (START_Z - TOP_Z) * t_s / CONTACT_S
    elif t_s < RELEASE_S:
        z = TOP_Z
    else:
        z = TOP_Z - (TOP_Z - mated_z) * min((t_s - RELEASE_S) / (MATED_S - RELEASE_S), 1.0)
    return np.array([x, 0.0, z])


def pressing_force_n(t_s: float) -> float:
    return 0.0 if t_s < CONTACT_S else PRESS_N if t_s < RELEASE_S else INSERT_N


def _messages(seed: int, mated_z: float, outcome: str | None) -> list[tuple[str, float, object]]:
    """(stream, stamp in s, message) of the whole episode, in stamp order."""
    rng = np.random.default_rng(seed)
    types = ros2.typestore().types
    out = []
    for k in range(int(END_S * 250)):
        t = k / 250
        wrench = np.array([0.0, 0.0, pressing_force_n(t), 0.0, 0.0, 0.0])
        wrench += rng.normal(0.0, [0.02, 0.02, 0.02, 0.001, 0.001, 0.001])
        out.append(("wrench", t, ros2.wrench_stamped(_stamp(t), "ft_sensor", wrench * SENSOR_Z_DOWN)))
    for k in range(int(END_S * 125)):
        t = k / 125
        out.append(("tcp", t, ros2.pose_stamped(_stamp(t), "base", tcp_position(t, mated_z))))
        out.append(("joints", t, types["sensor_msgs/msg/JointState"](
            header=ros2.header(_stamp(t), ""), name=["shoulder"], position=np.array([t]), velocity=np.zeros(1),
            effort=np.zeros(1))))
    for k in range(int(END_S * 15)):
        t = k / 15
        bgr = np.zeros((24, 32, 3), np.uint8)
        bgr[..., 0] = 200  # blue, so a swapped channel order shows
        out.append(("camera", t, types["sensor_msgs/msg/Image"](
            header=ros2.header(_stamp(t), "camera"), height=24, width=32, encoding="bgr8", is_bigendian=0, step=96,
            data=bgr.ravel())))
    if outcome is not None:
        out.append(("outcome", END_S, ros2.string(outcome)))
    return sorted(out, key=lambda m: m[1])


def write_bag(folder: Path, *, split_at_s: float | None = None, compression: CompressionMode | None = None,
              seed: int = 0, mated_z: float = MATED_Z, outcome_topic: str | None = None,
              custom: dict | None = None) -> Path:
    """The episode as a rosbag2 bag folder written by rosbags (MCAP storage), split into two files at
    ``split_at_s`` the way ``ros2 bag record --max-bag-duration`` splits: one metadata.yaml listing both."""
    messages = _messages(seed, mated_z, "success" if outcome_topic else None)
    topics = {**TOPICS, "outcome": (outcome_topic, "std_msgs/msg/String")} if outcome_topic else TOPICS
    bounds = [0.0, END_S + 1] if split_at_s is None else [0.0, split_at_s, END_S + 1]
    parts = []
    for i in range(len(bounds) - 1):
        part = folder.parent / f"{folder.name}.part{i}"
        writer = Writer(part, version=9, storage_plugin=StoragePlugin.MCAP)
        if compression is not None:
            writer.set_compression(compression, CompressionFormat.ZSTD)
        for key, value in (custom or {}).items():
            writer.set_custom_data(key, value)
        with writer:
            connections = {kind: writer.add_connection(topic, msgtype, typestore=ros2.typestore())
                           for kind, (topic, msgtype) in topics.items()}
            for kind, t, message in messages:
                if bounds[i] <= t < bounds[i + 1]:  # logged 2 ms after the sensor stamped it
                    writer.write(connections[kind], _stamp(t) + 2_000_000, ros2.serialize(message))
        parts.append(part)
    if len(parts) == 1:
        return parts[0].rename(folder)
    yaml = YAML(typ="safe")
    folder.mkdir()
    infos = []
    for i, part in enumerate(parts):
        info = yaml.load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (storage,) = info["relative_file_paths"]
        name = f"{folder.name}_{i}" + (".mcap.zstd" if storage.endswith(".zstd") else ".mcap")
        (part / storage).rename(folder / name)
        info["files"][0]["path"] = name
        infos.append(info)
        shutil.rmtree(part)
    merged = dict(infos[0], relative_file_paths=[i["files"][0]["path"] for i in infos],
                  files=[i["files"][0] for i in infos], message_count=sum(i["message_count"] for i in infos))
    end = max(i["starting_time"]["nanoseconds_since_epoch"] + i["duration"]["nanoseconds"] for i in infos)
    merged["duration"] = {"nanoseconds": end - merged["starting_time"]["nanoseconds_since_epoch"]}
    merged["topics_with_message_count"] = [dict(t, message_count=sum(i["topics_with_message_count"][j]["message_count"]
                                                                      for i in infos))
                                           for j, t in enumerate(infos[0]["topics_with_message_count"])]
    with (folder / "metadata.yaml").open("w") as f:
        yaml.dump({"rosbag2_bagfile_information": merged}, f)
    return folder


def _robot(tmp_path: Path, text: str = ROBOT_TOPICS, name: str = "robot.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _one_error_line(stderr: str, prefix: str) -> str:
    assert stderr.count("\n") == 1 and stderr.startswith(prefix), stderr
    return stderr.strip()


@pytest.fixture(scope="module")
def plain_bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("plain") / "insertion_000")


@pytest.fixture(scope="module")
def topics(tmp_path_factory):
    return load_robot_settings(_robot(tmp_path_factory.mktemp("robot"))).topic_map


# ----------------------------------------------------------------------------- item 1: bags as rosbag2 knows them


def test_a_bag_split_into_two_files_is_one_episode(tmp_path, plain_bag, topics):
    split = write_bag(tmp_path / "split", split_at_s=1.5)
    assert sorted(p.name for p in split.iterdir()) == ["metadata.yaml", "split_0.mcap", "split_1.mcap"]
    episode, whole = read_episode(split, topics), read_episode(plain_bag, topics)
    for key in ("wrench", "tcp_pose"):
        np.testing.assert_array_equal(episode.series[key].stamps_ns, whole.series[key].stamps_ns)
        np.testing.assert_array_equal(episode.series[key].values, whole.series[key].values)
    assert len(episode.images["wrist_image"]) == 45
    seg = segment_episode(episode, 10.0, SegmentConfig(contact_force_n=1.6, release_force_n=1.2))
    assert seg.phases.count("alignment") == 10  # one alignment, across the split at 1.5 s
    result = CliRunner().invoke(inspect_main, [str(split / "split_1.mcap"), "--topic-map", str(_robot(tmp_path))])
    assert result.exit_code == 1
    assert _one_error_line(result.stderr, "cdp-inspect: error: ") == (
        f"cdp-inspect: error: {split / 'split_1.mcap'}: one of the 2 split files of the rosbag2 bag {split} (see its "
        "metadata.yaml): give the bag folder, which is one episode")


@pytest.mark.parametrize("mode", [CompressionMode.FILE, CompressionMode.MESSAGE])
def test_a_zstd_compressed_bag_reads_as_the_plain_one(tmp_path, plain_bag, topics, mode):
    bag = write_bag(tmp_path / "zstd", compression=mode)
    episode, whole = read_episode(bag, topics), read_episode(plain_bag, topics)
    np.testing.assert_array_equal(episode.series["wrench"].values, whole.series["wrench"].values)
    assert episode.images["wrist_image"].frame(0)[0, 0].tolist() == [0, 0, 200]  # bgr8 read as RGB: blue
    if mode == CompressionMode.MESSAGE:  # its .mcap alone holds compressed messages: refused, never garbage
        alone = next(bag.glob("*.mcap"))
        with pytest.raises(EpisodeFileError, match=rf"^{alone}: its messages are zstd-compressed \(compression_mode: "
                                                   rf"message in {bag / 'metadata.yaml'}\): give the bag folder"):
            read_episode(alone, topics)


def test_a_folder_of_bags_is_one_episode_per_bag_and_a_bare_mcap_is_one_too(tmp_path, plain_bag, topics):
    folder = tmp_path / "bags"
    folder.mkdir()
    write_bag(folder / "a", split_at_s=1.5)
    write_bag(folder / "b", compression=CompressionMode.FILE, seed=1)
    shutil.copy(next(plain_bag.glob("*.mcap")), folder / "c.mcap")  # a bag's only file, out of its folder
    robot = _robot(tmp_path)
    result = CliRunner().invoke(inspect_main, [str(folder), "--robot", str(robot)])
    assert result.exit_code == 0, result.output
    assert re.findall(r"^(\S+): 3\.00 s$", result.stdout, re.M) == [str(folder / n) for n in ("a", "b", "c.mcap")]
    shards = CliRunner().invoke(segment_main, [str(folder), "--robot", str(robot), "--no-tactile",
                                               "--config", str(_robot(tmp_path, "contact_force_n = 1.6\n"
                                                                                "release_force_n = 1.2\n", "t.toml")),
                                               "--out", str(tmp_path / "ds")])
    assert shards.exit_code == 0, shards.output
    assert "3 episodes added (90 rows at 10 Hz)" in shards.output
    for run in (folder / "a", folder / "c.mcap"):  # one bag, or one bare file, is a run of one episode
        report = CliRunner().invoke(report_main, [str(run), "--robot", str(robot), "--out", str(tmp_path / "r")])
        assert report.exit_code == 0, report.output
        assert "1 episodes from 1 run, 0 left out" in report.stdout


def test_a_damaged_bag_folder_is_one_line_naming_it(tmp_path, topics):
    bag = write_bag(tmp_path / "gone", split_at_s=1.5)
    (bag / "gone_1.mcap").unlink()
    with pytest.raises(EpisodeFileError, match=rf"^{bag}: unreadable rosbag2 bag \(ReaderError: Some database files "
                                               "are missing"):
        read_episode(bag, topics)
    result = CliRunner().invoke(segment_main, [str(bag), "--out", str(tmp_path / "ds")])
    assert result.exit_code == 1 and "skipped gone: unreadable rosbag2 bag" in result.output
    assert "Traceback" not in result.output


# ----------------------------------------------------------------------------- item 5: the worked example


def worked_example(text: str) -> list[tuple[str, str]]:
    """The worked example's fenced blocks in order: (kind, body) for toml files, bash commands and their text output."""
    return re.findall(r"```(toml|bash|text)\n(.*?)```", text[text.index("## Worked example"):], re.S)


def run_documented(command: str):
    program, *args = shlex.split(command)
    return CliRunner().invoke(CLIS[Path(program).name], args)


def test_the_worked_example_in_the_docs_runs_as_written(tmp_path, monkeypatch):
    from rerun.chunk import RrdReader

    monkeypatch.chdir(tmp_path)
    write_bag(Path("bags") / "insertion_000", split_at_s=1.5)
    steps = worked_example(DOC.read_text())
    assert [kind for kind, _ in steps].count("bash") == 5
    result = None
    for kind, body in steps:
        if kind == "toml":
            name, _, text = body.partition("\n")
            Path(name.removeprefix("# ")).write_text(text)
        elif kind == "bash":
            result = run_documented(body.strip())
            assert result.exit_code == 0, (body, result.output)
        else:
            printed = iter(result.output.splitlines())
            for line in body.splitlines():  # in this order, each as printed
                assert any(line == out for out in printed), (line, result.output)
    labels = pq.read_table("datasets/robot/labels/episode-000000.parquet").to_pydict()
    starts = {p: round(t, 2) for t, p in reversed(list(zip(labels["timestamp"], labels["phase"], strict=True)))}
    states = []
    for chunk in RrdReader(Path("reports/robot/rrd/bags/insertion_000.rrd")).stream():
        if chunk.entity_path == "/phase" and not chunk.is_static:
            batch = chunk.to_record_batch().to_pydict()
            states += [(s[0], round((t.value - ros2.STAMP_BASE_NS) / 1e9, 2))
                       for s, t in zip(batch["StateChange:state"], batch["sensor_time"], strict=True)]
    mated_s = next(k / 125 for k in range(375) if tcp_position(k / 125)[2] < MATED_Z + 0.0005)  # the TCP's stamps
    truth = {"alignment": CONTACT_S, "insertion": RELEASE_S, "success": mated_s}
    assert states == [("approach", 0.0), *((p, starts[p]) for p in truth)]  # the .rrd agrees with the labels
    for phase, t in truth.items():
        assert 0 < starts[phase] - t < 0.1 + 1e-6, phase  # the first 10 Hz step after the event
    episode_row = Path("reports/robot/episodes.csv").read_text().splitlines()[1]
    assert ",success,mated_height," in episode_row and f",{mated_s:.3f}," in episode_row  # T: the mated TCP stamp


# ----------------------------------------------------------------------------- item 2: the robot's conventions


def test_the_topic_map_turns_the_robots_axes_and_units_into_the_contracts(tmp_path, plain_bag):
    recorded = read_episode(plain_bag, topic_map_from_tables(
        {"wrench": {"topic": "/ur/wrench"}, "tcp_pose": {"topic": "/ur/tcp_pose"},
         "wrist_image": {"topic": "/realsense/color/image_raw"}}, "as recorded"))
    mapped = read_episode(plain_bag, topic_map_from_tables(
        {"wrench": {"topic": "/ur/wrench", "axes": ["x", "-y", "-z"], "torque_axes": ["-y", "x", "z"],
                    "force_units": "mN"},
         "tcp_pose": {"topic": "/ur/tcp_pose", "axes": ["y", "x", "z"], "units": "mm"},
         "wrist_image": {"topic": "/realsense/color/image_raw"}}, "robot.toml"))
    raw, wrench = recorded.series["wrench"].values, mapped.series["wrench"].values
    np.testing.assert_allclose(wrench[:, :3], raw[:, :3] * [1, -1, -1] * 1e-3)
    np.testing.assert_allclose(wrench[:, 3:], np.column_stack([-raw[:, 4], raw[:, 3], raw[:, 5]]))
    tcp = recorded.series["tcp_pose"].values
    np.testing.assert_allclose(mapped.series["tcp_pose"].values, tcp[:, [1, 0, 2]] * 1e-3)
    assert raw[:, 2].min() < -1.9 and wrench[:, 2].max() > 1.9e-3  # the z-down sensor reads + when pressing
    skipped = CliRunner().invoke(segment_main, [str(plain_bag), "--no-tactile", "--topic-map",
                                                str(_robot(tmp_path, ROBOT_TOPICS.replace('axes = ["x", "-y", "-z"]\n',
                                                                                          ""))),
                                                "--out", str(tmp_path / "ds")])
    assert skipped.exit_code == 1
    assert ("skipped insertion_000: never touched the socket (Fz never exceeded z_th1 = 0.8 N); its filtered Fz spans "
            "-2.03 to 0.02 N, negative when pressing: map the sensor's axes onto the contract's, e.g. axes = "
            '["x", "-y", "-z"] in the robot\'s [topics.wrench] table') in skipped.output


@pytest.mark.parametrize(("table", "problem"), [
    ('axes = ["x", "x", "z"]', "'topics.wrench.axes' = ['x', 'x', 'z'] must list x, y and z once each"),
    ('axes = ["x", "y"]', "'topics.wrench.axes' = ['x', 'y'] must list x, y and z once each"),
    ('force_units = "lbf"', "'topics.wrench.force_units' = 'lbf' is not one of 'N', 'mN'"),
    ('units = "N"', "unknown field 'topics.wrench.units' (fields of wrench: topic, axes, force_units, torque_axes, "
                    "torque_units)"),
])
def test_a_bad_convention_is_one_line_naming_the_file_in_every_cli(tmp_path, plain_bag, table, problem):
    path = _robot(tmp_path, f'[topics.wrench]\ntopic = "/ur/wrench"\n{table}\n')
    with pytest.raises(TopicMapError, match=f"^{path}: "):
        load_robot_settings(path)
    for name, main, args in (("cdp-inspect", inspect_main, [str(plain_bag)]),
                             ("cdp-report", report_main, [str(plain_bag), "--out", str(tmp_path / "r")]),
                             ("cdp-segment", segment_main, [str(plain_bag), "--out", str(tmp_path / "ds")])):
        for option in ("--robot", "--topic-map"):
            result = CliRunner().invoke(main, [*args, option, str(path)])
            assert result.exit_code == 2, (name, result.output)
            assert problem in _one_error_line(result.stderr, f"{name}: error: {path}: ")


# ----------------------------------------------------------------------------- item 3: one settings file


@pytest.mark.parametrize(("text", "problem"), [
    ("[segment]\n", "unknown key 'segment' (a robot file has the tables [topics.<stream>], [segmentation], [outcome] "
                    "and [dataset])"),
    ("[segmentation]\nmated_tcp_z_m = 0.01\n", "'segmentation.mated_tcp_z_m': the mated height goes in [outcome]"),
    ("[segmentation]\ncontact_force_n = 1.0\nrelease_force_n = 1.2\n", "release_force_n must be below contact_force_n"),
    ("[outcome]\nmated_height = 0.01\n", "unknown key 'outcome.mated_height'"),
    ("[dataset]\ntactile = 'no'\n", "field 'dataset.tactile' must be true or false, got 'no'"),
])
def test_a_bad_robot_file_is_one_line_naming_it_in_every_cli(tmp_path, plain_bag, text, problem):
    path = _robot(tmp_path, text)
    for name, main, args in (("cdp-inspect", inspect_main, [str(plain_bag)]),
                             ("cdp-report", report_main, [str(plain_bag), "--out", str(tmp_path / "r")]),
                             ("cdp-segment", segment_main, [str(plain_bag), "--out", str(tmp_path / "ds")])):
        result = CliRunner().invoke(main, [*args, "--robot", str(path)])
        assert result.exit_code == 2, (name, result.output)
        assert problem in _one_error_line(result.stderr, f"{name}: error: {path}: ")


def test_a_setting_given_twice_is_refused(tmp_path, plain_bag):
    robot = _robot(tmp_path, ROBOT_TOPICS + "[segmentation]\ncontact_force_n = 1.6\nrelease_force_n = 1.2\n")
    for option, problem in (("--topic-map", "has [topics] already: leave out --topic-map"),
                            ("--config", "has [segmentation] already: leave out --config")):
        result = CliRunner().invoke(segment_main, [str(plain_bag), "--robot", str(robot), option, str(robot),
                                                   "--out", str(tmp_path / "ds")])
        assert result.exit_code == 2 and problem in _one_error_line(result.stderr, f"cdp-segment: error: {robot}: ")


def test_mated_means_the_same_in_the_labels_and_the_report(tmp_path):
    """The TCP ends 0.3 mm above the mated height: within the segmentation's margin, so both say success."""
    run = tmp_path / "bags"
    run.mkdir()
    write_bag(run / "shallow", mated_z=MATED_Z + 0.0003)
    (run / "episodes.toml").write_text(f"mated_tcp_z_m = {MATED_Z}\n")
    robot = _robot(tmp_path, ROBOT_TOPICS + "[segmentation]\ncontact_force_n = 1.6\nrelease_force_n = 1.2\n"
                                            "[dataset]\ntactile = false\n")
    shards = CliRunner().invoke(segment_main, [str(run), "--robot", str(robot), "--out", str(tmp_path / "ds")])
    assert shards.exit_code == 0, shards.output
    phases = pq.read_table(tmp_path / "ds" / "labels" / "episode-000000.parquet").column("phase").to_pylist()
    report = CliRunner().invoke(report_main, [str(run), "--robot", str(robot), "--out", str(tmp_path / "r")])
    assert report.exit_code == 0, report.output
    assert phases[-1] == "success" and "1.000 (1/1)" in report.stdout
    episode = read_episode(run / "shallow", load_robot_settings(robot).topic_map)
    assert episode_metrics(episode, "run", {"mated_tcp_z_m": MATED_Z}).outcome == "success"  # not z <= mated


# ----------------------------------------------------------------------------- item 4: outcomes, actions, modalities


def test_an_outcome_comes_from_the_metadata_the_sidecar_a_topic_or_the_robots_rule(tmp_path):
    run = tmp_path / "bags"
    run.mkdir()
    write_bag(run / "said_in_metadata", custom={"outcome": "failure", "termination_reason": "jammed"})
    write_bag(run / "said_in_sidecar", seed=1)
    write_bag(run / "said_on_a_topic", seed=2, outcome_topic="/task/result")
    write_bag(run / "judged_by_height", seed=3)
    (run / "episodes.toml").write_text('[episodes."said_in_sidecar"]\noutcome = "failure"\n'
                                       'termination_reason = "operator_stop"\n')
    robot = _robot(tmp_path, ROBOT_TOPICS + '[topics.outcome]\ntopic = "/task/result"\n'
                                            f"[outcome]\nmated_tcp_z_m = {MATED_Z}\n")
    result = CliRunner().invoke(report_main, [str(run), "--robot", str(robot), "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    rows = {Path(r.split(",")[0]).name: r for r in (tmp_path / "r" / "episodes.csv").read_text().splitlines()[1:]}
    assert ",failure,jammed,metadata," in rows["said_in_metadata"]
    assert ",failure,operator_stop,sidecar," in rows["said_in_sidecar"]
    assert ",success,success,topic," in rows["said_on_a_topic"]
    assert ",success,mated_height,mated height," in rows["judged_by_height"]
    assert "0.500 (2/4)" in result.stdout


def _sim_like(path: Path, *, target: bool) -> Path:
    """One second of a contact at 0.3–0.6 s, without an action stream; the target (if any) leads the TCP down."""
    writer = EpisodeWriter(path)
    png = __import__("cv2").imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    for k in range(101):
        t = ros2.STAMP_BASE_NS + k * 10_000_000
        fz = 2.0 if 30 <= k < 60 else 0.0
        writer.write("wrench", ros2.wrench_stamped(t, "ft", np.array([0, 0, fz, 0, 0, 0.0])), t)
        writer.write("tcp_pose", ros2.pose_stamped(t, "world", np.array([0, 0, 0.02 - 0.0001 * k])), t)
        if k % 10 == 0:
            writer.write("wrist_image", ros2.compressed_image(t, "cam", "png", png), t)
            if target:
                writer.write("target_pose", ros2.pose_stamped(t, "world", np.array([0, 0, 0.019 - 0.0002 * k])), t)
    return writer.finish()


def test_a_bag_without_actions_gets_the_increments_of_its_poses_and_says_so_never_zeros(tmp_path):
    run = tmp_path / "run"
    _sim_like(run / "with_target.mcap", target=True)
    _sim_like(run / "tcp_only.mcap", target=False)
    result = CliRunner().invoke(segment_main, [str(run), "--no-tactile", "--out", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    table = pq.read_table(tmp_path / "ds" / "data" / "shard-00000.parquet").to_pydict()
    actions = np.array(table["action"]).reshape(2, -1, 3)  # tcp_only, then with_target
    np.testing.assert_allclose(actions[0, :-1, 2], -0.001, rtol=1e-4)  # the TCP's 0.1 mm per 10 ms, per 0.1 s step
    np.testing.assert_allclose(actions[1, :-1, 2], -0.002, rtol=1e-4)  # the target's
    assert not actions[:, -1].any()  # the final observation commands nothing
    lines = result.output.splitlines()
    assert ("note: actions are the increments of consecutive target_pose samples (/target_pose), for want of an "
            "action stream (/action), in 1 episode: with_target.mcap") in lines
    assert ("note: actions are the increments of consecutive tcp_pose samples (/tcp_pose), for want of an action "
            "stream (/action), in 1 episode: tcp_only.mcap") in lines
    assert ("note: observation.state's target is the TCP, for want of a target_pose stream (/target_pose), in 1 "
            "episode: tcp_only.mcap") in lines


def test_a_missing_modality_is_reported_once_for_all_the_episodes_it_concerns(tmp_path):
    run = tmp_path / "run"
    for name in ("a", "b"):
        _sim_like(run / f"{name}.mcap", target=True)
    result = CliRunner().invoke(segment_main, [str(run), "--out", str(tmp_path / "ds")])
    assert result.exit_code == 1
    assert [line for line in result.output.splitlines() if line.startswith("skipped")] == [
        "skipped 2 episodes without tactile_left_image (/tactile/left/image/compressed): a.mcap, b.mcap; a robot "
        "without tactile pads: --no-tactile, or tactile = false in the [dataset] table of its --robot file"]
    robot = _robot(tmp_path, "[dataset]\ntactile = false\n")
    chosen = CliRunner().invoke(segment_main, [str(run), "--robot", str(robot), "--out", str(tmp_path / "ds")])
    assert chosen.exit_code == 0 and "2 episodes added" in chosen.output
