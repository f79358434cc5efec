"""The sim config: example file, defaults, strict keys and values with their key path."""
from __future__ import annotations

from pathlib import Path

import pytest

from needlerig.errors import ConfigError
from needlerig.sim_firmware import SimConfig, load_sim_config, sim_config_from_mapping

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sim.yaml"


def test_example_config_loads_with_two_drives():
    config = load_sim_config(EXAMPLE)
    assert [m.address for m in config.bus.modules] == [1, 2]
    assert config.camera.mm_per_px == 0.4265 and config.camera.origin_px == (20.0, 40.0)
    assert config.needle.insertion_mm_per_ustep == pytest.approx(2.0 / 51200)
    assert config.needle.rotation_deg_per_ustep == pytest.approx(0.00703125)


def test_other_top_level_sections_are_ignored(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("bus: {port: /dev/ttyUSB0}\naxes: {}\nsim:\n  needle: {true_radius_mm: 42}\n")
    assert load_sim_config(p).needle.true_radius_mm == 42.0
    q = tmp_path / "empty.yaml"
    q.write_text("axes: {}\n")
    assert load_sim_config(q) == SimConfig()


@pytest.mark.parametrize("mapping,message", [
    ({"needle": {"true_radius_mm": "abc"}}, "sim.needle.true_radius_mm: expected a number"),
    ({"needle": {"radius": 5}}, "sim.needle.radius: unknown key"),
    ({"needle": {"true_radius_mm": -1}}, "sim.needle: true_radius_mm must be > 0"),
    ({"needle": {"bevel_at_zero": "up"}}, "sim.needle.bevel_at_zero: expected one of"),
    ({"bus": {"modules": [{"address": 1}, {"address": 1}]}}, "address 1 is used twice"),
    ({"bus": {"modules": [{"address": 1, "firmware": "V1"}]}}, "sim.bus.modules[0]: firmware must look like"),
    ({"faults": {"drop_probability": 1.5}}, "sim.faults: drop_probability must be within 0..1"),
    ({"needle": {"rotation_address": 7}}, "needle.rotation_address 7 is not a module on the bus"),
    ({"clock": {"kind": "warp"}}, "sim.clock.kind: expected one of"),
    ({"camera": {"origin_px": [1, 2, 3]}}, "sim.camera.origin_px: expected 2 values"),
])
def test_bad_values_name_their_key_path(mapping, message):
    with pytest.raises(ConfigError) as exc:
        sim_config_from_mapping(mapping)
    assert message in str(exc.value)
