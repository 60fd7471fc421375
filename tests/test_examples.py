"""The example builder: frame, selection, masks, modeled agents, targets, skip reasons."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from motionscale.data.scene import LaneState, MapFeatures, MapFeatureType, Scene, Tracks, TrafficLights
from motionscale.errors import ConfigError
from motionscale.examples import (
    MODALITIES,
    Example,
    Modality,
    Skipped,
    SkipReason,
    build_example,
    build_examples,
    preset,
    register_modality,
    window_currents,
)
from motionscale.examples.modalities import ROADGRAPH_CLASSES, roadgraph_segments
from motionscale.tokens import VerletTokenizer

from factories import straight_state

AV_POSE = (100.0, 50.0, 3.0, np.pi / 3)


def make_scene(steps: int = 91, current: int = 10, **overrides) -> Scene:
    """AV at AV_POSE at the current step driving 10 m/s; agent k (k = 1..6) parked at world
    offset (10 k, 3) from it."""
    x, y, z, h = AV_POSE
    states = [straight_state(steps, current, (x, y), h, 10.0, z)]
    for k in range(1, 7):
        states.append(straight_state(steps, current, (x + 10.0 * k, y + 3.0), 0.0, 0.0, z))
    state = np.stack(states)
    types = np.array([1, 1, 2, 3, 1, 1, 1], np.int8)
    tracks = Tracks(state, np.ones(state.shape[:2], bool), np.arange(100, 107), types)
    lane = np.array([[x, y, 0.0], [x + 40.0, y, 0.0]])  # one 40 m lane, two points
    crosswalk = np.array([[x - 5, y - 5, 0], [x - 5, y + 5, 0], [x - 3, y + 5, 0], [x - 3, y - 5, 0]], float)
    stop = np.array([[x + 20.0, y + 1.0, 0.0]])
    mf = MapFeatures.from_polylines([1, 2, 3], [MapFeatureType.LANE, MapFeatureType.CROSSWALK, MapFeatureType.STOP_SIGN],
                                    [lane, crosswalk, stop], subtypes=[2, 0, 0])
    light_steps = np.arange(steps)
    lights = TrafficLights(light_steps, np.full(steps, 1), np.where(light_steps < 8, LaneState.STOP, LaneState.GO),
                           np.tile([[x + 20.0, y, 0.0]], (steps, 1)))
    fields = dict(scenario_id="synthetic", timestamps=np.arange(steps) * 0.1, current_index=current, tracks=tracks,
                  sdc_index=0, tracks_to_predict=np.array([3, 5]), map_features=mf, traffic_lights=lights,
                  objects_of_interest=np.array([106]))
    fields.update(overrides)
    return Scene(**fields)


def with_tracks(scene: Scene, state=None, valid=None) -> Scene:
    t = scene.tracks
    tracks = Tracks(t.state if state is None else state, t.valid if valid is None else valid, t.ids, t.object_type)
    return dataclasses.replace(scene, tracks=tracks)


def build(scene: Scene, **changes) -> Example:
    result = build_example(scene, scene.current_index, preset("womd", **changes))
    assert isinstance(result, Example), result
    return result


def test_frame_puts_the_av_at_the_origin_heading_plus_x():
    ex = build(make_scene())
    agents = ex.inputs["agents"]
    names = MODALITIES["agents"].feature_names
    now = agents.features[0, -1]
    np.testing.assert_allclose(now[:5], [0, 0, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(now[names.index("vx"):names.index("vy") + 1], [10.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(ex.frame_pose, AV_POSE)
    # One second earlier the AV was 10 m behind itself.
    np.testing.assert_allclose(agents.features[0, 0, :2], [-10.0, 0.0], atol=1e-5)
    # A parked agent at world offset (10, 3) from the AV, rotated by -60 degrees.
    c, s = np.cos(-np.pi / 3), np.sin(-np.pi / 3)
    row = int(np.flatnonzero(ex.modeled.track_index == 1)[0])
    np.testing.assert_allclose(agents.features[row, -1, :2], [c * 10 - s * 3, s * 10 + c * 3], atol=1e-4)
    np.testing.assert_allclose(agents.features[row, -1, 3:5], [np.cos(-np.pi / 3), np.sin(-np.pi / 3)], atol=1e-6)
    np.testing.assert_allclose(agents.features[row, -1, names.index("length"):names.index("height") + 1], [4.5, 2.0, 1.6])


def test_modeled_agents_av_first_then_tracks_to_predict_then_interest_then_nearest():
    ex = build(make_scene())
    m = ex.modeled
    np.testing.assert_array_equal(m.track_index[:7], [0, 3, 5, 6, 1, 2, 4])
    assert m.track_index[7] == -1 and not m.valid[7] and not m.token_valid[7].any()
    np.testing.assert_array_equal(m.is_av, [True] + [False] * 7)
    np.testing.assert_array_equal(m.object_type[:3], [1, 3, 1])
    # Context rows start with the modeled agents in the same order.
    ctx = ex.inputs["agents"]
    assert ctx.valid[:7].all() and not ctx.valid[7:].any()
    np.testing.assert_allclose(ctx.features[1, -1, :2], m.current_xy[1], atol=1e-4)


def test_agents_invalid_now_are_not_modeled_and_duplicates_are_dropped():
    scene = make_scene(tracks_to_predict=np.array([3, 3, 0]))
    valid = scene.tracks.valid.copy()
    valid[3, 10] = False  # tracks_to_predict entry absent at the current step
    ex = build(with_tracks(scene, valid=valid))
    assert 3 not in ex.modeled.track_index
    assert list(ex.modeled.track_index).count(0) == 1
    # Still context (valid at other history steps), after the modeled agents.
    row = int(np.flatnonzero(ex.context_tracks == 3)[0])
    assert row >= ex.modeled.valid.sum()
    np.testing.assert_array_equal(ex.inputs["agents"].valid[row], np.arange(11) != 10)


def test_nearest_context_agents_and_masks():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[2, :5] = False  # appears mid-history
    ex = build(with_tracks(scene, valid=valid), num_modeled_agents=2, max_agents=4, include_av=True)
    ctx = ex.inputs["agents"]
    # Modeled: AV, track 3; then the nearest others: tracks 1 (10 m) and 2 (20 m).
    rows = [0, 3, 1, 2]
    np.testing.assert_array_equal(ex.modeled.track_index, rows[:2])
    np.testing.assert_array_equal(ex.context_tracks, rows)
    xy_now = ctx.features[:, -1, :2]
    for row, track in enumerate(rows):
        expected = np.hypot(AV_POSE[0] + 10.0 * track - AV_POSE[0], 3.0) if track else 0.0
        assert np.hypot(*xy_now[row]) == pytest.approx(expected, abs=1e-4)
    np.testing.assert_array_equal(ctx.valid[3, :5], False)
    assert (ctx.features[3, :5] == 0).all() and ctx.features[3, 5:, -1].min() == 1.0


def test_excluding_the_av_keeps_it_in_the_context():
    ex = build(make_scene(), include_av=False)
    assert 0 not in ex.modeled.track_index and not ex.modeled.is_av.any()
    np.testing.assert_array_equal(ex.modeled.track_index[:6], [3, 5, 6, 1, 2, 4])
    ctx = ex.inputs["agents"]
    # The AV follows the six modeled agents, at the origin.
    np.testing.assert_allclose(ctx.features[6, -1, :2], [0, 0], atol=1e-6)


def test_targets_decode_from_the_tokens_and_future_distance():
    ex = build(make_scene())
    m = ex.modeled
    tok = VerletTokenizer(preset("womd").tokens)
    decoded = tok.decode(m.tokens, m.current_xy.astype(float), m.current_heading.astype(float), m.initial_index)
    err = np.linalg.norm(decoded - m.target_xy, axis=-1)[m.token_valid]
    assert err.max() <= tok.config.bin_size / np.sqrt(2) + 1e-4
    # The AV drives 10 m/s along +x: 80 m in 8 s, targets every 5 m.
    np.testing.assert_allclose(m.target_xy[0, :, 0], 5.0 * np.arange(1, 17), atol=1e-4)
    assert m.future_distance[0] == pytest.approx(80.0, abs=1e-3)
    assert m.future_distance[1:7].max() == pytest.approx(0.0, abs=1e-6)
    # The reference delta the "same delta" token repeats: the AV's last 0.5 s of history, 5 m
    # straight ahead in its own frame (to within a grid bin); parked agents: none.
    np.testing.assert_allclose(m.reference_delta[0], [5.0, 0.0], atol=tok.config.bin_size / 2)
    np.testing.assert_allclose(m.reference_delta[1:7], 0.0, atol=1e-6)
    np.testing.assert_array_equal(m.reference_delta, tok.config.bin_values()[m.initial_index])
    assert ex.total_future_distance == pytest.approx(80.0, abs=1e-3)
    assert m.tokens.shape == (8, 16) and (m.tokens[1:7] == 84).all()  # parked: "same delta" throughout


def test_roadgraph_segments_are_bounded_nearest_first_and_typed():
    scene = make_scene()
    start, end, classes = roadgraph_segments(scene, 5.0)
    length = np.linalg.norm(end - start, axis=1)
    names = [ROADGRAPH_CLASSES[c] for c in classes]
    assert names.count("lane_surface_street") == 8 and np.allclose(length[:8], 5.0)
    # The crosswalk: its 22 m open chain in five 4.4 m arcs, plus the 2 m closing edge.
    assert names.count("crosswalk") == 6 and length[np.array(names) == "crosswalk"].max() <= 4.4 + 1e-9
    assert names.count("stop_sign") == 1 and length[names.index("stop_sign")] == 0.0
    ex = build(scene, max_roadgraph_segments=4)
    rg = ex.inputs["roadgraph"]
    assert rg.features.shape == (4, 1, len(MODALITIES["roadgraph"].feature_names)) and rg.valid.all()
    # The AV stands on the lane start: the nearest segment starts at the origin.
    np.testing.assert_allclose(rg.features[0, 0, :2], [0, 0], atol=1e-6)
    direction = rg.features[:, 0, 6:8]
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 1.0, atol=1e-6)
    # Lane direction (world +x) in the frame rotated by -60 degrees.
    np.testing.assert_allclose(direction[0], [np.cos(-np.pi / 3), np.sin(-np.pi / 3)], atol=1e-6)
    padded = build(scene, max_roadgraph_segments=64).inputs["roadgraph"]
    assert padded.valid.sum() == 15 and (padded.features[15:] == 0).all()


def test_traffic_lights_history_state_and_masks():
    scene = make_scene()
    ex = build(scene)
    tl = ex.inputs["traffic_lights"]
    names = MODALITIES["traffic_lights"].feature_names
    assert tl.features.shape == (16, 11, len(names))
    assert tl.valid[0].all() and not tl.valid[1:].any()
    # History steps 0..10; the light is STOP before step 8, GO from step 8.
    stop, go = names.index("is_stop"), names.index("is_go")
    np.testing.assert_array_equal(tl.features[0, :, stop], [1] * 8 + [0] * 3)
    np.testing.assert_array_equal(tl.features[0, :, go], [0] * 8 + [1] * 3)
    c, s = np.cos(-np.pi / 3), np.sin(-np.pi / 3)
    np.testing.assert_allclose(tl.features[0, -1, :3], [c * 20, s * 20, -3.0], atol=1e-4)
    empty = build(dataclasses.replace(scene, traffic_lights=TrafficLights.empty())).inputs["traffic_lights"]
    assert not empty.valid.any() and (empty.features == 0).all()


@pytest.mark.parametrize(
    ("scene", "reason"),
    [
        (make_scene(sdc_index=-1), SkipReason.NO_VALID_AV),
        (with_tracks(make_scene(), valid=np.where(np.arange(7)[:, None] == 0, np.arange(91) != 10, True)),
         SkipReason.NO_VALID_AV),
        (make_scene(steps=60), SkipReason.TOO_FEW_STEPS),
        (make_scene(current=5), SkipReason.TOO_FEW_STEPS),
        (dataclasses.replace(make_scene(), timestamps=np.arange(91) * 0.2), SkipReason.STEP_RATE),
    ],
)
def test_bad_scenes_are_skipped_with_a_reason(scene, reason):
    result = build_example(scene, scene.current_index, preset("womd"))
    assert isinstance(result, Skipped) and result.reason is reason and result.detail
    assert result.scenario_id == "synthetic"


def test_nan_state_is_skipped_but_nan_at_invalid_steps_is_fine():
    scene = make_scene()
    state = scene.tracks.state.copy()
    state[4, 30, 0] = np.nan
    result = build_example(with_tracks(scene, state=state), 10, preset("womd"))
    assert isinstance(result, Skipped) and result.reason is SkipReason.NON_FINITE_STATE
    assert "track 104" in result.detail and "step 30" in result.detail
    valid = scene.tracks.valid.copy()
    valid[4, 30] = False
    assert isinstance(build_example(with_tracks(scene, state=state, valid=valid), 10, preset("womd")), Example)


def test_no_modeled_agent_when_the_av_is_excluded_and_alone():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[1:, :] = False
    result = build_example(with_tracks(scene, valid=valid), 10, preset("womd", include_av=False))
    assert isinstance(result, Skipped) and result.reason is SkipReason.NO_MODELED_AGENTS


def test_paper_windows_slide_every_1_5_s():
    scene = make_scene(steps=301, current=10)
    config = preset("paper")
    currents = window_currents(scene, config)
    assert currents == list(range(50, 301 - 110, 15))
    results = list(build_examples(scene, config))
    assert len(results) == len(currents) and all(isinstance(r, Example) for r in results)
    assert results[0].inputs["agents"].features.shape[1] == 51 and results[0].modeled.tokens.shape == (8, 22)
    short = list(build_examples(make_scene(), config))
    assert len(short) == 1 and short[0].reason is SkipReason.TOO_FEW_STEPS


def test_a_registered_modality_is_built_without_touching_the_builder():
    name = "test_route"
    if name not in MODALITIES:
        @register_modality(name, ("x", "y", "valid"), rows="max_traffic_lights", static=True)
        def route(ctx):
            rows = ctx.config.max_traffic_lights
            xy = ctx.points(ctx.scene.tracks.state[ctx.scene.sdc_index, ctx.current_index:, 0:2])[::10][:rows]
            features = np.zeros((rows, 1, 3), np.float32)
            features[: len(xy), 0] = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
            return Modality(features, features[..., 2] > 0)
    ex = build(make_scene(), modalities=("agents", name))
    assert set(ex.inputs) == {"agents", name}
    np.testing.assert_allclose(ex.inputs[name].features[1, 0, :2], [10.0, 0.0], atol=1e-4)
    assert f"{name}/features" in ex.arrays()
    # The model's input sizes follow from the registration alone, without building an example.
    from motionscale.model.inputs import modalities_for

    config = preset("womd", modalities=("agents", name))
    spec = modalities_for(config)[name]
    assert (spec.num_elements, spec.num_steps, spec.feature_dim) == ex.inputs[name].features.shape
    with pytest.raises(ConfigError):
        preset("womd", modalities=("agents", "no_such_modality"))


def test_config_validation():
    with pytest.raises(ConfigError):
        preset("womd", num_modeled_agents=10, max_agents=8)
    with pytest.raises(ConfigError):
        preset("nuscenes")
    with pytest.raises(ConfigError):
        preset("womd", history_steps=0)


def test_real_womd_scenes(womd_scenario_path, womd_scenario_input_path):
    from motionscale.data.sources import read_scenes

    config = preset("womd")
    for scene in read_scenes([womd_scenario_path, womd_scenario_input_path]):
        (ex,) = list(build_examples(scene, config))
        assert isinstance(ex, Example)
        m = ex.modeled
        assert m.track_index[0] == scene.sdc_index and m.is_av[0]
        expected = [int(i) for i in scene.tracks_to_predict if i != scene.sdc_index]
        assert list(m.track_index[1:1 + len(expected)]) == expected
        arrays = ex.arrays()
        assert arrays["agents/features"].shape == (64, 11, 15) and arrays["roadgraph/features"].shape == (512, 1, 30)
        assert arrays["traffic_lights/features"].shape == (16, 11, 14) and arrays["modeled/tokens"].shape == (8, 16)
        assert all(np.isfinite(a).all() for a in arrays.values() if a.dtype.kind == "f")
        np.testing.assert_allclose(arrays["agents/features"][0, -1, :5], [0, 0, 0, 1, 0], atol=1e-5)
        assert ex.inputs["roadgraph"].valid.all()
        # Roadgraph rows are nearest first.
        rg = ex.inputs["roadgraph"].features[:, 0]
        assert np.hypot(*rg[0, :2]) < 10.0
        assert m.token_valid[m.valid].mean() > 0.5


def test_scene_without_map_or_lights_gives_all_invalid_rows():
    scene = dataclasses.replace(make_scene(), map_features=MapFeatures.empty(), traffic_lights=TrafficLights.empty())
    ex = build(scene)
    for name in ("roadgraph", "traffic_lights"):
        assert not ex.inputs[name].valid.any() and (ex.inputs[name].features == 0).all()
    assert ex.inputs["roadgraph"].features.shape == (512, 1, 30)


def test_future_distance_bridges_gaps_in_the_targets():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[0, 31:60] = False  # AV targets at 2.5..4.5 s missing (scene steps 35..55)
    valid[0, 81:] = False  # and everything after 7 s
    ex = build(with_tracks(scene, valid=valid))
    m = ex.modeled
    np.testing.assert_array_equal(np.flatnonzero(~m.token_valid[0]), [4, 5, 6, 7, 8, 14, 15])
    # Still a straight 10 m/s path: 70 m to the last valid target at 7 s.
    assert m.future_distance[0] == pytest.approx(70.0, abs=1e-3)
