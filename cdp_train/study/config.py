"""A study's settings, ``StudyConfig``, and how they are read: one complete TOML file per study (the shipped
ones by name), with ``--set FIELD=VALUE`` over any field."""

from __future__ import annotations

import copy
import json
import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from cdp_data.drivers import DriverSpec
from cdp_data.segment import SegmentConfig
from cdp_sim.config import DEMONSTRATOR_TABLE, SimConfig, read_settings_file
from cdp_sim.connectors import load_connector
from cdp_sim.demonstrator import DemonstratorConfig, profile_demonstrator
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import dataclass_from_dict, read_toml
from cdp_train.configuration import PRESETS, PolicyConfig
from cdp_train.study.protocol import IN_DOMAIN, OUT_OF_DOMAIN, PAPER_ACTION_STEPS, POLICIES, STAGES

STUDIES_DIR = Path(__file__).parent / "studies"
# Where the study's files go, where and how many episodes run at once, which stages and training seeds an
# invocation runs: a resume may change them, and the study's results do not depend on them.
RUN_SETTINGS = ("out", "results", "workers", "backend", "ray_address", "stages", "training_seeds")
# Fields a study file writes as a table of PolicyConfig fields; StudyConfig holds them as (field, value) pairs.
POLICY_TABLES = ("policy_overrides", "tactile_policy_overrides")
# The lowest value of each count; None, where a field allows it, means "see the field".
_AT_LEAST = {"demos_per_connector": 1, "eval_episodes": 1, "probe_episodes": 1, "finetune_demos": 1, "epochs": 1,
             "finetune_epochs": 1, "batch_size": 1, "max_batches_per_epoch": 1, "seed": 0, "eval_seed": 0, "workers": 1,
             "finetune_replay_demos": 0, "demo_perturbation_std_m": 0.0, "demo_upright_in_socket_m": 0.0,
             "dagger_rollouts": 0, "dagger_rounds": 1, "dagger_epochs": 1, "dagger_interim_eval_episodes": 1}


