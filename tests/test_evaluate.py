"""`motionscale evaluate`: baselines against the golden fixture, a tiny trained model on SUMO
shards (JSON layout, determinism, sane modes), decoding back to the world frame, CLI errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionscale import cli
from motionscale.errors import ConfigError
from motionscale.evaluate.evaluator import GROUPS
from motionscale.examples import stack_arrays
from motionscale.evaluate.truth import future_truth
from motionscale.predict.frames import decode_rollouts, frame_to_world
from motionscale.predict.predictors import ModelPredictor, rollout_chunks
from motionscale.evaluate.sources import open_eval_data
from motionscale.metrics import womd_motion_metrics
from motionscale.metrics.womd import METRIC_NAMES
from motionscale.tokens.tokenizer import VerletTokenizer

EVALUATE = "motionscale.evaluate.commands"
GOLDEN_SCENES = {
    "637f20cafde22ff8": "motion_data_one_scenario.tfrecord",
    "ee519cf571686d19": "womd_scenario_input.tfrecord",
}


@pytest.fixture(autouse=True)
def _evaluate_registered(monkeypatch):
    """Run the real `motionscale` entry point with the evaluate command wired in."""
    if EVALUATE not in cli.COMMAND_GROUPS:
        monkeypatch.setattr(cli, "COMMAND_GROUPS", cli.COMMAND_GROUPS + (EVALUATE,))


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """Sampling tiny models is latency-bound: extra intra-op threads only contend (tens of times
    slower on a loaded 2-core machine)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _run(capsys, *args) -> tuple[int, str, str]:
    code = cli.main(["evaluate", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def _evaluate_json(capsys, *args) -> dict:
    code, out, err = _run(capsys, *args, "--json", "--no-progress")
    assert code == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def sumo_run(tmp_path_factory):
    """A 16-scenario SUMO set, its womd-preset shards (30 % validation) and a 5-step model."""
    root = tmp_path_factory.mktemp("evaluate")
    data, shards, run = root / "D", root / "S", root / "R"
    commands = [
        ["data", "synth", "--out", data, "--scenarios", 16, "--seed", 1, "--segment-seconds", 9.1],
        ["data", "prepare", data, "--preset", "womd", "--out", shards, "--val-fraction", 0.3, "--no-progress"],
        ["train", "--data", shards, "--layers", 1, "--width", 16, "--batch", 4, "--budget-flops", 1e15,
         "--max-steps", 5, "--out", run, "--quiet"],
    ]
    for command in commands:
        assert cli.main([str(c) for c in command]) == 0
    return {"shards": shards, "run": run}


@pytest.fixture(scope="module")
def model_result(sumo_run):
    """The tiny model evaluated twice with one seed and once with another (JSON reports)."""
    mp = pytest.MonkeyPatch()
    if EVALUATE not in cli.COMMAND_GROUPS:
        mp.setattr(cli, "COMMAND_GROUPS", cli.COMMAND_GROUPS + (EVALUATE,))
    out = sumo_run["run"] / "eval"
    common = ["evaluate", "--checkpoint", sumo_run["run"], "--data", sumo_run["shards"], "--rollouts", 16,
              "--batch", 3, "--threads", 1, "--no-progress", "--json"]
    reports = []
    try:
        for n, seed in enumerate((3, 3, 4)):
            path = out / f"{n}.json"
            assert cli.main([str(c) for c in common + ["--seed", seed, "--out", path]]) == 0
            reports.append(json.loads(path.read_text()))
    finally:
        mp.undo()
    return reports


@pytest.mark.parametrize("scenario", sorted(GOLDEN_SCENES))
def test_constant_velocity_reproduces_the_golden_fixture_metrics(capsys, data_dir, scenario):
    """CV through `evaluate` (tracks_to_predict, one mode) equals the official-op arrays of the
    golden fixture's constant-velocity mode fed to womd_motion_metrics directly."""
    report = _evaluate_json(capsys, "--baseline", "constant-velocity", "--data",
                            data_dir / "womd" / GOLDEN_SCENES[scenario], "--agents", "tracks-to-predict")
    with np.load(data_dir / "womd_metrics_golden" / f"scenario_{scenario}__A_const_velocity.npz") as npz:
        golden = {key: npz[key] for key in npz.files if key not in ("object_id", "scenario_id")}
    golden["prediction_trajectory"] = golden["prediction_trajectory"][:, :, 2:3]  # mode 2 is constant velocity
    golden["prediction_score"] = np.ones_like(golden["prediction_score"][:, :, 2:3])
    expected = womd_motion_metrics(**golden)
    womd = report["metrics"]["womd"]
    for name in METRIC_NAMES:
        np.testing.assert_allclose(womd[name], expected[name], atol=1e-6, err_msg=name)
    # One mode: minADE over the 16 steps of the AV and the other vehicles is the op's vehicle minADE at 8 s.
    disp = report["metrics"]["displacement"]
    n_veh = disp["av"]["agents"] + disp["vehicle"]["agents"]
    pooled = sum((disp[g]["min_ade"] or 0.0) * disp[g]["agents"] for g in ("av", "vehicle")) / n_veh
    assert pooled == pytest.approx(womd["by_type"]["vehicle"]["8s"]["min_ade"], abs=1e-6)
    assert disp["all"]["wade"] == pytest.approx(disp["all"]["min_ade"])
    assert disp["all"]["agents"] == len(golden["prediction_ground_truth_indices"][0])
    # The typed report reads the JSON back whole, and names what the nested keys named.
    from motionscale.evaluate.results import EvaluationReport

    typed = EvaluationReport.from_dict(report)
    assert typed.to_dict() == report
    assert typed.metrics.womd["vehicle"]["8s"].min_ade == womd["by_type"]["vehicle"]["8s"]["min_ade"]
    assert typed.metrics.displacement["all"].agents == disp["all"]["agents"]


def test_baselines_on_every_real_sample_and_plots(capsys, data_dir, tmp_path):
    plots = tmp_path / "plots"
    cv = _evaluate_json(capsys, "--baseline", "constant-velocity", "--data", data_dir / "womd", "--plots", plots,
                        "--plot-examples", 2)
    ctrv = _evaluate_json(capsys, "--baseline", "ctrv", "--data", data_dir / "womd")
    assert cv["metrics"]["examples"] == 3 and cv["settings"]["modes"] == 1
    assert cv["metrics"]["displacement"]["all"]["agents"] == 24  # 8 modeled agents per scene
    assert ctrv["metrics"]["displacement"]["all"]["min_ade"] != cv["metrics"]["displacement"]["all"]["min_ade"]
    assert len(cv["plots"]) == 2
    for path in cv["plots"]:
        assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_model_report_layout(model_result, sumo_run):
    report = model_result[0]
    assert set(report) == {"predictor", "data", "settings", "counts", "metrics"}
    assert report["data"] == {"path": str(sumo_run["shards"]), "kind": "shards", "split": "validation"}
    metrics = report["metrics"]
    manifest = json.loads((sumo_run["shards"] / "manifest.json").read_text())
    assert metrics["examples"] == manifest["counts"]["validation"]
    assert set(metrics["displacement"]) == set(GROUPS)
    assert metrics["displacement"]["all"]["agents"] == sum(metrics["displacement"][g]["agents"] for g in GROUPS[1:])
    assert metrics["displacement"]["all"]["agents"] > 0
    for name in METRIC_NAMES:
        assert len(metrics["womd"][name]) == 9
    assert set(metrics["womd"]["by_type"]) == {"vehicle", "pedestrian", "cyclist"}
    assert set(metrics["womd"]["by_type"]["vehicle"]) == {"3s", "5s", "8s"}
    all_agents = metrics["displacement"]["all"]
    # minADE over 12 modes can only beat the probability-weighted ADE.
    assert 0 < all_agents["min_ade"] <= all_agents["wade"]
    rates = [r for r in metrics["womd"]["miss_rate"] if r != -1]  # -1: no agent of that type (the op's value)
    assert rates and 0 <= min(rates) and max(rates) <= 1


def test_model_evaluation_is_deterministic_for_a_seed(model_result):
    first, again, other = (r["metrics"] for r in model_result)
    for m in (first, again, other):
        m.pop("timing")
    assert first == again
    assert first != other


def test_modes_are_sane(sumo_run):
    from motionscale.train.checkpoint import load_trained_model

    model, config = load_trained_model(sumo_run["run"])
    data = open_eval_data([str(sumo_run["shards"])], config)
    items = list(data.items())[:3]
    arrays = stack_arrays(items)
    predictor = ModelPredictor(model, config, rollouts=16, seed=0)
    twelve, six, many = predictor.predict(items, arrays, (12, 6, 20))
    num_m = config.num_modeled_agents
    assert twelve.trajectories.shape == (3, num_m, 12, config.future_steps, 2)
    assert six.trajectories.shape == (3, num_m, 6, config.future_steps, 2)
    assert not six.joint  # per-agent (marginal) modes by default
    for modes in (twelve, six, many):
        np.testing.assert_allclose(modes.probabilities.sum(axis=-1), 1.0)
        assert np.all(np.diff(modes.probabilities, axis=-1) <= 1e-12)  # sorted by probability
        assert np.isfinite(modes.trajectories).all()
    # 16 rollouts cannot fill 20 modes: the rest is padding of probability 0.
    assert many.valid.sum(axis=-1).max() <= 16 and np.all(many.probabilities[~many.valid] == 0)
    # The modes start near each agent's current position (world frame), not near the origin.
    current = np.stack([it.scene.tracks.xy[it.example.modeled.track_index, it.example.current_index] for it in items])
    first_step = six.trajectories[:, :, 0, 0]
    valid = arrays["modeled/valid"]
    assert np.all(np.hypot(*(first_step - current)[valid].T) < 20.0)


def test_sampling_in_memory_bounded_chunks_is_reproducible(sumo_run):
    from motionscale.train.checkpoint import load_trained_model

    assert rollout_chunks(4, 64, 1000, 40_000) == [10] * 6 + [4]
    assert rollout_chunks(4, 8, 1000, 10**9) == [8]
    assert rollout_chunks(100, 3, 10**6, 1) == [1, 1, 1]
    model, config = load_trained_model(sumo_run["run"])
    items = list(open_eval_data([str(sumo_run["shards"])], config).items())[:2]
    arrays = stack_arrays(items)
    tiny = ModelPredictor(model, config, rollouts=10, seed=5, memory_mb=1e-3)  # one rollout per call
    tokens = tiny.sample_tokens(arrays)
    assert tuple(tokens.shape) == (2, 10, config.num_modeled_agents, config.future_steps)
    assert 0 <= int(tokens.min()) and int(tokens.max()) < config.tokens.offsets_per_axis ** 2
    again = ModelPredictor(model, config, rollouts=10, seed=5, memory_mb=1e-3).sample_tokens(arrays)
    assert np.array_equal(tokens.numpy(), again.numpy())


@pytest.mark.parametrize("source", ["womd", "sumo"])
def test_ground_truth_tokens_decode_to_the_ground_truth(source, data_dir, sumo_run):
    """Target tokens -> decode -> world frame reproduce the scene's future within the tokenizer's error."""
    from motionscale.examples import preset

    path = [str(data_dir / "womd")] if source == "womd" else [str(sumo_run["shards"])]
    data = open_eval_data(path, None if source == "sumo" else preset("womd"))
    items = list(data.items())
    arrays = stack_arrays(items)
    config = data.config
    world = decode_rollouts(arrays["modeled/tokens"][:, None], arrays, VerletTokenizer(config.tokens))[:, 0]
    truth = [future_truth(it.scene, it.example.current_index, it.example.modeled.track_index, config.future_steps,
                          config.action_stride) for it in items]
    truth_xy, truth_valid = np.stack([t[0] for t in truth]), np.stack([t[1] for t in truth])
    mask = truth_valid & arrays["modeled/token_valid"]
    assert mask.sum() > 50
    error = np.hypot(*(world - truth_xy)[mask].T)
    assert error.max() < 0.3
    # The torch decoder (used for sampled rollouts) agrees with the numpy one.
    import torch

    torch_world = decode_rollouts(torch.from_numpy(arrays["modeled/tokens"][:, None].astype(np.int64)), arrays,
                                  VerletTokenizer(config.tokens))[:, 0]
    np.testing.assert_allclose(torch_world[mask], world[mask], atol=1e-3)
    # frame_to_world inverts the example frame: the decoding origins are the agents' current positions.
    origin = frame_to_world(arrays["modeled/current_xy"], arrays["frame_pose"])
    current = np.stack([it.scene.tracks.xy[it.example.modeled.track_index, it.example.current_index] for it in items])
    valid = arrays["modeled/valid"]
    np.testing.assert_allclose(origin[valid], current[valid], atol=1e-3)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--data", "x"], "exactly one of --checkpoint"),
        (["--data", "x", "--baseline", "ctrv", "--checkpoint", "r"], "exactly one of --checkpoint"),
        (["--data", "/nonexistent/file.tfrecord", "--baseline", "ctrv"], "/nonexistent/file.tfrecord"),
        (["--baseline", "ctrv"], "no example to evaluate"),  # AV2: a 6 s future is too short for womd
    ],
)
def test_cli_errors_exit_2_with_one_line(capsys, av2_scenario_dir, args, message):
    if args == ["--baseline", "ctrv"]:
        args = args + ["--data", av2_scenario_dir]
    code, out, err = _run(capsys, *args, "--no-progress")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("motionscale: error:")


