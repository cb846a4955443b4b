"""Training under kills, damaged run state, bad datasets and bad settings: a resume is exact or refused, a bad
input is one line naming the file (and row) or the field, and the last committed checkpoint is never lost."""

import json
import pickle
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from cdp_data.collect_cli import main as collect_main
from cdp_data.dataset import DatasetError, WindowDataset
from cdp_data.segment_cli import main as segment_main
from cdp_train import cli as train_cli
from cdp_train import train as train_module
from cdp_train.checkpoint import load_policy
from cdp_train.configuration import PolicyConfig, PolicyConfigError
from cdp_train.runner import make_policy_driver
from cdp_train.train import TrainConfig, TrainingError, train

TINY = (("vit_hidden_dim", 32), ("vit_num_layers", 1), ("vit_num_heads", 2), ("vit_mlp_dim", 32),
        ("unet_down_dims", (16, 32)), ("diffusion_step_embed_dim", 16), ("tactile_width", 16),
        ("force_mlp_dims", (32,)))
TINY_SETTINGS = ["--set", "unet_down_dims=[16, 32]", "--set", "diffusion_step_embed_dim=16",
                 "--set", "force_mlp_dims=[32]"]
SHARD = "data/shard-00000.parquet"
TACTILE_LEFT = "observation.images.tactile_left"


