"""Training parts that need no data: config refusal, the schedule, TensorBoard event encoding."""

import math
import struct

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from motionscale.data.tfrecord import iter_records
from motionscale.errors import ConfigError
from motionscale.model import ModelConfig
from motionscale.train.config import TrainConfig, from_dict, load_config_file, warmup_for
from motionscale.train.events import EventWriter, encode_event
from motionscale.train.schedule import learning_rate
from motionscale.train.trainer import plan_run


def test_schedule_values_at_warmup_end_and_last_step():
    total, warmup, peak, floor = 1000, 100, 2e-4, 2e-5
    lrs = [learning_rate(s, total, warmup, peak, floor) for s in range(total)]
    assert lrs[0] == pytest.approx(peak / warmup)
    assert lrs[warmup - 1] == pytest.approx(peak)
    assert lrs[-1] == pytest.approx(floor)
    assert max(lrs) == pytest.approx(peak)
    assert all(a >= b for a, b in zip(lrs[warmup - 1:], lrs[warmup:]))  # monotone decay
    mid = warmup + (total - warmup) // 2 - 1
    assert lrs[mid] == pytest.approx((peak + floor) / 2, rel=1e-6)
    with pytest.raises(ValueError):
        learning_rate(total, total, warmup, peak, floor)


def test_warmup_scaled_for_short_runs():
    cfg = TrainConfig()
    assert warmup_for(cfg, 1_000_000) == 3000
    assert warmup_for(cfg, 500) == 50
    assert warmup_for(cfg, 3) == 1
    assert warmup_for(cfg.replace(warmup_steps=20, warmup_cap=0.0), 10) == 9  # never the whole run
    assert (cfg.batch, cfg.warmup_steps) == (512, 3000)  # the report's recipe


def test_runs_of_a_band_share_their_warmup():
    # A band's runs plan different step counts; referred to the band's shortest run, the
    # warm-up is the same for all of them.
    band = TrainConfig(warmup_reference_steps=800)
    assert {warmup_for(band, steps) for steps in (800, 2_400, 12_000, 90_000)} == {80}
    own = TrainConfig()
    assert len({warmup_for(own, steps) for steps in (800, 2_400, 12_000)}) == 3


def test_plan_follows_the_budget():
    model = ModelConfig(layers=2, width=64)
    cfg = TrainConfig(budget_flops=1e12, batch=16)
    plan = plan_run(cfg, model)
    assert plan.train_flops_per_example == 3 * 392675840  # Appendix A formula, E = 593, D = 128
    assert plan.steps == math.ceil(1e12 / plan.train_flops_per_example / 16)
    assert plan.examples == plan.steps * 16


@pytest.mark.parametrize("values, name", [
    ({"layers": 0}, "train.layers"), ({"batch": 2.5}, "train.batch"), ({"budget_flops": -1.0}, "train.budget_flops"),
    ({"min_lr": 1.0}, "train.min_lr"), ({"precision": "fp8"}, "train.precision"), ({"device": "tpu"}, "train.device"),
    ({"bogus_setting": 1}, "bogus_setting"), ({"peak_lr": float("nan")}, "train.peak_lr"),
])
def test_bad_settings_are_refused_by_name(values, name):
    with pytest.raises(ConfigError, match=name.replace(".", r"\.")):
        from_dict(values)


