from pathlib import Path

import pytest
from click.testing import CliRunner

from cdp_data.collect_cli import main as collect_main
from cdp_sim.connectors import load_connector
from cdp_sim.errors import ConfigError

PAPER_CONNECTORS = {
    "te_mini_umnl_6": "in", "te_umnl_15": "in", "te_mini_umnl_4": "in",
    "te_micro_mnl_6_black": "out", "molex_6": "out", "usb_a": "out",
}


def test_the_papers_six_connectors_ship_in_and_out_of_domain(connector_names):
    assert sorted(connector_names) == sorted(PAPER_CONNECTORS)
    for name, domain in PAPER_CONNECTORS.items():
        spec = load_connector(name)
        assert spec.domain == domain
        assert 0 < spec.clearance_mm <= 0.1
        assert spec.keys and not spec.turns_that_mate()
        assert "approximated" in spec.source


def test_connector_appearance_differs_between_parts(connector_names):
    colours = {load_connector(n).housing_rgba for n in connector_names}
    assert len(colours) == len(connector_names)


def test_list_connectors_prints_one_name_per_line(connector_names):
    result = CliRunner().invoke(collect_main, ["--list-connectors"])
    assert result.exit_code == 0
    assert result.output.split() == connector_names


def _spec_file(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


GOOD = (Path(__file__).parents[2] / "cdp_sim" / "connectors" / "te_mini_umnl_6.toml").read_text()


def test_a_user_connector_file_loads_without_code(tmp_path):
    path = _spec_file(tmp_path, "my_part", GOOD.replace('name = "te_mini_umnl_6"', 'name = "my_part"'))
    assert load_connector(path).name == "my_part"


@pytest.mark.parametrize(("edit", "field"), [
    (lambda t: t.replace("mating_depth_mm = 7.5\n", ""), "mating_depth_mm"),
    (lambda t: t.replace("clearance_mm = 0.05", "clearance_mm = -0.05"), "clearance_mm"),
    (lambda t: t + "\nwobble_mm = 1.0\n", "wobble_mm"),
    (lambda t: t.replace('side = "+x"', 'side = "+q"'), "side"),
    (lambda t: t.replace("pin_rows = 2", 'pin_rows = "two"'), "pin_rows"),
])
def test_invalid_connector_file_gives_one_line_naming_file_and_field(tmp_path, edit, field):
    path = _spec_file(tmp_path, "te_mini_umnl_6", edit(GOOD))
    with pytest.raises(ConfigError) as err:
        load_connector(path)
    assert str(path) in str(err.value) and field in str(err.value)
    result = CliRunner().invoke(collect_main, ["--connector", str(path), "--episodes", "1"])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and field in lines[0]
    assert "Traceback" not in result.output


def test_a_key_layout_that_mates_both_ways_is_rejected(tmp_path):
    symmetric = GOOD.replace("[[keys]]", "[[keys]]\nside = \"-x\"\noffset_mm = -2.2\nwidth_mm = 2.0\n"
                             "depth_mm = 0.9\n\n[[keys]]", 1)
    with pytest.raises(ConfigError, match="symmetric"):
        load_connector(_spec_file(tmp_path, "te_mini_umnl_6", symmetric))


def test_collect_runs_scripted_demos_and_writes_outcomes(tmp_path):
    import json

    result = CliRunner().invoke(collect_main, ["--connector", "te_mini_umnl_4,usb_a", "--episodes", "2",
                                               "--seed", "3", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "4/4 succeeded" in result.output
    rows = json.loads((tmp_path / "index.json").read_text())["episodes"]
    assert [(r["connector"], r["seed"]) for r in rows] == [
        ("te_mini_umnl_4", 3), ("te_mini_umnl_4", 4), ("usb_a", 3), ("usb_a", 4)]
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == [r["file"] for r in rows]