class Killed(Exception):
    """Stands for SIGKILL: raised between two steps, it leaves the files as a kill there would."""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Five successful demos: enough for a validation episode, hence a best checkpoint."""
    root = tmp_path_factory.mktemp("reliability")
    recorded = CliRunner().invoke(collect_main, ["--connector", "te_mini_umnl_6", "--episodes", "5",
                                                 "--out", str(root / "demos")])
    assert recorded.exit_code == 0, recorded.output
    segmented = CliRunner().invoke(segment_main, [str(root / "demos"), "--out", str(root / "ds")])
    assert segmented.exit_code == 0, segmented.output
    return root / "ds"


def _config(dataset: Path, out: Path, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), out=str(out), modalities=("force",), epochs=2, batch_size=8,
                max_batches_per_epoch=2, policy_overrides=TINY, val_fraction=0.2)
    return TrainConfig(**(base | kw))


def _error_line(result) -> str:
    """The one error line a refused CLI run printed last (after the progress lines of a run, if any)."""
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    lines = result.output.strip().splitlines()
    assert "Traceback" not in result.output and [line.startswith("cdp-train: error:") for line in lines].count(True) \
        == 1 and lines[-1].startswith("cdp-train: error:"), result.output
    assert all(line.startswith("epoch ") for line in lines[:-1]), result.output
    return lines[-1]


def _weights(run: Path, name: str = "checkpoint") -> dict[str, torch.Tensor]:
    return load_file(str(run / name / "ema.safetensors")) | {
        f"model.{k}": v for k, v in load_file(str(run / name / "model.safetensors")).items()}


def _losses(run: Path) -> list[tuple[str, ...]]:
    """losses.csv without its wall-clock column."""
    rows = [line.split(",") for line in (run / "losses.csv").read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if name != "wall_s"]
    return [tuple(row[i] for i in keep) for row in rows]


def _kill_at_first_batch_of_epoch(epoch: int, batches_per_epoch: int = 2):
    def progress(done, total, message):
        if done == (epoch - 1) * batches_per_epoch + 1:
            raise Killed

    return progress


def _materialized(run: Path, into: Path) -> None:
    """`run` as an older cdp-train laid it out: real directories and files, no epochs/ and no links."""
    into.mkdir()
    for path in run.iterdir():
        if path.name in ("epochs", "current"):
            continue
        if path.is_dir():
            shutil.copytree(path, into / path.name)
        else:
            shutil.copy(path, into / path.name)


@pytest.mark.parametrize("layout", ["epochs", "older"])
def test_a_kill_anywhere_in_an_epochs_save_resumes_exactly_or_refuses(dataset, tmp_path, monkeypatch, layout):
    """Kills before every file-system step of the second epoch's save (and of the summary after it), in a run
    of today's layout and in one an older cdp-train left (real directories, converted to links by the save)."""
    monkeypatch.setattr(train_module, "_plot_losses", lambda history, path: path.write_bytes(b"png"))
    reference = tmp_path / "reference"
    train(_config(dataset, reference))
    run, committed_first_epoch = tmp_path / "run", tmp_path / "after_epoch_1"
    with pytest.raises(Killed):
        train(_config(dataset, run), progress=_kill_at_first_batch_of_epoch(2))
    if layout == "older":
        _materialized(run, committed_first_epoch)
    else:
        shutil.copytree(run, committed_first_epoch, symlinks=True)

    steps = {"count": 0, "kill_at": None}

    def counted(function):
        def step(*args, **kwargs):
            if steps["kill_at"] is not None:
                steps["count"] += 1
                if steps["count"] == steps["kill_at"]:
                    raise Killed
            return function(*args, **kwargs)
        return step

    import cdp_train.checkpoint as checkpoint_module
    for owner, name in [(train_module.os, "replace"), (train_module.os, "link"), (train_module.shutil, "rmtree"),
                        (train_module.torch, "save"), (train_module, "save_file"), (checkpoint_module, "save_file"),
                        (train_module, "_plot_losses"), (train_module, "save_checkpoint"), (Path, "write_text"),
                        (Path, "open"), (Path, "mkdir"), (Path, "unlink"), (Path, "symlink_to")]:
        monkeypatch.setattr(owner, name, counted(getattr(owner, name)))

    def arm_at_the_last_batch(done, total, message):
        if done == total:
            steps["count"] = 0
            steps["kill_at"] = kill_at

    outcomes, leftovers = [], []
    for kill_at in range(1, 100):
        shutil.rmtree(run)
        shutil.copytree(committed_first_epoch, run, symlinks=True)
        steps["kill_at"] = None
        try:
            train(_config(dataset, run), progress=arm_at_the_last_batch)
            killed = False
        except Killed:
            killed = True
        steps["kill_at"] = None
        checkpoint = run / "checkpoint"
        if layout == "older" and not checkpoint.exists():  # killed while its directory gave way to the link
            checkpoint = run / train_module.CURRENT / "checkpoint"
        last_good = json.loads((checkpoint / "config.json").read_text())["extra"]["epoch"]
        load_policy(checkpoint)  # whatever the moment of the kill, the last checkpoint loads
        try:
            train(_config(dataset, run))
        except TrainingError as err:
            outcomes.append(("refused", str(err)))
            continue
        for name in ("checkpoint", "best_checkpoint"):
            ours, theirs = _weights(run, name), _weights(reference, name)
            assert ours.keys() == theirs.keys()
            assert all(torch.equal(ours[k], theirs[k]) for k in ours), (kill_at, name)
        assert _losses(run) == _losses(reference), kill_at
        outcomes.append(("exact", last_good))
        not_links = [name for name in train_module.COMMITTED if not (run / name).is_symlink()]
        leftovers.append(sorted(p.name for p in [*(run / "epochs").glob("*"), *run.glob(".*")]) + not_links)
        if not killed:
            break
    assert len(outcomes) > 10 and {o[0] for o in outcomes} == {"exact"}, outcomes
    assert {o[1] for o in outcomes} == {1, 2}  # killed before the commit and after it
    assert all(names == ["epoch-0002"] for names in leftovers), leftovers  # and the resume tidied up after it


def test_a_run_of_the_older_layout_whose_save_was_cut_is_refused(dataset, tmp_path):
    """The issue's case: an older cdp-train was killed after it replaced checkpoint/, before train_state/."""
    reference, killed, cut = tmp_path / "reference", tmp_path / "killed", tmp_path / "cut"
    train(_config(dataset, reference))
    with pytest.raises(Killed):
        train(_config(dataset, killed), progress=_kill_at_first_batch_of_epoch(2))
    _materialized(killed, cut)
    (cut / "train_config.json").write_text((cut / "train_config.json").read_text().replace(str(killed), str(cut)))
    shutil.rmtree(cut / "checkpoint")
    shutil.copytree(reference / "checkpoint", cut / "checkpoint")
    with pytest.raises(TrainingError, match="checkpoint is of epoch 2 but its training state of epoch 1 .* cannot be "
                                            "resumed exactly"):
        train(_config(dataset, cut))


