"""Fuzzing the shard reader: seeded truncations, bit flips and row-group deletions of a valid shard, and
truncations and bit flips of its manifest.json. Each damaged dataset must either be refused with one line
naming a file of the dataset, or give exactly the data of the undamaged one; never a traceback, never a
wrong value accepted."""

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cdp_data.collect_cli import main as collect_main
from cdp_data.dataset import DatasetError, WindowDataset
from cdp_data.segment_cli import main as segment_main
from cdp_data.shards import TACTILE, WRIST
from cdp_train.train import policy_stats

SHARD = "data/shard-00000.parquet"
IMAGES = [WRIST, *TACTILE]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Four episodes segmented into one shard; cdp-segment writes its pages under CRC-32 checksums: without them
    a flipped bit in an image's bytes can still decode, to another image, which no reader could tell."""
    root = tmp_path_factory.mktemp("fuzz")
    recorded = CliRunner().invoke(collect_main, ["--connector", "te_mini_umnl_6,usb_a", "--episodes", "2",
                                                 "--out", str(root / "demos")])
    assert recorded.exit_code == 0, recorded.output
    segmented = CliRunner().invoke(segment_main, [str(root / "demos"), "--out", str(root / "ds")])
    assert segmented.exit_code == 0, segmented.output
    return root / "ds"


def _contents(root: Path) -> dict:
    """All that training reads from a dataset: every row's images and vectors, the windows, the episode table
    it splits by, the normalization stats and the image shapes."""
    data = WindowDataset(root, n_obs_steps=2, horizon=16, outcomes=None, image_features=IMAGES)
    manifest = data.manifest
    return {"images": data._images, "vectors": data._vectors, "phase": data._phase.tolist(),
            "rows": data._episode_of_row.tolist(),
            "windows": [data.obs_index, data.action_index, data.action_is_pad, data.first_row],
            "episodes": [(e["episode_index"], e["connector"], e["outcome"], e["length"]) for e in manifest["episodes"]],
            "stats": policy_stats(manifest), "shapes": {name: manifest["features"][name]["shape"] for name in IMAGES}}


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys() or a["images"] != b["images"] or a["phase"] != b["phase"] or a["rows"] != b["rows"]:
        return False
    if a["episodes"] != b["episodes"] or a["shapes"] != b["shapes"] or a["vectors"].keys() != b["vectors"].keys():
        return False
    if not all(np.array_equal(a["vectors"][k], b["vectors"][k], equal_nan=True) for k in a["vectors"]):
        return False
    if not all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a["windows"], b["windows"], strict=True)):
        return False
    return a["stats"].keys() == b["stats"].keys() and all(
        a["stats"][f].keys() == b["stats"][f].keys()
        and all(np.allclose(a["stats"][f][k], b["stats"][f][k], rtol=1e-6, atol=0) for k in a["stats"][f])
        for f in a["stats"])


def _without_row_group(data: bytes, path: Path, dropped: int) -> bytes:
    path.write_bytes(data)
    source = pq.ParquetFile(path)
    kept = [source.read_row_group(i) for i in range(source.num_row_groups) if i != dropped]
    with pq.ParquetWriter(path.with_suffix(".tmp"), source.schema_arrow, compression="zstd") as writer:
        for table in kept:
            writer.write_table(table)
    return path.with_suffix(".tmp").read_bytes()


def _mutations(name: str, data: bytes, rng: np.random.Generator, truncations: int, flips: int):
    """(description, damaged bytes): cuts at random lengths and single flipped bits at random positions."""
    for n in sorted(rng.integers(0, len(data), truncations)):
        yield f"{name} cut to {n} of {len(data)} bytes", data[:n]
    for position, bit in zip(rng.integers(0, len(data), flips), rng.integers(0, 8, flips), strict=True):
        damaged = bytearray(data)
        damaged[position] ^= 1 << bit
        yield f"{name} bit {bit} of byte {position} flipped", bytes(damaged)


def test_damaged_shards_and_manifests_are_refused_in_one_line_or_read_exactly(dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    expected = _contents(copy)
    rng = np.random.default_rng(24)
    shard, manifest = copy / SHARD, copy / "manifest.json"
    shard_bytes, manifest_bytes = shard.read_bytes(), manifest.read_bytes()
    groups = pq.ParquetFile(shard).num_row_groups
    cases = [*_mutations("shard", shard_bytes, rng, truncations=60, flips=160),
             *((f"shard without row group {i} of {groups}", _without_row_group(shard_bytes, tmp_path / "g.parquet", i))
               for i in range(groups)),
             *_mutations("manifest", manifest_bytes, rng, truncations=40, flips=120)]
    refused, read_exactly = [], []
    for what, damaged in cases:
        target = manifest if what.startswith("manifest") else shard
        target.write_bytes(damaged)
        try:
            contents = _contents(copy)
        except DatasetError as err:
            message = str(err)
            assert "\n" not in message and message.startswith(str(copy)), f"{what}: {message!r}"
            refused.append(what)
        except Exception as err:  # the property: nothing but a DatasetError escapes
            pytest.fail(f"{what}: {type(err).__name__}: {err}")
        else:
            assert _same(contents, expected), f"{what}: read without an error, but with other values"
            read_exactly.append(what)
        finally:
            shard.write_bytes(shard_bytes)
            manifest.write_bytes(manifest_bytes)
    assert len(cases) >= 300 and all(f"row group {i} of" in " ".join(refused) for i in range(groups))
    assert any(w.startswith("shard cut") for w in refused) and any(w.startswith("manifest cut") for w in refused)
    assert read_exactly, "no damage was harmless: the check should accept a flip in, e.g., an unused float"