@dataclass(frozen=True)
class StudyConfig:
    out: str = "runs/study"
    results: str = "results"
    demos_per_connector: int = 100
    eval_episodes: int = 50
    # Episodes per connector of the probes beside the protocol (the input ablations, the re-planning
    # comparison); None: eval_episodes.
    probe_episodes: int | None = None
    finetune_demos: int = 10
    epochs: int = 10
    finetune_epochs: int = 10
    batch_size: int = 64
    max_batches_per_epoch: int | None = None
    policy_preset: str = "cpu"  # the PolicyConfig preset the policy_overrides apply to
    seed: int = 0  # the first demo's seed on each connector
    # The seeds each policy (and the fine-tune, and each DAgger round) is trained with, one training per seed: the
    # initialisation, batch order, crops, diffusion noise and validation split (cdp-train --seed). Every seed's
    # policies are evaluated on the same episodes, and the results pool them. An invocation runs the seeds listed;
    # the results pool every seed the study's directory has finished.
    training_seeds: tuple[int, ...] = (0,)
    # The first evaluation episode's seed on each connector (the probes' too). Studies from v6 to v10 used 100 000,
    # inside today's training range (cdp_sim/seeds.py); a new study evaluates on development or test seeds.
    eval_seed: int = 100_000
    workers: int = 2
    # Where the study's episodes are recorded: "local" worker processes, or "ray" tasks on the cluster at
    # ray_address (None: a Ray started on this machine with `workers` CPUs); see docs/scale_out.md.
    backend: str = "local"
    ray_address: str | None = None
    # The connectors the policies are trained and evaluated on, and those they meet zero-shot; None: the shipped
    # connectors whose files say domain "in" (and "out").
    in_domain: tuple[str, ...] | None = None
    out_of_domain: tuple[str, ...] | None = None
    finetune_connector: str = "molex_6"
    finetune_lr: float | None = None  # None: the trained policy's own learning rate
    # In-domain demos per connector replayed beside the new connector's while fine-tuning, so the
    # policy is not pulled wholly onto a handful of episodes; 0 fine-tunes on the new demos alone.
    finetune_replay_demos: int = 0
    # Parameter-name prefixes the fine-tune keeps fixed (see cdp_train.train.freeze).
    finetune_frozen: tuple[str, ...] = ()
    # Lateral noise on the demonstrator's executed increments (DART); the recorded actions stay clean.
    demo_perturbation_std_m: float = 0.0
    # The demonstrator centres the plug's actual, tilted tip over the socket instead of the upright one.
    demo_align_actual_tip: bool = False
    # Once the plug's tip is this deep in the socket, the demonstrator stands the plug upright (see
    # DemonstratorConfig.upright_in_socket_m); 0: never.
    demo_upright_in_socket_m: float = 0.0
    # A simulator settings profile (a shipped one by name, "v2", or a .toml file): its simulator tables are the
    # study's simulator (sim_settings go over them) and its [scripted] table the demonstrator's settings.
    sim_profile: str | None = None
    # SimConfig tables over the defaults (or the sim_profile's), as in a cdp-collect --config file: {"physics": {...}}.
    sim_settings: dict = field(default_factory=dict)
    # Which weights of a training run are evaluated: "last" epoch, or "best" validation loss (early stopping).
    checkpoint: str = "last"
    policy_overrides: tuple[tuple[str, object], ...] = ()  # PolicyConfig fields over the policy_preset's
    # PolicyConfig fields over those, for the policies that read tactile only (e.g. the tactile pose loss).
    tactile_policy_overrides: tuple[tuple[str, object], ...] = ()
    # A DAgger round: each of DAGGER_POLICIES drives this many episodes per in-domain connector while the
    # expert labels them, then trains on from its previous round's weights for dagger_epochs on the demos and
    # every round's rollouts so far (failures included) at dagger_lr. 0: no DAgger stage.
    dagger_rollouts: int = 0
    dagger_rounds: int = 1
    dagger_epochs: int = 5
    dagger_lr: float | None = None
    # Episodes per connector evaluating each DAgger round but the last (which gets eval_episodes); None:
    # eval_episodes. They show the rounds' progress; no round trains on them.
    dagger_interim_eval_episodes: int | None = None
    # DemonstratorConfig overrides ("FIELD=VALUE"), over the demonstrator's, for the expert that labels the rollouts.
    dagger_expert_overrides: tuple[str, ...] = ()

    # The stages this study consists of, in protocol order (cdp_train/study/protocol.py); None: every stage.
    # cdp-study --stages runs a selection of them.
    stages: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        unknown = sorted(set(self.stages or ()) - set(STAGES))
        if unknown or self.stages == ():
            raise ValueError(f"stages: unknown stage '{unknown[0]}' (stages: {', '.join(STAGES)})" if unknown
                             else "stages must name at least one stage")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', not {self.backend!r}")
        if self.checkpoint not in ("last", "best"):
            raise ValueError(f"checkpoint must be 'last' or 'best', not {self.checkpoint!r}")
        for name, minimum in _AT_LEAST.items():
            value = getattr(self, name)
            if value is not None and not value >= minimum:
                raise ValueError(f"{name} must be at least {minimum}, not {value}")
        if not self.training_seeds or min(self.training_seeds) < 0 or len(set(self.training_seeds)) < len(
                self.training_seeds):
            raise ValueError(f"training_seeds must be distinct seeds of at least 0, not {list(self.training_seeds)}")
        for name in ("finetune_lr", "dagger_lr"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive, not {value}")
        for name, connectors in (("finetune_connector", (self.finetune_connector,)),
                                 ("in_domain", self.in_domain or ()), ("out_of_domain", self.out_of_domain or ())):
            for connector in connectors:
                try:
                    load_connector(connector)
                except ConfigError as err:
                    raise ValueError(f"{name}: {err}") from None
        if self.in_domain == ():
            raise ValueError("in_domain must name at least one connector")
        if self.sim_profile is not None:
            try:
                read_settings_file(self.sim_profile)
            except ConfigError as err:
                raise ValueError(f"sim_profile: {err}") from None
        try:
            self.sim_config()
        except ConfigError as err:
            raise ValueError(err.problem) from None
        self._check_policy_overrides()

    def _check_policy_overrides(self) -> None:
        if self.policy_preset not in PRESETS:
            raise ValueError(f"policy_preset must be one of {', '.join(PRESETS)}, not {self.policy_preset!r}")
        settable = {f.name for f in fields(PolicyConfig)} - {"modalities"}  # each policy's modalities are the study's
        for name in POLICY_TABLES:
            unknown = [key for key, _ in getattr(self, name) if key not in settable]
            if unknown:
                raise ValueError(f"'{name}.{unknown[0]}' is not a PolicyConfig field a study sets")
        for modalities in POLICIES.values():
            try:
                PolicyConfig.preset(self.policy_preset, modalities=frozenset(modalities),
                                    **dict(self.policy_overrides_for(modalities)))
            except (TypeError, ValueError) as err:
                raise ValueError(f"policy_overrides of the {'+'.join(modalities)} policy: {err}") from None

    def sim_config(self) -> SimConfig:
        tables, source = self.sim_settings, "the study"
        if self.sim_profile is not None:
            path, profile = read_settings_file(self.sim_profile)
            profile.pop(DEMONSTRATOR_TABLE, None)
            tables, source = _merged(profile, self.sim_settings), f"the study's sim_profile {path} and sim_settings"
        return dataclass_from_dict(SimConfig, tables, source, prefix="sim_settings.")

    @property
    def evaluation_seeds(self) -> range:
        """The episode seeds the study's evaluations use on each connector (the protocol's, the probes', the DAgger
        rounds')."""
        episodes = max(self.eval_episodes, self.episodes_per_probe, self.dagger_interim_eval_episodes or 0)
        return range(self.eval_seed, self.eval_seed + episodes)

    @property
    def study_stages(self) -> tuple[str, ...]:
        """The study's stages in protocol order."""
        return tuple(stage for stage in STAGES if self.stages is None or stage in self.stages)

    @property
    def in_domain_connectors(self) -> tuple[str, ...]:
        return IN_DOMAIN if self.in_domain is None else self.in_domain

    @property
    def out_of_domain_connectors(self) -> tuple[str, ...]:
        return OUT_OF_DOMAIN if self.out_of_domain is None else self.out_of_domain

    def policy_overrides_for(self, modalities: Sequence[str]) -> tuple[tuple[str, object], ...]:
        """The PolicyConfig fields over the preset's of the policy that reads these inputs."""
        return self.policy_overrides + (self.tactile_policy_overrides if "tactile" in modalities else ())

    @property
    def episodes_per_probe(self) -> int:
        return self.eval_episodes if self.probe_episodes is None else self.probe_episodes

    def dagger_eval_episodes(self, round_: int) -> int:
        """Episodes per connector evaluating DAgger round ``round_`` (1-based)."""
        interim = round_ < self.dagger_rounds and self.dagger_interim_eval_episodes is not None
        return self.dagger_interim_eval_episodes if interim else self.eval_episodes

    @property
    def action_steps(self) -> int:
        """Steps the study's policies execute of each chunk before re-planning."""
        return int(dict(self.policy_overrides).get("n_action_steps",
                                                   PolicyConfig.preset(self.policy_preset).n_action_steps))

    @property
    def compared_action_steps(self) -> int:
        """The steps per chunk the replanning stage compares the study's with: the paper's 8, or 1 where the study
        executes 8 already."""
        return 1 if self.action_steps == PAPER_ACTION_STEPS else PAPER_ACTION_STEPS

    @property
    def expert_options(self) -> list[str]:
        """The scripted demonstrator's settings profile and overrides, less the DART perturbation of what it
        executes."""
        return (([self.sim_profile] if self.sim_profile is not None else [])
                + (["align_actual_tip=true"] if self.demo_align_actual_tip else [])
                + ([f"upright_in_socket_m={self.demo_upright_in_socket_m}"] if self.demo_upright_in_socket_m else []))

    @property
    def demo_segmentation(self) -> SegmentConfig:
        """The force thresholds and filter the demonstrator switched phases on, to segment its demos with: the
        paper's segmentation of what the demonstrator did (v1's defaults where the study has no profile)."""
        demo = profile_demonstrator(self.sim_profile) if self.sim_profile is not None else DemonstratorConfig()
        return SegmentConfig(contact_force_n=demo.contact_force_n, release_force_n=demo.release_force_n,
                             filter_window_s=demo.force_filter_window_s)

    @property
    def demonstrator(self) -> str:
        """The driver spec the demos are collected with."""
        options = self.expert_options
        if self.demo_perturbation_std_m > 0:
            profile = options[:1] if self.sim_profile is not None else []  # a profile comes first
            options = [*profile, f"perturbation_std_m={self.demo_perturbation_std_m}", *options[len(profile):]]
        return str(DriverSpec("scripted", ",".join(options)))


def settings_record(cfg: StudyConfig) -> dict[str, Any]:
    """The study's settings as JSON values, as stages.json records them."""
    return json.loads(json.dumps(asdict(cfg)))


def result_settings(cfg: StudyConfig) -> dict[str, Any]:
    """The settings the study's results depend on: all but the RUN_SETTINGS."""
    return {name: value for name, value in settings_record(cfg).items() if name not in RUN_SETTINGS}


def _merged(base: dict, over: dict) -> dict:
    """``over``'s tables into a copy of ``base``'s, key by key."""
    merged = copy.deepcopy(base)
    for key, value in over.items():
        merged[key] = _merged(merged[key], value) if isinstance(value, dict) and isinstance(merged.get(key), dict) \
            else copy.deepcopy(value)
    return merged


def shipped_study_names() -> list[str]:
    return sorted(path.stem for path in STUDIES_DIR.glob("*.toml"))


def study_file(name_or_path: str | Path) -> Path:
    """A shipped study's file by name, or any study file by its .toml path."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        return path
    if str(name_or_path) not in shipped_study_names():
        raise ConfigError(str(name_or_path), f"unknown study (shipped: {', '.join(shipped_study_names())}; "
                                             "or give a .toml path)")
    return STUDIES_DIR / f"{name_or_path}.toml"


def study_description(name_or_path: str | Path) -> str:
    description = read_toml(study_file(name_or_path)).get("description", "")
    return description if isinstance(description, str) else ""


def load_study(name_or_path: str | Path, settings: Sequence[str] = ()) -> StudyConfig:
    """The study in a file (or a shipped one by name), then each ``FIELD=VALUE`` of ``settings`` over it.

    ``FIELD`` may reach into a table (``policy_overrides.lr=1e-4``); ``VALUE`` is a TOML value, a bare word is
    a string, and ``none`` unsets an optional field. Errors name the file, or the setting that caused them.
    """
    path = study_file(name_or_path)
    table = read_toml(path)
    description = table.pop("description", "")
    if not isinstance(description, str):
        raise ConfigError(str(path), f"field 'description' must be a string, got {description!r}")
    cfg = study_from_table(table, str(path))
    table = copy.deepcopy(table)
    for text in settings:
        _apply_setting(table, text)
        cfg = study_from_table(table, f"--set {text}")
    return cfg


def study_from_table(table: dict[str, Any], source: str) -> StudyConfig:
    """A ``StudyConfig`` from a study file's table; its policy and expert override tables are checked against
    PolicyConfig and DemonstratorConfig."""
    table = dict(table)
    for name in POLICY_TABLES:
        if name in table:
            table[name] = [[key, value] for key, value in _table(table, name, source, "PolicyConfig").items()]
    if "dagger_expert_overrides" in table:
        expert = _table(table, "dagger_expert_overrides", source, "DemonstratorConfig")
        dataclass_from_dict(DemonstratorConfig, expert, source, prefix="dagger_expert_overrides.")
        table["dagger_expert_overrides"] = [f"{key}={json.dumps(value)}" for key, value in expert.items()]
    return dataclass_from_dict(StudyConfig, table, source)


def _table(table: dict[str, Any], name: str, source: str, of: str) -> dict[str, Any]:
    if not isinstance(table[name], dict):
        raise ConfigError(source, f"field '{name}' must be a table of {of} fields, got {table[name]!r}")
    return table[name]


def _apply_setting(table: dict[str, Any], text: str) -> None:
    key, sep, value = (part.strip() for part in text.partition("="))
    if not sep or not key:
        raise ConfigError(f"--set {text}", "expected FIELD=VALUE")
    *parents, name = key.split(".")
    node = table
    for depth, parent in enumerate(parents, 1):
        node = node.setdefault(parent, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {text}", f"'{'.'.join(parents[:depth])}' is not a table")
    node[name] = _setting_value(value)


def _setting_value(text: str) -> Any:
    if text == "none":
        return None
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string field such as checkpoint=best