@pytest.fixture(scope="module")
def finished_run(dataset, tmp_path_factory) -> tuple[Path, list[str]]:
    """A one-epoch cdp-train run of the force policy and the arguments that made it."""
    run = tmp_path_factory.mktemp("finished") / "run"
    args = ["--dataset", str(dataset), "--out", str(run), "--modalities", "force", "--epochs", "1",
            "--batch-size", "8", "--max-batches", "1", *TINY_SETTINGS]
    result = CliRunner().invoke(train_cli.main, args)
    assert result.exit_code == 0, result.output
    return run, args


def _damage_ema_rng(run: Path) -> None:
    path = run / "train_state" / "ema_rng.safetensors"
    path.write_bytes(path.read_bytes()[:100])


def _tamper_state(run: Path) -> None:
    class Payload:
        def __reduce__(self):
            return (print, ("code ran",))

    (run / "train_state" / "state.pt").write_bytes(pickle.dumps({"optimizer": Payload()}))


def _wrong_optimizer_state(run: Path) -> None:
    path = run / "train_state" / "state.pt"
    state = torch.load(path, weights_only=True)
    first = next(iter(state["optimizer"]["state"].values()))
    first["exp_avg"] = torch.zeros(3, 3)
    torch.save(state, path)


def _cut_progress(run: Path) -> None:
    path = run / "train_state" / "progress.json"
    path.write_text(path.read_text()[:20])


def _cut_model(run: Path) -> None:
    path = run / "checkpoint" / "model.safetensors"
    path.write_bytes(path.read_bytes()[:-10])


@pytest.mark.parametrize(("damage", "named", "problem"), [
    (_damage_ema_rng, "train_state/ema_rng.safetensors", "not a readable safetensors file"),
    (_tamper_state, "train_state/state.pt", "not a weights-only torch file"),
    (_wrong_optimizer_state, "train_state/state.pt", "does not fit this run"),
    (_cut_progress, "train_state/progress.json", "not readable JSON"),
    (_cut_model, "checkpoint/model.safetensors", "not a readable safetensors file"),
])
def test_damaged_run_state_refuses_the_resume_in_one_line(finished_run, tmp_path, damage, named, problem):
    source, args = finished_run
    run = tmp_path / "run"
    shutil.copytree(source, run, symlinks=True)  # its files copied, so no longer hard links to the source's
    (run / "train_config.json").write_text((run / "train_config.json").read_text().replace(str(source), str(run)))
    damage(run)
    args = [a if a != str(source) else str(run) for a in args]
    line = _error_line(CliRunner().invoke(train_cli.main, [*args, "--resume"]))  # one line: the payload never ran
    assert line.startswith(f"cdp-train: error: {run / named}: {problem}"), line


def test_resume_needs_a_run_and_a_new_run_needs_an_empty_or_new_directory(dataset, finished_run, tmp_path):
    _, args = finished_run
    out_at = args.index("--out") + 1
    for empty in (tmp_path / "never_made", tmp_path / "made_empty"):
        if empty.name == "made_empty":
            empty.mkdir()
        resumed = CliRunner().invoke(train_cli.main, [*args[:out_at], str(empty), *args[out_at + 1:], "--resume"])
        assert _error_line(resumed) == (f"cdp-train: error: {empty}: no run to resume (no train_config.json); "
                                        f"leave out --resume to start one")
        assert not (empty / "checkpoint").exists()
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("mine")
    refused = CliRunner().invoke(train_cli.main, [*args[:out_at], str(foreign), *args[out_at + 1:]])
    assert _error_line(refused) == (f"cdp-train: error: {foreign}: not empty and holds no training run; "
                                    f"choose a new or empty --out")
    assert sorted(p.name for p in foreign.iterdir()) == ["todo.txt"]


