"""The AV fleet and its driver gap (``data synth --av-fleet-share S --av-driver NAME=VALUE``): the
fleet is carved out of the passenger cars without moving any other draw of a run, scenes pick
their AV among the fleet's cars, the fleet's own driver settings reach SUMO and change how the
AV drives (and only the AV), and a dataset without a fleet is byte for byte what it was."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import tomllib

import pytest

from motionscale.data.sources import read_scenes
from motionscale.errors import ConfigError
from motionscale.synth.build import write_vehicle_types
from motionscale.synth.engine import SynthConfig, generate_dataset
from motionscale.synth.stats import dataset_stats
from motionscale.synth.presets import AV_TYPE_ID, parse_av_driver, sample_run_params, with_av_fleet

needs_sumo = pytest.mark.skipif(
    importlib.util.find_spec("libsumo") is None or importlib.util.find_spec("sumo") is None,
    reason="SUMO wheels (eclipse-sumo, libsumo) are not installed",
)

CAUTIOUS = (("accel", 1.0), ("decel", 2.5), ("lc_cooperative", 1.0), ("speed_dev", 0.02), ("speed_factor", 0.55),
            ("tau", 2.5))


@pytest.mark.parametrize("preset", ["city", "urban", "highway"])
def test_the_fleet_takes_its_share_of_the_cars_and_moves_no_other_draw(preset):
    params = sample_run_params(preset, 11)
    fleet = with_av_fleet(params, 0.2, CAUTIOUS)
    assert dataclasses.replace(fleet, vehicle_types=params.vehicle_types) == params
    cars = sum(t.probability for t in params.vehicle_types if t.vclass == "passenger")
    (av,) = [t for t in fleet.vehicle_types if t.type_id == AV_TYPE_ID]
    assert av.vclass == "passenger"
    assert av.probability == pytest.approx(0.2 * cars)
    assert sum(t.probability for t in fleet.vehicle_types) == pytest.approx(sum(t.probability for t in params.vehicle_types))
    others = [t for t in fleet.vehicle_types if t.type_id != AV_TYPE_ID]
    assert [(t.type_id, t.sigma, t.tau) for t in others] == [(t.type_id, t.sigma, t.tau) for t in params.vehicle_types]
    for name, value in CAUTIOUS:
        assert getattr(av, name) == value
    # Without driver settings the fleet's driver is drawn like any other car's: no gap.
    plain = [t for t in with_av_fleet(params, 0.2).vehicle_types if t.type_id == AV_TYPE_ID][0]
    assert 0.85 <= plain.speed_factor <= 1.15 and 0.7 <= plain.tau <= 1.6 and plain.accel is None


def test_only_the_fleet_type_sets_the_optional_sumo_attributes(tmp_path):
    params = with_av_fleet(sample_run_params("city", 3), 0.1, CAUTIOUS)
    write_vehicle_types(params, tmp_path / "types.xml")
    lines = [line for line in (tmp_path / "types.xml").read_text().splitlines() if "<vType " in line]
    av_line = [line for line in lines if f'id="{AV_TYPE_ID}"' in line]
    assert len(av_line) == 1
    assert 'accel="1.000"' in av_line[0] and 'decel="2.500"' in av_line[0] and 'lcCooperative="1.000"' in av_line[0]
    assert 'speedFactor="0.550"' in av_line[0] and 'tau="2.500"' in av_line[0]
    assert not any("accel=" in line for line in lines if line not in av_line)


def test_bad_fleet_settings_are_refused_by_name():
    with pytest.raises(ConfigError, match="av_driver.*needs an AV fleet"):
        SynthConfig(scenarios=1, av_driver=(("tau", 2.0),))
    with pytest.raises(ConfigError, match="av_fleet_share"):
        SynthConfig(scenarios=1, av_fleet_share=1.0)
    with pytest.raises(ConfigError, match="av_fleet_share"):
        SynthConfig(scenarios=1, av_fleet_share=float("nan"))
    with pytest.raises(ConfigError, match="av_driver tau"):
        SynthConfig(scenarios=1, av_fleet_share=0.1, av_driver=(("tau", -1.0),))
    with pytest.raises(ConfigError, match="given more than once"):
        SynthConfig(scenarios=1, av_fleet_share=0.1, av_driver=(("tau", 2.0), ("tau", 1.0)))
    with pytest.raises(ConfigError, match="--av-driver 'headway=2'"):
        parse_av_driver("headway=2")
    with pytest.raises(ConfigError, match="--av-driver accel"):
        parse_av_driver("accel=fast")
    assert parse_av_driver("speed-factor=0.8") == ("speed_factor", 0.8)


@needs_sumo
def test_a_dataset_without_a_fleet_is_what_it_was(tmp_path):
    # Bytes and manifest of the code before the fleet existed (SUMO pinned in pyproject.toml).
    generate_dataset(SynthConfig(scenarios=2, seed=7, segment_seconds=9.1, shard_size=2, preset="city"), tmp_path,
                     show_progress=False)
    (shard,) = sorted(tmp_path.glob("synth.tfrecord-*"))
    assert hashlib.sha256(shard.read_bytes()).hexdigest()[:16] == "1dee27eb20f8ed2f"
    settings = json.loads((tmp_path / "manifest.json").read_text())["settings"]
    assert "av_fleet_share" not in settings and "av_driver" not in settings


def _driving(path) -> tuple[dict, dict]:
    stats = dataset_stats(read_scenes([path]))["av_driving"]
    return stats["av"], stats["other_moving_vehicles"]


@needs_sumo
def test_the_driver_gap_changes_how_the_av_drives_and_only_the_av(tmp_path):
    base = SynthConfig(scenarios=16, seed=5, segment_seconds=20.0, shard_size=16, preset="city", av_fleet_share=0.15)
    generate_dataset(base, tmp_path / "same", show_progress=False)
    generate_dataset(dataclasses.replace(base, av_driver=CAUTIOUS), tmp_path / "gap", show_progress=False)
    same_av, same_others = _driving(tmp_path / "same")
    gap_av, gap_others = _driving(tmp_path / "gap")
    assert same_av["tracks"] == gap_av["tracks"] == 16
    speed, accel = "p90_speed_mps", "mean_abs_accel_mps2"
    # Without the gap the AV drives as its neighbours do; with it, slower and smoother.
    assert 0.85 < same_av[speed] / same_others[speed] < 1.25
    assert 0.85 < same_av[accel] / same_others[accel] < 1.3
    assert gap_av[speed] / gap_others[speed] < 0.8
    assert gap_av[accel] / gap_others[accel] < 0.7
    # The others are (up to the fleet's share among them) the same drivers in both datasets.
    assert gap_others[speed] == pytest.approx(same_others[speed], rel=0.15)


def test_a_study_spec_makes_its_sumo_data_with_the_fleet_and_its_gap():
    from motionscale.study.data import synth_config
    from motionscale.study.plan import plan_study
    from motionscale.study.spec import build_spec, preset_spec

    gap = {"synth_av_fleet_share": 0.1, "synth_av_driver": ["tau=2.5", "speed_factor=0.55"]}
    spec = build_spec({"preset": "cpu-mini-transfer", "data": gap})
    config = synth_config(spec.data)
    assert (config.av_fleet_share, config.av_driver) == (0.1, (("speed_factor", 0.55), ("tau", 2.5)))
    assert build_spec(tomllib.loads(spec.to_toml())) == spec
    # Other data, other runs; a spec without a fleet keeps its digest and run ids.
    plain = preset_spec("cpu-mini-transfer")
    assert not {r.id for r in plan_study(spec)} & {r.id for r in plan_study(plain)}
    assert "synth_av" not in plain.to_toml()
    for data, field in (({"synth_av_driver": ["tau=2"]}, "needs an AV fleet"),
                        ({**gap, "synth_av_driver": ["headway=2"]}, "headway"),
                        ({**gap, "sources": ["scenes"]}, "not to data.shards or data.sources")):
        with pytest.raises(ConfigError, match=field):
            build_spec({"data": data})