# -- inference-compute sweeps: nested rollouts ---------------------------------------------------

def test_nested_rollout_sweep_matches_separate_evaluations_and_oracle_min_ade_falls(sumo_run, capsys):
    common = ["--checkpoint", sumo_run["run"], "--data", sumo_run["shards"], "--batch", 3, "--threads", 1,
              "--seed", 7, "--max-examples", 6, "--modes", 8, "--womd-modes", 6]
    sweep = _evaluate_json(capsys, *common, "--rollouts", "1,2,4,8")
    single = _evaluate_json(capsys, *common, "--rollouts", 1)
    by_r = sweep["metrics"]["by_rollouts"]
    assert sorted(by_r, key=int) == ["1", "2", "4"] and sweep["settings"]["rollouts"] == 8
    # R = 1 of the sweep is exactly the evaluation that sampled one rollout.
    assert by_r["1"]["displacement"] == single["metrics"]["displacement"]
    assert by_r["1"]["womd"]["by_type"] == single["metrics"]["womd"]["by_type"]
    # With K >= R the modes are the rollouts themselves: the best of more nested rollouts is no worse.
    ades = [by_r[r]["displacement"]["all"]["min_ade"] for r in ("1", "2", "4")] + \
        [sweep["metrics"]["displacement"]["all"]["min_ade"]]
    assert all(b <= a + 1e-9 for a, b in zip(ades, ades[1:])) and ades[-1] < ades[0]
    flops = sweep["settings"]["inference_flops_per_example"]
    assert [flops[r]["model"] for r in ("1", "2", "4", "8")] == sorted(flops[r]["model"] for r in ("1", "2", "4", "8"))


