"""The DPA dataset: recording, LeRobot round trip, features and stats, integrity check, rerun recording."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from assets_defs.pa_dataset import _content_hash
from maptca.data.collect import collect_demos, recording_jobs
from maptca.data.dpa import DPA_EPISODES, load_dpa, read_dpa_meta, write_dpa
from maptca.data.features import ACTION, ACTION_TASK_SPACE, DONE, OBS_ENV_STATE, OBS_STATE, REWARD, dpa_features
from maptca.data.integrity import check_dpa
from maptca.data.pa_specs import pa_language, pa_specs
from maptca.data.recorder import CameraConfig, SessionRecorder
from maptca.data.sessions import covered_pairs, recording_sessions
from maptca.sim.robot import ARMS
from maptca.sim.tasks import PRIMITIVE_ACTIONS


@pytest.fixture(scope="module")
def dpa(smoke_dpa):
    return smoke_dpa


def test_sessions_cover_every_pa_and_arm():
    pairs = covered_pairs()
    assert {p for p, _ in pairs} == set(PRIMITIVE_ACTIONS)
    assert {a for _, a in pairs} == set(ARMS)
    # every PA by both arms (left-handed tilts come from the mirrored LH#3 scene)
    assert pairs == sorted((p, a) for p in PRIMITIVE_ACTIONS for a in ARMS)
    with pytest.raises(ValueError, match="rounds"):
        recording_jobs(0, seed=0)


def test_lerobot_round_trip(dpa):
    root, demos, summary = dpa
    ds = load_dpa(root)
    good = [d for d in demos if d.success]
    assert ds.num_episodes == len(good) == summary.total_episodes
    assert ds.num_frames == sum(d.length for d in good) == summary.total_frames
    _, rows = read_dpa_meta(root)
    starts = np.cumsum([0] + [d.length for d in good])
    for i in (0, len(good) // 2, len(good) - 1):
        demo, row = good[i], rows[i]
        assert (row["pa"], row["arm"], row["object"], row["target"], row["seed"]) == \
            (demo.pa, demo.arm, demo.object, demo.target, demo.seed)
        for t in (0, demo.length - 1):
            frame = ds[int(starts[i] + t)]
            assert int(frame["episode_index"]) == i and int(frame["frame_index"]) == t
            assert frame["task"] == demo.language
            np.testing.assert_array_equal(frame[OBS_STATE].numpy(), demo.state[t].astype(np.float32))
            np.testing.assert_array_equal(frame[OBS_ENV_STATE].numpy(), demo.environment_state[t].astype(np.float32))
            np.testing.assert_array_equal(frame[ACTION].numpy(), demo.action[t].astype(np.float32))
            np.testing.assert_array_equal(frame[ACTION_TASK_SPACE].numpy(), demo.command[t].astype(np.float32))
            assert float(frame[REWARD]) == demo.reward[t]
            assert bool(frame[DONE]) == (t == demo.length - 1)


def test_features_and_stats(dpa):
    root, demos, _ = dpa
    ds = load_dpa(root)
    for key, spec in dpa_features().items():
        assert ds.meta.features[key]["dtype"] == spec["dtype"]
        assert tuple(ds.meta.features[key]["shape"]) == tuple(spec["shape"])
    assert ds.fps == 25 and ds.meta.robot_type == "ur3_allegro_bimanual"
    good = [d for d in demos if d.success]
    state = np.concatenate([d.state for d in good]).astype(np.float32)
    np.testing.assert_allclose(ds.meta.stats[OBS_STATE]["mean"], state.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ds.meta.stats[OBS_STATE]["min"], state.min(0))
    np.testing.assert_allclose(ds.meta.stats[OBS_STATE]["max"], state.max(0))
    # stds are exact (float64), also for the nearly constant wrist joints far from zero
    np.testing.assert_allclose(ds.meta.stats[OBS_STATE]["std"], state.astype(np.float64).std(0), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(ds.meta.stats[ACTION]["std"], np.concatenate([d.action for d in good]).astype(
        np.float32).astype(np.float64).std(0), rtol=1e-4, atol=1e-7)
    # object positions are real poses on the table (not padding), quaternions are unit
    env = np.concatenate([d.environment_state for d in good])
    assert (env[:, 2] > 0.69).all()
    np.testing.assert_allclose(np.linalg.norm(env[:, 3:7], axis=1), 1.0, atol=1e-6)


def test_only_successful_demos_and_failures_counted(dpa, tmp_path):
    root, demos, _ = dpa
    meta, rows = read_dpa_meta(root)
    assert all(r["success"] for r in rows)
    # a demo marked failed is counted, not stored
    failed = [d for d in demos if d.success][:2]
    for d in failed:
        d_fail = type(d)(**{**d.__dict__, "success": False})
        demos_with_failure = [d_fail if x is d else x for x in demos]
        break
    s = write_dpa(iter(demos_with_failure), tmp_path / "ds", "t/x", fps=25)
    assert s.total_failures == meta["summary"]["total_failures"] + 1
    assert s.failures[failed[0].pa][failed[0].arm] >= 1
    assert s.total_episodes == meta["summary"]["total_episodes"] - 1
    assert set(meta["pa_specs"]) == set(PRIMITIVE_ACTIONS)


def test_recording_is_reproducible_and_its_hash_location_free(dpa, tmp_path):
    """The content hash is the DPA's data version (what lets a re-record leave D_RAG and the plans as they are):
    the same seeds give the same demos on any worker count, and the same demos written elsewhere the same hash."""
    root, demos, _ = dpa
    jobs = recording_jobs(1, seed=3)[:3]
    serial = list(collect_demos(jobs, workers=0, progress=False))
    pooled = [d for d in demos if d.seed in {seed for _, seed in jobs}]
    assert len(serial) == len(pooled) > 0
    for a, b in zip(serial, pooled):
        assert (a.pa, a.arm, a.seed, a.success) == (b.pa, b.arm, b.seed, b.success)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
    elsewhere = tmp_path / "moved" / "dpa"
    write_dpa(iter(demos), elsewhere, "maptca/dpa", fps=25, config={"rounds": 1})
    assert _content_hash(elsewhere) == _content_hash(root)
    write_dpa(iter(demos), elsewhere, "maptca/dpa", fps=25, config={"rounds": 2})
    assert _content_hash(elsewhere) != _content_hash(root)


def test_every_episode_ends_on_its_sparse_reward(dpa):
    _, demos, _ = dpa
    for d in demos:
        if d.success:
            assert d.reward[-1] == 1.0, (d.pa, d.arm, d.session)
            assert set(np.unique(d.reward)) <= {0.0, 1.0}
    # grasps start unrewarded: the object rests on the table when the hand sets off
    assert all(d.reward[0] == 0.0 for d in demos if d.pa == "grasp")


def test_integrity_check_passes_on_good_data(dpa):
    root, _, _ = dpa
    assert check_dpa(root, covered_pairs()) == []


def _copy(root, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


def _data_file(root):
    return sorted((root / "data").rglob("*.parquet"))[0]


def test_integrity_check_names_nan(dpa, tmp_path):
    root = _copy(dpa[0], tmp_path)
    f = _data_file(root)
    table = pq.read_table(f)
    actions = np.stack(table.column(ACTION).to_numpy(zero_copy_only=False)).copy()
    actions[5, 3] = np.nan
    import pyarrow as pa
    col = pa.array(list(actions.astype(np.float32)), type=table.schema.field(ACTION).type)
    pq.write_table(table.set_column(table.schema.get_field_index(ACTION), ACTION, col), f)
    problems = check_dpa(root)
    assert any("'action'" in p and "non-finite" in p for p in problems), problems


def test_integrity_check_names_wrong_stats(dpa, tmp_path):
    root = _copy(dpa[0], tmp_path)
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    stats[OBS_ENV_STATE]["mean"][0] += 0.05
    stats_path.write_text(json.dumps(stats))
    problems = check_dpa(root)
    assert problems and all("observation.environment_state" in p and "mean" in p for p in problems), problems


def test_integrity_check_names_missing_pa_and_bad_metadata(dpa, tmp_path):
    root = _copy(dpa[0], tmp_path)
    ep = pq.read_table(root / DPA_EPISODES).to_pylist()
    for r in ep:
        if r["pa"] == "tilt":
            r["pa"] = "hold"   # no tilt left at all
    import pyarrow as pa
    pq.write_table(pa.Table.from_pylist(ep[:-1]), root / DPA_EPISODES)
    problems = check_dpa(root, covered_pairs())
    assert any("['tilt']" in p for p in problems), problems
    assert any("lists" in p and "episodes" in p for p in problems), problems


def test_integrity_check_names_truncated_file(dpa, tmp_path):
    root = _copy(dpa[0], tmp_path)
    f = _data_file(root)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    problems = check_dpa(root)
    assert len(problems) == 1 and "does not load with lerobot" in problems[0], problems


def test_rerun_recording(dpa, tmp_path):
    rr = pytest.importorskip("rerun")
    from maptca.viz.rerun_dpa import write_dpa_recording

    root, demos, _ = dpa
    out = write_dpa_recording(root, tmp_path / "demos.rrd", per_pa=1)
    assert len(out["episodes"]) == len(PRIMITIVE_ACTIONS)   # one per PA
    table = rr.dataframe.load_recording(out["path"]).view(index="step", contents="/**").select().read_all()
    assert table.num_rows == out["frames"] > 0
    cols = set(table.column_names)
    assert {f"/reward/{pa}:Scalars:scalars" for pa in PRIMITIVE_ACTIONS} <= cols
    assert "/world/robot/left:LineStrips3D:strips" in cols and "/world/object:Points3D:positions" in cols


def test_camera_stream_round_trip(tmp_path):
    """The optional camera: rendered frames go into the dataset and lerobot reads them back."""
    session = next(s for s in recording_sessions() if s.name == "lh2_pull/left")
    recorder = SessionRecorder(camera=CameraConfig(width=32, height=24))
    try:
        (demo,) = recorder.record(session, seed=0)
    except Exception as e:  # noqa: BLE001 - no OpenGL here at all
        pytest.skip(f"cannot render offscreen here: {e}")
    finally:
        recorder.close()
    assert demo.images.shape == (demo.length, 24, 32, 3) and demo.images.std() > 0
    write_dpa([demo], tmp_path / "cam", "t/cam", fps=25, image_shape=(24, 32, 3))
    ds = load_dpa(tmp_path / "cam")
    img = ds[3]["observation.images.front"]   # (3, H, W) float in [0, 1]
    assert tuple(img.shape) == (3, 24, 32)
    np.testing.assert_allclose(img.permute(1, 2, 0).numpy() * 255, demo.images[3], atol=1)


def test_exact_episode_stats_match_numpy():
    from maptca.data.dpa import exact_episode_stats

    x = np.random.default_rng(0).normal(3.0, 1e-4, size=(50, 4)).astype(np.float32)
    st = exact_episode_stats({"a": x, "r": x[:, :1]})
    np.testing.assert_allclose(st["a"]["std"], x.astype(np.float64).std(0), rtol=1e-9)
    np.testing.assert_allclose(st["a"]["q50"], np.median(x.astype(np.float64), 0), rtol=1e-12)
    assert st["a"]["count"].tolist() == [50] and st["r"]["mean"].shape == (1,)


def test_pa_specs_and_language():
    specs = pa_specs()
    assert set(specs) == set(PRIMITIVE_ACTIONS)
    assert specs["grasp"]["success_conditions"][1]["value"] == 0.02
    assert all(s["reward"]["type"] == "sparse" for s in specs.values())
    assert pa_language("grasp", "right", "apple", None) == "grasp the apple with the right hand"
    assert pa_language("push", "right", "drawer", None) == "push the drawer closed with the right hand"
    assert pa_language("push", "left", "tray", "serve_zone") == "push the tray to the serve zone with the left hand"
    with pytest.raises(ValueError, match="'fly'"):
        pa_language("fly", "left", "apple", None)
    with pytest.raises(ValueError, match="needs a target"):
        pa_language("move", "left", "apple", None)
