"""The README's main job, at a tiny size: every stage runs and the closing table is printed."""

from motionscale.cli import main


def test_demo_runs_end_to_end_and_resumes(tmp_path, capsys):
    argv = ["demo", "--out", str(tmp_path / "demo"), "--scenarios", "8", "--segment-seconds", "12", "--layers", "1",
            "--width", "16", "--budget-flops", "2e9", "--rollouts", "2", "--quiet"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "model vs constant velocity" in out
    table = out[out.index("model vs constant velocity"):]
    assert "all min_ade" in table and "vehicle 8s mAP" in table
    for name in ("scene.png", "run/summary.json", "evaluation/model.json", "evaluation/constant_velocity.json"):
        assert (tmp_path / "demo" / name).exists(), name
    # A second run with the same --out picks up the finished stages.
    assert main(argv) == 0
    assert "training already finished" in capsys.readouterr().out