# -- the loss of a checkpoint on any shards, with ablations --------------------------------------

def test_loss_of_a_checkpoint_equals_the_trainers_and_ablations_change_it(sumo_run, tmp_path):
    from motionscale.evaluate.loss import evaluate_loss

    result = evaluate_loss(sumo_run["run"], sumo_run["shards"], ablations=["scene", "roadgraph", "other_agents"],
                           batch_size=7)
    trained = json.loads((sumo_run["run"] / "summary.json").read_text())
    # The same function of the same checkpoint on the same split: the trainer's last validation pass.
    assert result["loss"]["val_loss"] == pytest.approx(trained["val_loss"], rel=1e-6)
    assert result["loss"]["val_loss_vehicle"] == pytest.approx(trained["val_loss_vehicle"], rel=1e-6)
    assert all(result["ablations"][name]["val_loss"] != result["loss"]["val_loss"] for name in result["ablations"])


def test_av_flag_is_hidden_only_from_runs_that_never_trained_it(sumo_run):
    from motionscale.examples.config import preset
    from motionscale.evaluate.loss import evaluate_loss, resolve_av_flag

    assert resolve_av_flag("auto", preset("womd")) == "data"
    assert resolve_av_flag("auto", preset("womd", include_av=False)) == "hidden"
    auto = evaluate_loss(sumo_run["run"], sumo_run["shards"], batch_size=7)
    hidden = evaluate_loss(sumo_run["run"], sumo_run["shards"], batch_size=7, av_flag="hidden")
    assert auto["av_flag"] == "data" and hidden["av_flag"] == "hidden"
    # This run trained with the AV: hiding the flag it learned changes the AV's loss (still the AV's group).
    assert hidden["loss"]["val_loss_av"] != auto["loss"]["val_loss_av"]
    with pytest.raises(ConfigError, match="av_flag"):
        resolve_av_flag("off", preset("womd"))


