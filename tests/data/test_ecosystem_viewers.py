"""Episodes in the viewers users already use: Foxglove's frames, rosbags-convert, a 3-D Rerun replay, readable plots."""

import json
import subprocess
import sys
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path

import mujoco
import numpy as np
import pytest
from click.testing import CliRunner
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cdp_data import ros2
from cdp_data.mcap_reader import read_episode
from cdp_data.mcap_writer import EPISODE_METADATA, EpisodeWriter
from cdp_data.metrics import Sidecar
from cdp_data.recorder import EpisodeRecorder
from cdp_data.report import load_episode, wilson_interval
from cdp_data.report_cli import main as report_main
from cdp_data.topics import FRAMES, VIEWER_STREAMS
from cdp_sim.demonstrator import ScriptedDemonstrator
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode


class CameraAtReset:
    """An observer that keeps where MuJoCo has the wrist camera when the episode starts."""

    def __init__(self, env: InsertionEnv):
        self.env = env

    def on_reset(self, obs, info):
        camera = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
        self.position = self.env.data.cam_xpos[camera].copy()
        self.rotation = self.env.data.cam_xmat[camera].reshape(3, 3).copy()
        self.tcp = obs["tcp_pos"].astype(float)

    def on_step(self, step):
        pass


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    env = InsertionEnv("te_mini_umnl_6")
    path = tmp_path_factory.mktemp("ep") / "te_mini_umnl_6_s000003.mcap"
    recorder, camera = EpisodeRecorder(path, "scripted"), CameraAtReset(env)
    result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), 3, observers=[recorder, camera])
    recorder.finish(result, env.cfg, env.spec_connector)
    return path, camera, result


