"""`motionscale data inspect/show` on the real samples, and one-line errors with exit status 2."""

import json

import pytest

from motionscale.cli import build_parser, main
from motionscale.data.tfrecord import write_records


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_every_command_has_help(capsys):
    parser = build_parser()
    actions = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    for name, sub in actions[0].choices.items():
        assert sub.description, name
        for inner in sub._actions:
            if inner.__class__.__name__ == "_SubParsersAction":
                for leaf_name, leaf in inner.choices.items():
                    assert leaf.description, f"{name} {leaf_name}"
    with pytest.raises(SystemExit) as exit_info:
        main(["data", "inspect", "--help"])
    assert exit_info.value.code == 0
    assert "--per-scenario" in capsys.readouterr().out


def test_inspect_per_scenario_json(capsys, womd_scenario_path, av2_scenario_dir):
    code, out, _ = run(capsys, "data", "inspect", str(womd_scenario_path), str(av2_scenario_dir), "--json", "--per-scenario")
    assert code == 0
    rows = {r["scenario_id"]: r for r in json.loads(out)}
    womd = rows["637f20cafde22ff8"]
    assert (womd["n_steps"], womd["n_tracks"], womd["sdc_track_index"], womd["n_map_features"]) == (91, 83, 82, 301)
    assert womd["object_type_counts"]["vehicle"] == 70
    assert womd["object_type_counts"]["pedestrian"] == 10
    assert womd["object_type_counts"]["cyclist"] == 3
    assert isinstance(womd["tracks_to_predict"], list) and womd["tracks_to_predict"]
    av2 = rows["0a1e6f0a-1817-4a98-b02e-db8c9327d151"]
    assert (av2["n_tracks"], av2["n_steps"]) == (58, 110)


def test_inspect_table_totals(capsys, data_dir):
    code, out, _ = run(capsys, "data", "inspect", str(data_dir / "womd"))
    assert code == 0
    assert out.splitlines()[0].startswith("scenarios            3")


def test_show_writes_a_png(capsys, tmp_path, womd_scenario_path):
    out_file = tmp_path / "scene.png"
    code, out, _ = run(capsys, "data", "show", str(womd_scenario_path), "--out", str(out_file))
    assert code == 0 and "637f20cafde22ff8" in out
    assert out_file.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out_file.stat().st_size > 20_000


def test_show_unknown_scenario(capsys, tmp_path, womd_scenario_path):
    out_file = tmp_path / "scene.png"
    code, _, err = run(capsys, "data", "show", str(womd_scenario_path), "--scenario", "nope", "--out", str(out_file))
    assert code == 2 and "637f20cafde22ff8" in err and not out_file.exists()


def _corrupt_inputs(tmp_path, womd_scenario_path):
    raw = womd_scenario_path.read_bytes()
    cases = {}
    cases["missing"] = tmp_path / "missing.tfrecord"
    text = tmp_path / "text.tfrecord"
    text.write_text("hello, I am not a TFRecord\n" * 10)
    cases["not_tfrecord"] = text
    truncated = tmp_path / "truncated.tfrecord"
    truncated.write_bytes(raw[: len(raw) // 2])
    cases["truncated"] = truncated
    flipped = bytearray(raw)
    flipped[5000] ^= 0x40
    crc = tmp_path / "crc.tfrecord"
    crc.write_bytes(bytes(flipped))
    cases["crc"] = crc
    garbage = tmp_path / "garbage.tfrecord"
    write_records(garbage, [b"\xff\xfe\xfd not a protobuf message" * 3])
    cases["unparsable"] = garbage
    return cases


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file"), ("not_tfrecord", "length checksum"), ("truncated", "truncated"),
    ("crc", "data checksum"), ("unparsable", "record 0"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, womd_scenario_path, case, message):
    path = _corrupt_inputs(tmp_path, womd_scenario_path)[case]
    out_file = tmp_path / "scene.png"
    for argv in (["data", "inspect", str(path)], ["data", "show", str(path), "--out", str(out_file)]):
        code, _, err = run(capsys, *argv)
        assert code == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and message in lines[0], lines
        assert "Traceback" not in err
        assert not out_file.exists()


def test_skip_corrupt_reads_on(capsys, tmp_path, womd_scenario_path, womd_scenario_input_path):
    cases = _corrupt_inputs(tmp_path, womd_scenario_path)
    code, out, err = run(capsys, "data", "inspect", str(cases["crc"]), str(cases["unparsable"]),
                         str(womd_scenario_input_path), "--skip-corrupt", "--json")
    assert code == 0
    summary = json.loads(out)
    assert summary["scenarios"] == 1 and summary["skipped_records"] == 2
    assert "skipped 2 corrupt record(s)" in err


def test_parquet_without_expected_columns(capsys, tmp_path, av2_scenario_dir):
    import pyarrow.parquet as pq

    source = next(av2_scenario_dir.glob("scenario_*.parquet"))
    folder = tmp_path / "av2"
    folder.mkdir()
    table = pq.read_table(source)
    broken = folder / source.name
    pq.write_table(table.drop(["position_x"]), broken)
    for other in av2_scenario_dir.glob("log_map_archive_*.json"):
        (folder / other.name).write_bytes(other.read_bytes())
    code, _, err = run(capsys, "data", "inspect", str(broken))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1
    assert str(broken) in lines[0] and "position_x" in lines[0]
