"""A robot's settings: one TOML file that ``cdp-inspect``, ``cdp-segment`` and ``cdp-report`` all read
(``--robot FILE``), so a dataset's phase labels, the report's plots and its ``.rrd`` phases agree::

    [topics.wrench]            # the topic map (cdp_data.topics): topic names, axes, units
    topic = "/ur/ft"
    axes = ["x", "-y", "-z"]
    [segmentation]             # the thresholds: SegmentConfig's fields, the mated height aside
    contact_force_n = 1.6
    release_force_n = 1.2
    [outcome]                  # the success rule for episodes whose outcome nobody recorded
    mated_tcp_z_m = 0.0131
    [dataset]                  # what cdp-segment does with a stream the robot does not have
    tactile = false

Every table is optional; what a file leaves out keeps the defaults of a sim log. The mated height
lives in ``[outcome]`` alone: the insertion phase ends and the report's success begins at the same
``cdp_data.segment.is_mated``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from cdp_data.mcap_reader import Episode
from cdp_data.metrics import OutcomeRule, episode_facts, judge_outcome
from cdp_data.segment import Segmentation, SegmentConfig, segment_episode
from cdp_data.topics import DEFAULT_TOPIC_MAP, TopicMap, load_topic_map, topic_map_from_tables
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import dataclass_from_dict, read_toml

SECTIONS = ("topics", "segmentation", "outcome", "dataset")
_MATED_FIELDS = ("mated_tcp_z_m", "mated_margin_m")


@dataclass(frozen=True)
class DatasetChoices:
    # False: a robot without tactile pads; its dataset has the wrist camera only (as cdp-segment --no-tactile).
    tactile: bool = True


@dataclass(frozen=True)
class RobotSettings:
    topic_map: TopicMap = DEFAULT_TOPIC_MAP
    segmentation: SegmentConfig = field(default_factory=SegmentConfig)  # its mated height is unused: see outcome
    outcome: OutcomeRule = field(default_factory=OutcomeRule)
    dataset: DatasetChoices = field(default_factory=DatasetChoices)
    source: str = "default"
    given: tuple[str, ...] = ()  # the sections the file has

    def segment(self, episode: Episode, rate_hz: float, sidecar: dict | None = None) -> Segmentation:
        """The episode's phases at ``rate_hz``, its terminal step labelled with the outcome the report gives it."""
        facts = episode_facts(episode, sidecar, self.outcome)
        outcome, reason, _ = judge_outcome(episode, facts, self.outcome.mated_margin_m)
        cfg = replace(self.segmentation, mated_tcp_z_m=facts.mated_tcp_z_m, mated_margin_m=self.outcome.mated_margin_m)
        seg = segment_episode(episode, rate_hz, cfg, outcome)
        seg.facts.update(connector=facts.connector, outcome=outcome, termination_reason=reason)
        return seg

    def record(self) -> dict:
        """What these settings are, for the record beside a tool's outputs."""
        segmentation = {k: v for k, v in asdict(self.segmentation).items() if k not in _MATED_FIELDS}
        return {"source": self.source, "topics": dict(self.topic_map.topics), "segmentation": segmentation,
                "outcome": asdict(self.outcome), "dataset": asdict(self.dataset)}


DEFAULT_SETTINGS = RobotSettings()


def load_robot_settings(path: str | Path) -> RobotSettings:
    """Read a robot settings file; ``ConfigError`` (``TopicMapError`` for its topics) names the file and the problem."""
    source = str(path)
    data = read_toml(path)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(source, f"unknown key '{unknown[0]}' (a robot file has the tables [topics.<stream>], "
                                  "[segmentation], [outcome] and [dataset])")
    segmentation = data.get("segmentation", {})
    if isinstance(segmentation, dict) and (mated := [k for k in _MATED_FIELDS if k in segmentation]):
        raise ConfigError(source, f"'segmentation.{mated[0]}': the mated height goes in [outcome], where the "
                                  "insertion phase and the report's success rule both read it")
    return RobotSettings(
        topic_map=topic_map_from_tables(data.get("topics", {}), source) if "topics" in data else DEFAULT_TOPIC_MAP,
        segmentation=dataclass_from_dict(SegmentConfig, segmentation, source, prefix="segmentation."),
        outcome=dataclass_from_dict(OutcomeRule, data.get("outcome", {}), source, prefix="outcome."),
        dataset=dataclass_from_dict(DatasetChoices, data.get("dataset", {}), source, prefix="dataset."),
        source=source, given=tuple(s for s in SECTIONS if s in data))


def settings_from_options(robot: Path | None, topic_map: Path | None = None,
                          segment_config: Path | None = None) -> RobotSettings:
    """The settings a CLI runs with: ``--robot``, with ``--topic-map`` and ``--config`` for what it leaves out
    (giving one thing twice is refused)."""
    settings = load_robot_settings(robot) if robot else DEFAULT_SETTINGS
    if topic_map is not None:
        if "topics" in settings.given:
            raise ConfigError(str(robot), "has [topics] already: leave out --topic-map (one place for the topic map)")
        settings = replace(settings, topic_map=load_topic_map(topic_map))
    if segment_config is not None:
        if "segmentation" in settings.given:
            raise ConfigError(str(robot), "has [segmentation] already: leave out --config (one place for the "
                                          "thresholds)")
        cfg = dataclass_from_dict(SegmentConfig, read_toml(segment_config), str(segment_config))
        if "outcome" in settings.given and cfg.mated_tcp_z_m is not None:
            raise ConfigError(str(segment_config), f"mated_tcp_z_m: {robot} gives the mated height ([outcome])")
        outcome = settings.outcome if cfg.mated_tcp_z_m is None else OutcomeRule(cfg.mated_tcp_z_m, cfg.mated_margin_m)
        settings = replace(settings, segmentation=cfg, outcome=outcome)
    return settings