def bag_messages(path: Path) -> dict[str, list]:
    """Every message by topic, decoded by rosbags from the file's own schemas (as Foxglove would read them)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore, out = get_typestore(Stores.EMPTY), {}
    with Reader(path) as reader:
        for connection in reader.connections:
            typestore.register(get_types_from_msg(connection.msgdef.data, connection.msgtype))
        for connection, _, raw in reader.messages():
            out.setdefault(connection.topic, []).append(typestore.deserialize_cdr(raw, connection.msgtype))
    return out


def rotation(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_every_frame_of_an_episode_is_connected_on_tf_and_tf_static(episode):
    path, camera, _ = episode
    messages = bag_messages(path)
    fixed = {t.child_frame_id: t for m in messages["/tf_static"] for t in m.transforms}
    moving = [t for m in messages["/tf"] for t in m.transforms]
    assert len(messages["/tf_static"]) == 1 and set(fixed) == {f for f, s in FRAMES.items() if s.parent and not s.moves}
    assert {t.child_frame_id for t in moving} == {f for f, s in FRAMES.items() if s.moves}
    for transform in [*fixed.values(), *moving]:
        assert transform.header.frame_id == FRAMES[transform.child_frame_id].parent
    stamped = {m.header.frame_id for msgs in messages.values() for m in msgs if hasattr(m, "header")}
    assert stamped <= set(FRAMES)  # every message's frame is one of the tree's
    assert len(messages["/tf"]) == len(messages["/wrist_camera/image/compressed"])
    # world -> gripper -> wrist_camera is where MuJoCo renders from, in ROS's optical convention.
    gripper = moving[0].transform.translation
    to_camera = fixed["wrist_camera"].transform
    position = np.array([gripper.x, gripper.y, gripper.z]) + np.array(
        [to_camera.translation.x, to_camera.translation.y, to_camera.translation.z])
    np.testing.assert_allclose(position, camera.position, atol=1e-4)  # the measured TCP: noise of 0.1 mm at most
    optical = rotation(to_camera.rotation)
    np.testing.assert_allclose(optical[:, 2], -camera.rotation[:, 2], atol=1e-9)  # looks along MuJoCo's -z
    np.testing.assert_allclose(optical[:, 1], -camera.rotation[:, 1], atol=1e-9)  # image rows go down
    info = messages["/wrist_camera/camera_info"][0]
    assert (info.width, info.height) == (96, 96) and info.header.frame_id == "wrist_camera"
    assert info.k[0] == pytest.approx(48 / np.tan(np.deg2rad(InsertionEnv("te_mini_umnl_6").cfg.camera.fovy_deg / 2)))


def test_outcome_and_connector_survive_rosbags_convert(episode, tmp_path):
    path, _, result = episode
    folder = tmp_path / "converted"
    subprocess.run([str(Path(sys.executable).parent / "rosbags-convert"), "--src", str(path), "--dst", str(folder)],
                   check=True, capture_output=True)
    facts = json.loads(bag_messages(folder)["/episode/metadata"][0].data)  # the MCAP record does not survive
    assert facts["connector"] == "te_mini_umnl_6" and facts["seed"] == "3"
    assert facts["outcome"] == read_episode(path).metadata["outcome"] == ("success" if result.success else "failure")
    assert read_episode(folder).metadata == read_episode(path).metadata  # the reader takes the facts from the message
    _, record = load_episode(folder, "run", Sidecar())
    assert record.metrics.outcome == facts["outcome"]


def rrd_contents(rrd: Path):
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    rows, static = Counter(), {}
    for chunk in reader.stream():
        batch = chunk.to_record_batch().to_pydict()
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update(batch)
        else:
            rows[chunk.entity_path] += chunk.num_rows
            if chunk.entity_path == "/phase":
                static.setdefault("/phase states", []).extend(s[0] for s in batch["StateChange:state"])
    views = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch().to_pydict()
        for kind, origin in zip(batch.get("ViewBlueprint:class_identifier", []),
                                batch.get("ViewBlueprint:space_origin", []), strict=False):
            if kind:
                views.setdefault(kind[0], []).append(origin[0] if origin else None)
    return rows, static, views


def test_rrd_replays_the_episode_in_3d(episode, tmp_path):
    from cdp_data.rerun_export import export_episode

    path, _, _ = episode
    loaded, record = load_episode(path, "run", Sidecar())
    rows, static, views = rrd_contents(export_episode(loaded, tmp_path / "e.rrd", record.metrics))
    images = len(loaded.images["wrist_image"])
    assert rows["/world/gripper"] == images and rows["/world/gripper/plug"] == images  # the TCP and the plug, moving
    assert "Transform3D:translation" in static["/world/socket"] and "Transform3D:quaternion" in static[
        "/world/gripper/wrist_camera"]
    for entity in ("/world/socket/cavity", "/world/gripper/plug/housing"):
        assert "Boxes3D:half_sizes" in static[entity], entity
    assert static["/camera/wrist"]["Pinhole:resolution"][0] == [[96.0, 96.0]]
    assert rows["/camera"] == images and rows["/camera/wrist"] == images  # the camera's pose at each of its images
    assert "/world/target_path" in static and "3D" in views and "/" in views["3D"]


def write_episode(path: Path, fz: float, outcome: str, frames: int = 0) -> Path:
    """A hand-made episode of constant Fz over 2 s (no contact below 0.8 N), with ``frames`` wrist images."""
    w = EpisodeWriter(path)
    stamp = lambda t: ros2.STAMP_BASE_NS + int(round(t * 1e9))  # noqa: E731
    for t in np.arange(0.0, 2.0, 0.01):
        w.write("wrench", ros2.wrench_stamped(stamp(t), "ft_sensor", [0.0, 0.0, fz, 0.0, 0.0, 0.0]), stamp(t))
        w.write("tcp_pose", ros2.pose_stamped(stamp(t), "world", [0.0, 0.0, 0.02]), stamp(t))
    w.add_metadata(EPISODE_METADATA, {"connector": "c", "driver": "ctl", "outcome": outcome,
                                      "termination_reason": "timeout"})
    return w.finish()


def test_rrd_of_an_episode_that_never_touched_the_socket_has_its_phase_lane(tmp_path):
    from cdp_data.rerun_export import export_episode

    loaded, record = load_episode(write_episode(tmp_path / "hover.mcap", 0.05, "failure"), "run", Sidecar())
    rows, static, _ = rrd_contents(export_episode(loaded, tmp_path / "hover.rrd", record.metrics))
    assert static["/phase states"] == ["approach", "failure"] and rows["/world/gripper"] == 200


@pytest.fixture
def figures(monkeypatch):
    """Every figure the report saves, kept to be measured."""
    kept, save = [], Figure.savefig

    def keep(self, *args, **kwargs):
        kept.append(self)
        return save(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return kept


LONG = "te_mini_universal_mate_n_lok_6_position_white_housing"


def test_report_figures_keep_labels_and_legends_inside_and_clear_of_the_axes(tmp_path, figures):
    runs = []
    for k, label in enumerate(["policy:runs/train/contactdp_vision_force_tactile_seed0", "scripted_demonstrator"]):
        run = tmp_path / f"run{k}"
        for i in range(3):
            write_episode(run / f"{LONG}_{i}.mcap", 1.0 + i, "success" if i else "failure")
        runs.append(f"{label}={run}")
    result = CliRunner().invoke(report_main, [*runs, "--compare", "--out", str(tmp_path / "report")])
    assert result.exit_code == 0, result.output
    assert len(figures) == 4  # success rates, peak Fz, two Fz traces
    for fig in figures:
        renderer = FigureCanvasAgg(fig).get_renderer()
        fig.draw(renderer)
        canvas = fig.bbox
        ax = fig.axes[0]
        legends = [*fig.legends, *([ax.get_legend()] if ax.get_legend() else [])]
        # The axes' tight box holds every tick label, axis label and title that is drawn.
        for box in [ax.get_tightbbox(renderer), *(legend.get_window_extent(renderer) for legend in legends)]:
            assert box.x0 >= canvas.x0 - 1 and box.x1 <= canvas.x1 + 1 and box.y0 >= canvas.y0 - 1, box
        assert legends and not any(legend.get_window_extent(renderer).overlaps(ax.bbox) for legend in legends)
        assert ax.bbox.width >= 0.6 * canvas.width  # the axes keep the figure's width


def test_success_bars_carry_95_percent_wilson_whiskers(tmp_path, figures):
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    for i in range(4):
        write_episode(tmp_path / "run" / f"e{i}.mcap", 1.0, "success" if i else "failure")
    CliRunner().invoke(report_main, [str(tmp_path / "run"), "--out", str(tmp_path / "report")])
    bars = figures[0].axes[0]
    (whisker,) = [c for c in bars.containers if type(c).__name__ == "ErrorbarContainer"]
    (segment,) = whisker.lines[2][0].get_segments()
    np.testing.assert_allclose(segment[:, 1], wilson_interval(3, 4))


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.text = [], []

    def handle_starttag(self, tag, attrs):
        if tag == "a":
            self.links.append(dict(attrs)["href"])

    def handle_data(self, data):
        self.text.append(data)


def test_report_links_each_rrd_with_the_command_that_opens_it(tmp_path):
    for i in range(2):
        write_episode(tmp_path / "run" / f"e{i}.mcap", 1.0, "success")
    out = tmp_path / "report"
    result = CliRunner().invoke(report_main, [str(tmp_path / "run"), "--out", str(out), "--rrd"])
    assert result.exit_code == 0, result.output
    page = _Links()
    page.feed((out / "report.html").read_text())
    rrds = [link for link in page.links if link.endswith(".rrd")]
    assert rrds == ["rrd/run/e0.rrd", "rrd/run/e1.rrd"] and all((out / link).is_file() for link in rrds)
    assert {f"rerun {link}" for link in rrds} <= set(page.text)
    assert "[e0.rrd](rrd/run/e0.rrd)" in (out / "report.md").read_text()


def test_viewer_streams_are_documented_in_the_topic_contract():
    contract = (Path(__file__).parents[2] / "docs" / "topics.md").read_text()
    for spec in VIEWER_STREAMS.values():
        assert f"`{spec.topic}`" in contract and f"`{spec.types[0]}`" in contract, spec.key
    for name, frame in FRAMES.items():
        assert f"`{name}`" in contract and (frame.parent is None or f"`{frame.parent}`" in contract), name