def test_loss_on_shards_the_model_cannot_read_is_refused_by_field(sumo_run, tmp_path, capsys):
    data = json.loads((sumo_run["shards"] / "manifest.json").read_text())["sources"]
    other = tmp_path / "wide"
    assert cli.main(["data", "prepare", *data, "--preset", "womd", "--max-agents", "40", "--out", str(other),
                     "--no-progress"]) == 0
    capsys.readouterr()
    code, out, err = _run(capsys, "--checkpoint", sumo_run["run"], "--data", other, "--loss")
    assert code == 2 and "scene input 'agents'" in err
    code, out, err = _run(capsys, "--checkpoint", sumo_run["run"], "--data", sumo_run["shards"], "--ablate", "agents")
    assert code == 2 and "other_agents" in err


# -- the evaluation as a function -----------------------------------------------------------------

def _untimed(report: dict) -> dict:
    """A report dict without its wall times (here and in every nested sweep entry)."""
    metrics = {k: v for k, v in report["metrics"].items() if k != "timing"}
    if "by_rollouts" in metrics:
        metrics["by_rollouts"] = {r: {k: v for k, v in m.items() if k != "timing"}
                                  for r, m in metrics["by_rollouts"].items()}
    return {**report, "metrics": metrics}


def test_evaluate_gives_the_report_of_the_command_line(sumo_run, capsys, tmp_path):
    from motionscale.evaluate import EvaluationSettings, evaluate

    flags = ["--checkpoint", sumo_run["run"], "--data", sumo_run["shards"], "--rollouts", "2,4", "--modes", 3,
             "--womd-modes", 3, "--max-examples", 4, "--batch", 3, "--threads", 1, "--seed", 2,
             "--aggregation", "joint"]
    command = _evaluate_json(capsys, *flags, "--out", tmp_path / "cli.json")
    settings = EvaluationSettings(checkpoint=sumo_run["run"], data=[sumo_run["shards"]], rollouts=(4, 2), modes=3,
                                  womd_modes=3, max_examples=4, batch=3, threads=1, seed=2, aggregation="joint",
                                  out=tmp_path / "function.json")
    report = evaluate(settings)
    assert _untimed(report.to_dict()) == _untimed(command)
    assert _untimed(json.loads((tmp_path / "function.json").read_text())) == _untimed(command)
    assert report.settings["rollout_counts"] == [2, 4] and report.settings["aggregation"] == "joint"
    baseline = EvaluationSettings(baseline="ctrv", data=(str(sumo_run["shards"]),), max_examples=2)
    assert _untimed(evaluate(baseline).to_dict()) == _untimed(
        _evaluate_json(capsys, "--baseline", "ctrv", "--data", sumo_run["shards"], "--max-examples", 2))