def test_a_resume_on_a_dataset_that_has_grown_since_is_refused(dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    with pytest.raises(Killed):
        train(_config(copy, tmp_path / "run"), progress=_kill_at_first_batch_of_epoch(2))
    recorded = CliRunner().invoke(collect_main, ["--connector", "usb_a", "--episodes", "1",
                                                 "--out", str(tmp_path / "more")])
    assert recorded.exit_code == 0, recorded.output
    assert CliRunner().invoke(segment_main, [str(tmp_path / "more"), "--out", str(copy)]).exit_code == 0
    with pytest.raises(TrainingError, match="changed since .* trained on it"):
        train(_config(copy, tmp_path / "run"))


@pytest.mark.parametrize(("setting", "message"), [
    ("horizon=abc", "horizon must be an integer >= 1, got 'abc'"),
    ("lr=fast", "lr must be a finite number, got 'fast'"),
    ("unet_down_dims=5", "unet_down_dims must be a list of integers >= 1, got 5"),
    ("wrist_crop_shape=[80]", "wrist_crop_shape must be a list of 2 integers >= 1, got [80]"),
    ("clip_sample=1", "clip_sample must be true or false, got 1"),
    ("beta_start=NaN", "beta_start must be a finite number, got nan"),
    ("vit_patch_size=0", "vit_patch_size must be an integer >= 1, got 0"),
])
def test_a_setting_of_the_wrong_type_is_one_line_naming_the_field_and_type(tmp_path, setting, message):
    result = CliRunner().invoke(train_cli.main, ["--dataset", str(tmp_path), "--out", str(tmp_path / "run"),
                                                 "--set", setting])
    assert _error_line(result) == f"cdp-train: error: --set {setting}: {message}"


def test_every_policy_config_field_is_type_checked():
    wrong = {bool: "yes", int: "many", float: "fast", str: 3}
    for name, value in PolicyConfig().to_dict().items():
        bad = wrong.get(type(value), 7)  # lists take no bare number
        with pytest.raises(PolicyConfigError, match=f"^{name} must be"):
            PolicyConfig.from_dict({**PolicyConfig().to_dict(), name: bad})
    with pytest.raises(PolicyConfigError, match=r"unknown PolicyConfig fields \['horizont'\]"):
        PolicyConfig.preset("cpu", horizont=3)
    assert PolicyConfig(lr=1).to_dict()["lr"] == 1.0  # ints in float fields are stored as floats


def test_zeroing_an_input_the_policy_does_not_read_is_an_error(finished_run):
    run, _ = finished_run
    with pytest.raises(ValueError, match=r"^zero=tactile: the policy in .* was trained without tactile "
                                         r"\(modalities force\), so zeroing it would change nothing"):
        make_policy_driver(None, f"{run}?zero=force,tactile")
    assert make_policy_driver(None, f"{run}?zero=force").runner.zeroed == {"force"}
    result = CliRunner().invoke(collect_main, ["--driver", f"policy:{run}?zero=tactile", "--episodes", "1",
                                               "--out", str(run.parent / "rollouts")])
    assert result.exit_code == 2 and "zero=tactile: the policy in" in result.output, result.output


# ---- datasets that are damaged or inconsistent --------------------------------------------------------


def _copy(dataset: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    return copy


def _replace_images(shard: Path, name: str, replace) -> None:
    """Rewrite one image column of a shard through `replace(row, payload) -> payload`, keeping all else."""
    table = pq.read_table(shard)
    payloads = [replace(row, p) for row, p in enumerate(table.column(name).to_pylist())]
    table = table.set_column(table.schema.get_field_index(name), table.schema.field(name),
                             pa.array(payloads, pa.binary()))
    pq.write_table(table, shard, compression="zstd")


def _undecodable_png(payload: bytes) -> bytes:
    """The PNG with its pixel data replaced by bytes that are no zlib stream, under a valid CRC: complete and of
    the right size by its header, it fails only when decoded."""
    ihdr_end = 8 + 25
    data = b"\x00" * 64
    idat = struct.pack(">I", len(data)) + b"IDAT" + data + struct.pack(">I", zlib.crc32(b"IDAT" + data))
    return payload[:ihdr_end] + idat + payload[-12:]


def test_a_missing_or_cut_shard_or_manifest_is_one_line(dataset, tmp_path):
    def run(copy: Path):
        return CliRunner().invoke(train_cli.main, ["--dataset", str(copy), "--out", str(tmp_path / "run"),
                                                   "--modalities", "force", "--epochs", "1", *TINY_SETTINGS])

    copy = _copy(dataset, tmp_path)
    shard = copy / SHARD
    original = shard.read_bytes()
    shard.write_bytes(original[:len(original) // 2])
    assert _error_line(run(copy)).startswith(f"cdp-train: error: {shard}: not a readable Parquet shard (")
    shard.unlink()
    assert _error_line(run(copy)) == f"cdp-train: error: {shard}: missing (listed in the dataset's manifest.json)"
    shard.write_bytes(original)
    manifest = copy / "manifest.json"
    manifest.write_text(manifest.read_text()[:-30])
    assert _error_line(run(copy)).startswith(f"cdp-train: error: {manifest}: not readable JSON (")
    assert not (tmp_path / "run" / "checkpoint").exists()


def test_an_image_of_another_size_or_cut_short_is_refused_when_the_dataset_opens(dataset, tmp_path):
    copy = _copy(dataset, tmp_path)
    small = cv2.imencode(".jpg", np.zeros((64, 64, 3), np.uint8))[1].tobytes()
    _replace_images(copy / SHARD, "observation.images.wrist", lambda row, p: small if row == 23 else p)
    with pytest.raises(DatasetError, match=rf"{SHARD}: row 23 \(episode 1, frame \d+\): observation.images.wrist "
                                           r"is 64x64 pixels, the dataset's are 96x96"):
        WindowDataset(copy)
    _replace_images(copy / SHARD, "observation.images.wrist", lambda row, p: p[:len(p) // 2] if row == 5 else p)
    with pytest.raises(DatasetError, match=r"row 5 \(episode 0, frame 5\): observation.images.wrist is cut short"):
        WindowDataset(copy)


def test_an_image_that_fails_to_decode_stops_training_naming_shard_and_row_and_keeps_the_last_checkpoint(
        dataset, tmp_path):
    copy, run = _copy(dataset, tmp_path), tmp_path / "run"
    config = _config(copy, run, modalities=("force", "tactile"))
    with pytest.raises(Killed):
        train(config, progress=_kill_at_first_batch_of_epoch(2))
    _replace_images(copy / SHARD, TACTILE_LEFT, lambda row, p: _undecodable_png(p))
    with pytest.raises(DatasetError, match=rf"{copy / SHARD}: row \d+ \(episode \d+, frame \d+\): "
                                           rf"{TACTILE_LEFT} does not decode$"):
        train(config)
    assert json.loads((run / "checkpoint" / "config.json").read_text())["extra"]["epoch"] == 1
    load_policy(run / "checkpoint")
    # Rebuilt from a DataLoader worker's traceback, the error is still the one line.
    data = WindowDataset(copy, image_features=[TACTILE_LEFT])
    with pytest.raises(DatasetError) as caught:
        next(iter(torch.utils.data.DataLoader(data, batch_size=2, num_workers=1)))
    assert "\n" not in str(caught.value) and str(caught.value).startswith(f"{copy / SHARD}: row ")


def test_a_full_disk_while_saving_is_one_line_and_keeps_the_last_epoch(dataset, tmp_path, monkeypatch):
    import errno

    import cdp_train.checkpoint as checkpoint_module

    run = tmp_path / "run"
    args = ["--dataset", str(dataset), "--out", str(run), "--modalities", "force", "--epochs", "2",
            "--batch-size", "8", "--max-batches", "1", *TINY_SETTINGS]
    writes = []
    save_file = checkpoint_module.save_file

    def filling_up(tensors, filename, *rest):
        writes.append(filename)
        if len(writes) > 2:  # the first epoch's model and EMA fit, the second epoch's do not
            raise OSError(errno.ENOSPC, "No space left on device", filename)
        return save_file(tensors, filename, *rest)

    monkeypatch.setattr(checkpoint_module, "save_file", filling_up)
    line = _error_line(CliRunner().invoke(train_cli.main, args))
    assert line == f"cdp-train: error: {writes[-1]}: No space left on device"
    assert json.loads((run / "checkpoint" / "config.json").read_text())["extra"]["epoch"] == 1
    monkeypatch.setattr(checkpoint_module, "save_file", save_file)
    resumed = CliRunner().invoke(train_cli.main, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert json.loads((run / "checkpoint" / "config.json").read_text())["extra"]["epoch"] == 2