def test_config_files(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('[train]\nlayers = 3\nwidth = 48\nbudget_flops = 1e12\npeak_lr = 1\n')
    cfg = from_dict(load_config_file(toml))
    assert (cfg.layers, cfg.width, cfg.budget_flops, cfg.peak_lr) == (3, 48, 1e12, 1.0)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="bad.json"):
        load_config_file(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config_file(tmp_path / "missing.toml")


def test_config_files_by_section_equal_flat_ones(tmp_path):
    import dataclasses

    from motionscale.train.config import SECTIONS

    assert {f.metadata["section"] for f in dataclasses.fields(TrainConfig)} == set(SECTIONS)
    flat, by_section, nested = tmp_path / "flat.toml", tmp_path / "sections.toml", tmp_path / "nested.toml"
    flat.write_text("layers = 3\npeak_lr = 1e-3\nwarmup_steps = 10\nthreads = 1\n")
    by_section.write_text("[model]\nlayers = 3\n[optim]\npeak_lr = 1e-3\n[schedule]\nwarmup_steps = 10\n"
                          "[runtime]\nthreads = 1\n")
    nested.write_text("[train]\nthreads = 1\n[train.model]\nlayers = 3\n[train.optim]\npeak_lr = 1e-3\n"
                      "[train.schedule]\nwarmup_steps = 10\n")
    configs = [from_dict(load_config_file(p)) for p in (flat, by_section, nested)]
    assert configs[0] == configs[1] == configs[2] != TrainConfig()
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[optim]\nlayers = 3\n")
    with pytest.raises(ConfigError, match=r"optim.layers: layers belongs to the \[model\] section"):
        load_config_file(wrong)
    twice = tmp_path / "twice.toml"
    twice.write_text("layers = 2\n[model]\nlayers = 3\n")
    with pytest.raises(ConfigError, match="layers is given twice"):
        load_config_file(twice)


def _event_class():
    """tensorflow.Event built from a descriptor, independent of the hand encoder."""
    f = descriptor_pb2.FileDescriptorProto(name="ev.proto", package="t", syntax="proto3")
    value = f.message_type.add(name="Value")
    value.field.add(name="tag", number=1, type=9, label=1)
    value.field.add(name="simple_value", number=2, type=2, label=1)
    summary = f.message_type.add(name="Summary")
    summary.field.add(name="value", number=1, type=11, label=3, type_name=".t.Value")
    event = f.message_type.add(name="Event")
    event.field.add(name="wall_time", number=1, type=1, label=1)
    event.field.add(name="step", number=2, type=3, label=1)
    event.field.add(name="file_version", number=3, type=9, label=1)
    event.field.add(name="summary", number=5, type=11, label=1, type_name=".t.Summary")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("t.Event"))


def test_event_encoding_parses_as_protobuf():
    Event = _event_class()
    ev = Event.FromString(encode_event(12.5, 300, scalars={"train_loss": 1.25, "lr": 2e-4}))
    assert ev.wall_time == 12.5 and ev.step == 300
    assert [(v.tag, v.simple_value) for v in ev.summary.value] == [("train_loss", 1.25), ("lr", struct.unpack("<f", struct.pack("<f", 2e-4))[0])]
    assert Event.FromString(encode_event(1.0, 0, file_version="brain.Event:2")).file_version == "brain.Event:2"
    assert Event.FromString(encode_event(1.0, 2**40)).step == 2**40


def test_event_writer_writes_tfrecords(tmp_path):
    writer = EventWriter(tmp_path)
    writer.scalars(5, {"val_loss": 3.0})
    writer.close()
    Event = _event_class()
    events = [Event.FromString(r.data) for r in iter_records(writer.path)]
    assert events[0].file_version == "brain.Event:2"
    assert events[1].step == 5 and events[1].summary.value[0].tag == "val_loss"


def test_settings_check_counts_fields_a_checkpoint_predates_at_their_defaults(tmp_path):
    """A run checkpointed before a setting existed (``train.init``, ``examples.max_route_segments``,
    a modality's ``scales``) resumes; a real change is still refused by name."""
    import dataclasses
    import json

    from motionscale.errors import MotionscaleError
    from motionscale.examples.config import preset
    from motionscale.model.inputs import modalities_for
    from motionscale.shards.store import config_to_dict
    from motionscale.train.checkpoint import check_settings, run_settings

    examples = preset("womd")
    model = ModelConfig(layers=1, width=16, modalities=modalities_for(examples))
    current = run_settings({"train": TrainConfig().to_dict(), "examples": config_to_dict(examples),
                            "model": json.loads(json.dumps(dataclasses.asdict(model)))})
    old = json.loads(json.dumps(current))
    for section, name in (("train", "init"), ("train", "input_scaling"), ("examples", "max_route_segments"),
                          ("examples", "route_segment_length")):
        del old[section][name]
    for spec in old["model"]["modalities"].values():
        del spec["scales"]
    check_settings(old, current, tmp_path / "config.json")
    changed = json.loads(json.dumps(old))
    changed["train"]["peak_lr"] = 1e-3
    with pytest.raises(MotionscaleError, match="train.peak_lr"):
        check_settings(changed, current, tmp_path / "config.json")