def test_the_flags_and_their_defaults_are_the_settings_fields():
    import dataclasses

    from motionscale.evaluate import EvaluationSettings
    from motionscale.predict.aggregate import AggregationConfig
    from motionscale.settings import overrides

    parser = cli.build_parser()
    args = parser.parse_args(["evaluate", "--data", "x", "--baseline", "ctrv"])
    fields = {f.name for f in dataclasses.fields(EvaluationSettings)}
    assert fields <= set(vars(args))
    assert EvaluationSettings(**overrides(EvaluationSettings, vars(args))) == EvaluationSettings(data=("x",),
                                                                                               baseline="ctrv")
    given = parser.parse_args(["evaluate", "--data", "x", "y", "--checkpoint", "r", "--rollouts", "16,8,16",
                               "--score-temperature", "0.5", "--mode-scores", "likelihood", "--max-examples", "5"])
    settings = EvaluationSettings(**overrides(EvaluationSettings, vars(given)))
    assert settings.data == ("x", "y") and settings.rollouts == (8, 16) and settings.max_examples == 5
    assert settings.aggregation_config().mode_scores == "likelihood"
    assert settings.aggregation_config().score_temperature == 0.5
    # Unless told, the plain shares of rollouts, as the report scores its modes.
    assert EvaluationSettings(data=("x",), baseline="ctrv").aggregation_config() == AggregationConfig()
    assert AggregationConfig().score_temperature == 1.0


@pytest.mark.parametrize("values, field", [
    ({}, "evaluate.checkpoint"),
    ({"checkpoint": "r", "baseline": "ctrv"}, "exactly one of --checkpoint"),
    ({"baseline": "ctrv", "data": ()}, "evaluate.data"),
    ({"baseline": "ctrv", "womd_modes": 8}, "--womd-modes 8"),
    ({"baseline": "ctrv", "modes": 0}, "evaluate.modes"),
    ({"baseline": "ctrv", "rollouts": (8, 0)}, "evaluate.rollouts"),
    ({"baseline": "ctrv", "top_p": 1.5}, "evaluate.top_p"),
    ({"baseline": "ctrv", "memory_mb": 0}, "evaluate.memory_mb"),
    ({"baseline": "ctrv", "max_examples": 0}, "evaluate.max_examples"),
    ({"baseline": "ctrv", "agents": "all"}, "evaluate.agents"),
    ({"baseline": "ctrv", "aggregation": "pairs"}, "evaluate.aggregation"),
    ({"baseline": "ctrv", "threshold": 0.0}, "threshold"),
    ({"baseline": "ctrv", "score_temperature": -1.0}, "score_temperature"),
    ({"baseline": "kalman"}, "evaluate.baseline"),
    ({"checkpoint": "r", "preset": "womd"}, "evaluate.preset"),
])
def test_settings_refuse_bad_values_by_field(values, field):
    from motionscale.evaluate import EvaluationSettings

    with pytest.raises(ConfigError, match=field.replace(".", r"\.").replace("-", r"\-")):
        EvaluationSettings(**{"data": ("x",), **values})
