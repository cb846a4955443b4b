import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cdp_data import ros2
from cdp_data.errors import EpisodeFileError, TopicMapError
from cdp_data.mcap_reader import read_episode
from cdp_data.mcap_writer import EpisodeWriter
from cdp_data.recorder import EpisodeRecorder, stamp_ns
from cdp_data.topics import CONTRACT, ROBOT_STREAMS, STREAMS, VIEWER_STREAMS, load_topic_map
from cdp_sim.config import load_sim_config
from cdp_sim.demonstrator import ScriptedDemonstrator, make_scripted_driver
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import Transition, run_episode

# The sim truth of mechanisms simulator v1 does not model: the latch, and a grasp that can slip.
V2_TRUTH_STREAMS = ("latch", "grasp_slip", "grasp_slip_force")


class Capture:
    def __init__(self):
        self.reset = None
        self.steps: list[Transition] = []

    def on_reset(self, obs, info):
        self.reset = (obs, info)

    def on_step(self, step):
        self.steps.append(step)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One scripted episode recorded to MCAP, with the observations it was made from."""
    env = InsertionEnv("te_mini_umnl_6")
    path = tmp_path_factory.mktemp("rec") / "episode.mcap"
    recorder = EpisodeRecorder(path, "scripted", thresholds={"contact_force_n": 0.8})
    capture = Capture()
    result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), 5, observers=[recorder, capture])
    recorder.finish(result, env.cfg)
    return path, capture, result


def _record_v2(path: Path, seed: int, t_max_s: float | None = None):
    cfg = load_sim_config("v2")
    if t_max_s is not None:
        cfg = replace(cfg, task=replace(cfg.task, t_max_s=t_max_s))
    env = InsertionEnv("te_mini_umnl_6", cfg)
    recorder, capture = EpisodeRecorder(path, "scripted:v2"), Capture()
    result = run_episode(env, make_scripted_driver(env, "v2"), seed, observers=[recorder, capture])
    recorder.finish(result, cfg)
    env.close()
    return path, capture, result


@pytest.fixture(scope="module")
def recorded_v2(tmp_path_factory):
    """One whole simulator-v2 scripted episode (latched at its end), with the observations it was made from."""
    return _record_v2(tmp_path_factory.mktemp("rec_v2") / "episode.mcap", 500_000)


def test_episode_round_trips_through_mcap(recorded):
    path, capture, result = recorded
    episode = read_episode(path)
    assert episode.recovery is None
    obs0, _ = capture.reset
    observations = [obs0] + [s.next_obs for s in capture.steps]
    # Policy-rate streams: one sample per observation.
    wrist = episode.images["wrist_image"]
    assert len(wrist) == len(observations)
    for i, obs in enumerate(observations):
        jpeg_error = np.abs(wrist.frame(i).astype(int) - obs["wrist_rgb"].astype(int)).mean()
        assert jpeg_error < 3.0
        np.testing.assert_array_equal(episode.images["tactile_left_image"].frame(i), obs["tactile_left"])
        np.testing.assert_array_equal(episode.images["tactile_right_depth"].frame(i), obs["tactile_right_depth"])
    np.testing.assert_allclose(episode.series["target_pose"].values, [o["target_pos"] for o in observations])
    np.testing.assert_allclose(episode.series["action"].values, [s.action for s in capture.steps])
    assert episode.labels["phase"].values == [s.phase for s in capture.steps]
    # The simulator's ground truth of the plug in hand, one pose per observation, in the gripper frame.
    _, info0 = capture.reset
    truth = [info0["privileged"]] + [s.next_info["privileged"] for s in capture.steps]
    np.testing.assert_allclose(episode.series["plug_in_hand"].values, [t["plug_in_gripper_m"] for t in truth])
    assert np.ptp(episode.series["plug_in_hand"].values[:, 0]) > 1e-6  # the gels let it move
    # Controller-rate streams: every sample, stamped with its sensor time.
    wrench = np.concatenate([[obs0["wrench"]]] + [s.next_info["wrench_samples"] for s in capture.steps])
    np.testing.assert_allclose(episode.series["wrench"].values, wrench)
    times = np.concatenate([[0.0]] + [s.next_info["sample_times_s"] for s in capture.steps])
    np.testing.assert_array_equal(episode.series["wrench"].stamps_ns, [stamp_ns(t) for t in times])
    meta = episode.metadata
    assert meta["connector"] == "te_mini_umnl_6" and meta["seed"] == 5 and meta["driver"] == "scripted"
    assert meta["outcome"] == ("success" if result.success else "failure")
    assert meta["termination_reason"] == result.termination_reason
    assert set(meta["randomization"]) >= {"socket_offset_m", "grasp_across_m", "grasp_tilt_rad"}
    assert meta["thresholds"] == {"contact_force_n": 0.8} and "physics" in meta["sim_config"]


def test_synchronized_steps_hold_the_latest_sample(recorded):
    episode = read_episode(recorded[0])
    steps = episode.synchronized(10.0)
    wrench = episode.series["wrench"]
    for k in (0, 3, len(steps) - 1):
        t = steps.times_ns[k]
        expected = wrench.values[np.flatnonzero(wrench.stamps_ns <= t)[-1]]
        np.testing.assert_array_equal(steps.values("wrench")[k], expected)
    # The high-rate wrench stays available at its own rate (500 Hz: 50 samples per 0.1 s).
    assert len(steps.window("wrench", 5, 0.1)) == 50


def test_an_independent_ros2_reader_deserializes_every_message(recorded):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.EMPTY)  # nothing known in advance: types come from the file's schemas
    count = 0
    with Reader(recorded[0]) as reader:
        for connection in reader.connections:
            typestore.register(get_types_from_msg(connection.msgdef.data, connection.msgtype))
            assert connection.ext.offered_qos_profiles, connection.topic
        topics = {c.topic for c in reader.connections}
        written = [s for key, s in CONTRACT.items() if key not in V2_TRUTH_STREAMS]
        assert topics == {s.topic for s in (*written, *VIEWER_STREAMS.values(), ROBOT_STREAMS["outcome"])}
        for connection, _, raw in reader.messages():
            message = typestore.deserialize_cdr(raw, connection.msgtype)
            assert message.__msgtype__ == connection.msgtype
            count += connection.topic in {spec.topic for spec in CONTRACT.values()}
    episode = read_episode(recorded[0])
    ours = sum(len(s.values) for s in episode.series.values()) + sum(len(s) for s in episode.images.values())
    assert count == ours + len(episode.labels["phase"].values) > 1000


def test_v2_episode_records_the_latch_and_the_grasp_per_observation(recorded_v2):
    path, capture, result = recorded_v2
    episode = read_episode(path)
    infos = [capture.reset[1]] + [s.next_info for s in capture.steps]
    observed = episode.images["wrist_image"].stamps_ns
    for key in V2_TRUTH_STREAMS:
        np.testing.assert_array_equal(episode.series[key].stamps_ns, observed)  # one per observation
    # The latch clicks in once, at the end of a latched demo, and never opens again.
    latch = episode.series["latch"].values
    assert result.success and result.latched and episode.metadata["latched"] is True
    assert latch.tolist() == [info["latched"] for info in infos]
    assert not latch[0] and latch[-1] and np.all(np.diff(latch.astype(int)) >= 0)
    # The slip over the pad surface (the gripper's x and z), as the simulator had it at each observation.
    slip = episode.series["grasp_slip"].values
    np.testing.assert_array_equal(slip[:, [0, 2]], [info["privileged"]["slip_m"] for info in infos])
    assert not slip[:, 1].any() and np.abs(slip).max() > 0
    # The force at which it slips: the profile's, scaled by the episode's drawn grip force, all episode long.
    meta = episode.metadata
    drawn = meta["sim_config"]["physics"]["grasp_slip_force_n"] * meta["randomization"]["grip_force_scale"]
    np.testing.assert_allclose(episode.series["grasp_slip_force"].values, drawn, rtol=1e-12)
    assert meta["randomization"]["grip_force_scale"] != 1.0


def test_v1_episode_has_no_latch_or_grasp_slip_streams(recorded):
    episode = read_episode(recorded[0])
    assert not any(episode.has(key) for key in V2_TRUTH_STREAMS)
    _, info0 = recorded[1].reset
    assert "latched" not in info0 and "slip_m" not in info0["privileged"]


def test_same_seed_writes_the_same_v2_file(tmp_path):
    first, _, _ = _record_v2(tmp_path / "a.mcap", 500_001, t_max_s=0.5)
    second, _, _ = _record_v2(tmp_path / "b.mcap", 500_001, t_max_s=0.5)
    assert read_episode(first).has("latch")
    assert first.read_bytes() == second.read_bytes()


def test_every_stream_has_its_row_in_the_topic_contract():
    contract = (Path(__file__).parents[2] / "docs" / "topics.md").read_text()
    for spec in STREAMS.values():
        types = " or ".join(f"`{t}`" for t in spec.types)
        assert (f"| `{spec.key}` | `{spec.topic}` | {types} | {spec.rate} | {'yes' if spec.required else 'no'} |"
                in contract), spec.key


def _write_foreign_bag(directory: Path) -> Path:
    """A 'real robot' bag written by rosbags: own topic names, raw rgb8 images, a 1 kHz wrench."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    types = ("sensor_msgs/msg/Image", "geometry_msgs/msg/WrenchStamped", "geometry_msgs/msg/PoseStamped")
    with Writer(directory, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {name: writer.add_connection(topic, name, typestore=typestore)
                 for topic, name in zip(("/camera/color/image_raw", "/ati/ft", "/robot/tcp"), types, strict=True)}
        for i in range(200):  # 0.2 s of wrench at 1 kHz, camera at 30 Hz
            t = ros2.STAMP_BASE_NS + i * 1_000_000
            wrench = ros2.wrench_stamped(t, "ft", np.array([0.0, 0.0, 0.01 * i, 0.0, 0.0, 0.0]))
            writer.write(conns[types[1]], t, ros2.serialize(wrench))
            if i % 4 == 0:
                writer.write(conns[types[2]], t, ros2.serialize(ros2.pose_stamped(t, "base", np.array([i, 0, 0.0]))))
            if i % 33 == 0:
                image = np.full((24, 32, 3), i % 255, np.uint8)
                msg = typestore.types[types[0]](header=ros2.header(t, "cam"), height=24, width=32, encoding="rgb8",
                                                is_bigendian=0, step=96, data=image.ravel())
                writer.write(conns[types[0]], t, ros2.serialize(msg))
    return next(directory.glob("*.mcap"))


def test_a_foreign_bag_is_read_through_a_topic_map(tmp_path):
    bag = _write_foreign_bag(tmp_path / "bag")
    topic_map = tmp_path / "robot.toml"
    topic_map.write_text('[topics.wrist_image]\ntopic = "/camera/color/image_raw"\n'
                         '[topics.wrench]\ntopic = "/ati/ft"\n[topics.tcp_pose]\ntopic = "/robot/tcp"\n')
    episode = read_episode(bag, load_topic_map(topic_map))
    assert len(episode.series["wrench"].values) == 200 and len(episode.series["tcp_pose"].values) == 50
    assert episode.images["wrist_image"].frame(1).shape == (24, 32, 3)
    assert episode.images["wrist_image"].frame(1)[0, 0, 0] == 33
    steps = episode.synchronized(10.0)
    assert steps.values("wrench")[1][2] == pytest.approx(0.01 * 100)
    assert len(steps.window("wrench", 1, 0.1)) == 100  # the wrench keeps its own 1 kHz rate
    with pytest.raises(EpisodeFileError, match="missing required topic /wrist_camera/image/compressed"):
        read_episode(bag)


def test_bad_topic_map_names_the_file(tmp_path):
    path = tmp_path / "map.toml"
    path.write_text('[topics.lidar]\ntopic = "/x"\n')
    with pytest.raises(TopicMapError, match=f"{path}.*unknown stream 'topics.lidar'"):
        load_topic_map(path)


def _write(path: Path, wrench_stamps=(0, 1, 2), wrench_z=0.0, sizes=((8, 8), (8, 8)), wrench_type="wrench",
           include_wrench=True) -> Path:
    writer = EpisodeWriter(path)
    base = ros2.STAMP_BASE_NS
    if include_wrench:
        for i, s in enumerate(wrench_stamps):
            t = base + s * 1_000_000
            value = np.array([0, 0, wrench_z if i == 1 else 0.0, 0, 0, 0])
            msg = ros2.wrench_stamped(t, "ft", value) if wrench_type == "wrench" else ros2.string("x")
            if wrench_type == "wrench":
                writer.write("wrench", msg, t)
            else:
                writer._writer.add_message(writer._channel("wrench", msg.__msgtype__), t, ros2.serialize(msg), t)
    for i, (w, h) in enumerate(sizes):
        t = base + i * 1_000_000
        writer.write("tcp_pose", ros2.pose_stamped(t, "world", np.zeros(3)), t)
        png = __import__("cv2").imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()
        writer.write("wrist_image", ros2.compressed_image(t, "cam", "png", png), t)
    return writer.finish()


def _bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(("make", "problem"), [
    (lambda p: _bytes(p, b""), "empty file"),
    (lambda p: _bytes(p, b"not a bag at all"), "not an MCAP file"),
    (lambda p: _write(p, include_wrench=False), "missing required topic /ft_sensor/wrench"),
    (lambda p: _write(p, wrench_type="string"), "unknown schema 'std_msgs/msg/String' on topic /ft_sensor/wrench"),
    (lambda p: _write(p, wrench_stamps=(0, 2, 1)), "non-monotonic header.stamp on /ft_sensor/wrench"),
    (lambda p: _write(p, wrench_stamps=(0, 1, 1)), "duplicated header.stamp on /ft_sensor/wrench"),
    (lambda p: _write(p, wrench_z=float("nan")), "non-finite reading .NaN/inf. on /ft_sensor/wrench at message 1"),
    (lambda p: _write(p, sizes=((8, 8), (16, 8))), "image size changes mid-episode on /wrist_camera"),
])
def test_bad_input_gives_one_clear_error_naming_the_file(tmp_path, make, problem):
    path = make(tmp_path / "bad.mcap")
    with pytest.raises(EpisodeFileError, match=problem) as err:
        read_episode(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_truncated_recording_is_recovered_not_crashed(tmp_path):
    env = InsertionEnv("te_mini_umnl_4")
    path = tmp_path / "episode.mcap"
    recorder = EpisodeRecorder(path, "scripted", flush_interval_s=0.0)  # a chunk per message batch
    result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), 1, observers=[recorder])
    recorder.finish(result, env.cfg)
    full = read_episode(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    recovered = read_episode(cut)
    assert recovered.recovery and "truncated file: recovered" in recovered.recovery
    n_full, n_cut = len(full.series["wrench"].values), len(recovered.series["wrench"].values)
    assert 0 < n_cut < n_full
    np.testing.assert_array_equal(recovered.series["wrench"].values, full.series["wrench"].values[:n_cut])
    cut.write_bytes(data[:40])
    with pytest.raises(EpisodeFileError, match="no complete chunk"):
        read_episode(cut)


def test_collector_killed_mid_run_loses_no_finished_episode_and_resumes(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cdp_data.collect_cli", "--connector", "te_mini_umnl_6", "--episodes", "14",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while len(list(out.glob("*.mcap"))) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = sorted(out.glob("*.mcap"))
    assert 3 <= len(finished) < 14
    mtimes = {p.name: p.stat().st_mtime_ns for p in finished}
    for p in finished:
        assert read_episode(p).recovery is None
    rerun = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert f"resuming: {len(finished)} of 14 episodes already recorded" in rerun.stdout
    assert len(list(out.glob("*.mcap"))) == 14 and not list(out.glob("*.partial"))
    assert all((out / name).stat().st_mtime_ns == t for name, t in mtimes.items())
    assert "14/14 succeeded" in rerun.stdout


def test_inspect_cli_prints_one_error_line_and_exits_nonzero(recorded, tmp_path):
    from click.testing import CliRunner

    from cdp_data.inspect_cli import main as inspect_main

    bad = _bytes(tmp_path / "zero.mcap", b"")
    result = CliRunner().invoke(inspect_main, [str(recorded[0]), str(bad)])
    assert result.exit_code == 1
    assert "te_mini_umnl_6" in result.output and "wrench" in result.output
    errors = [line for line in result.output.splitlines() if "error" in line]
    assert errors == [f"cdp-inspect: error: {bad}: empty file (0 bytes)"]
    assert "Traceback" not in result.output


def test_inspect_cli_summarizes_the_latch_and_the_grasp(recorded_v2):
    from click.testing import CliRunner

    from cdp_data.inspect_cli import main as inspect_main

    path, _, result = recorded_v2
    output = CliRunner().invoke(inspect_main, [str(path)]).output
    lines = output.splitlines()
    for key in V2_TRUTH_STREAMS:
        assert any(line.split()[:2] == [key, CONTRACT[key].topic] for line in lines), key
    assert f"clicked in at {result.duration_s:.2f} s" in output
    assert f"{read_episode(path).series['grasp_slip_force'].values[0]:.2f} N" in output


def test_parallel_workers_record_the_same_files_as_one_process(tmp_path):
    from click.testing import CliRunner

    from cdp_data.collect_cli import main as collect_main

    args = ["--connector", "te_mini_umnl_4", "--episodes", "3", "--seed", "11"]
    for workers, out in (("1", tmp_path / "serial"), ("2", tmp_path / "parallel")):
        result = CliRunner().invoke(collect_main, [*args, "--workers", workers, "--out", str(out)])
        assert result.exit_code == 0, result.output
    serial = {p.name: p.read_bytes() for p in (tmp_path / "serial").glob("*.mcap")}
    parallel = {p.name: p.read_bytes() for p in (tmp_path / "parallel").glob("*.mcap")}
    assert len(serial) == 3 and serial == parallel  # same seed, same episode, bit for bit


def test_episode_workers_start_on_one_torch_thread_and_the_caller_keeps_its_settings(monkeypatch):
    from cdp_data.collect import _one_torch_thread

    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    with _one_torch_thread():
        child = subprocess.run([sys.executable, "-c", "import os; print(os.environ['OMP_NUM_THREADS'], "
                                "os.environ['MKL_NUM_THREADS'])"], capture_output=True, text=True, check=True)
    assert child.stdout.split() == ["1", "1"]
    assert os.environ["OMP_NUM_THREADS"] == "4" and "MKL_NUM_THREADS" not in os.environ


def test_collector_refuses_to_resume_a_run_with_another_driver_or_simulator(tmp_path):
    from click.testing import CliRunner

    from cdp_data.collect_cli import main as collect_main

    out = tmp_path / "run"
    args = ["--connector", "te_mini_umnl_4", "--episodes", "1", "--seed", "11", "--out", str(out)]
    assert CliRunner().invoke(collect_main, args).exit_code == 0
    episode = out / "te_mini_umnl_4_s000011.mcap"
    before = episode.read_bytes()
    softer = tmp_path / "sim.toml"
    softer.write_text("[physics]\ngrasp_tilt_stiffness_nm_per_rad = 0.1\n")
    for extra, problem in ((["--driver", "scripted:align_gain=0.4"], "recorded with driver 'scripted', not"),
                           (["--config", str(softer)], "recorded with other simulator settings")):
        result = CliRunner().invoke(collect_main, [*args, "--episodes", "2", *extra])
        errors = [line for line in result.output.splitlines() if "error" in line]
        assert result.exit_code == 2 and "Traceback" not in result.output
        assert len(errors) == 1 and f"cdp-collect: error: {episode}: {problem}" in errors[0], result.output
    assert episode.read_bytes() == before and not (out / "te_mini_umnl_4_s000012.mcap").exists()
    index = json.loads((out / "index.json").read_text())
    # An index written before the settings were kept, or under an older config layout: the file decides.
    for stale in ({}, {"sim_config_hash": "0" * 16}):
        for row in index["episodes"]:
            row.pop("sim_config_hash", None)
            row.update(stale)
        (out / "index.json").write_text(json.dumps(index))
        assert "resuming: 1 of 1 episodes" in CliRunner().invoke(collect_main, args).output
