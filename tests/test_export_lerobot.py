"""`bunny export --format lerobot`: recorded episodes -> a LeRobotDataset that the real `lerobot` loads.

The episodes are written by the recorder's own writer with known signals; what the dataset must
hold is computed here from the messages themselves. The real lerobot (in a venv of its own: its
torch pins are not the project's) reads the dataset through ``tests/lerobot_reader/read.py``;
``BUNNY_LEROBOT_PYTHON`` names its Python (``.ci/run`` makes it; default ``.venv-lerobot``).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from recorded import LEROBOT_PYTHON, H, W, picture, q0_of, record, toy_pose

from bunny.frames import quat_wxyz_from_matrix
from bunny_services.tools.episodes.cli import export_cli
from bunny_services.tools.episodes.export import ExportError
from bunny_services.tools.episodes.lerobot import export_lerobot

READER = Path(__file__).parent / "lerobot_reader" / "read.py"


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("rec")
    return [record(d / "a.mcap", 0), record(d / "b.mcap", 1, duration_s=1.5, task="handover", success=False)]


@pytest.fixture(scope="module")
def dataset(episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ds") / "demos"
    export_lerobot(episodes, root, fps=10)
    return root


# ----------------------------------------------------------------------------- the files
def test_info_declares_the_robots_features_at_the_fps(dataset: Path) -> None:
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "xarm7-ability"
    assert info["total_episodes"] == 2 and info["total_frames"] == 21 + 16 and info["total_tasks"] == 2
    f = info["features"]
    assert f["observation.state"]["shape"] == [34] and f["observation.state"]["names"][:2] == ["left/joint1",
                                                                                              "left/joint2"]
    assert f["action"]["shape"] == [26] and "right/joint7" in f["action"]["names"]
    assert f["observation.tactile"]["shape"] == [30] and f["observation.tactile"]["names"][0].startswith("left/")
    assert f["observation.environment_state"]["names"] == ["toy/x", "toy/y", "toy/z", "toy/qw", "toy/qx", "toy/qy",
                                                           "toy/qz"]  # the sim's objects, not the ee frames
    cam = f["observation.images.front"]
    assert cam["dtype"] == "video" and cam["shape"] == [H, W, 3] and cam["info"]["video.codec"] == "av1"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(f)


def test_rows_are_the_streams_on_the_grid_and_actions_what_was_applied(dataset: Path) -> None:
    import pyarrow.parquet as pq

    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pydict()
    names = json.loads((dataset / "meta/info.json").read_text())["features"]["observation.state"]["names"]
    first = [i for i, e in enumerate(rows["episode_index"]) if e == 0]
    assert rows["frame_index"][: len(first)] == list(range(21)) and rows["index"] == list(range(37))
    assert np.allclose(rows["timestamp"][:21], np.arange(21) / 10)
    state = np.array(rows["observation.state"])
    assert np.allclose(state[:21, names.index("left/joint1")], [q0_of(k / 10, 0) for k in range(21)], atol=1e-4)
    assert np.allclose(state[21:, names.index("left/joint1")], [q0_of(k / 10, 1) for k in range(16)], atol=1e-4)
    assert np.allclose(np.array(rows["action"])[:, 0], state[:, 0] + 0.1, atol=1e-4)
    assert np.allclose(np.array(rows["observation.tactile"])[:21, 0], 100 * np.arange(21), atol=1.0)
    env = np.array(rows["observation.environment_state"])
    for k in (0, 5, 13):  # the toy's pose at k / 10 s, interpolated between 50 Hz scene states
        T = toy_pose(k / 10)
        assert np.allclose(env[k, :3], T[:3, 3], atol=1e-5)
        assert np.allclose(env[k, 3:], quat_wxyz_from_matrix(T[:3, :3]), atol=1e-4)
    assert set(rows["task_index"][21:]) == {1}


def test_episodes_say_where_their_frames_and_video_are_and_where_they_came_from(dataset: Path) -> None:
    import pyarrow.parquet as pq

    eps = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 21), (21, 37)]
    assert [(e["videos/observation.images.front/from_timestamp"], e["videos/observation.images.front/to_timestamp"])
            for e in eps] == [(0.0, 2.1), (2.1, 3.7)]
    assert [e["tasks"] for e in eps] == [["pick-place"], ["handover"]]
    assert [(e["source_file"], e["success"]) for e in eps] == [("a.mcap", True), ("b.mcap", False)]
    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    assert stats["observation.state"]["count"] == [37] and len(stats["observation.state"]["q50"]) == 34


# ----------------------------------------------------------------------------- the real lerobot reads it
@pytest.fixture(scope="module", params=["torchcodec", "pyav"])
def seen(dataset: Path, tmp_path_factory: pytest.TempPathFactory,
         request: pytest.FixtureRequest) -> tuple[dict, dict]:  # type: ignore[type-arg]
    """What lerobot reads, through each of its video decoders (torchcodec, its default, needs FFmpeg's libraries)."""
    if not LEROBOT_PYTHON.exists():
        pytest.skip(f"no lerobot venv at {LEROBOT_PYTHON} (see .ci/run)")
    out = tmp_path_factory.mktemp("seen")
    frames = ["0", "7", "20", "21", "36"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(out / "hf")}
    proc = subprocess.run([str(LEROBOT_PYTHON), str(READER), str(dataset), str(out), request.param, *frames],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((out / "seen.json").read_text()), dict(np.load(out / "images.npz"))


@pytest.mark.timeout(600)  # lerobot (torch) imports in ~10 s, slower on a loaded machine
def test_lerobot_loads_it_with_its_features_and_tasks(seen: tuple[dict, dict]) -> None:  # type: ignore[type-arg]
    s, _ = seen
    assert s["fps"] == 10 and s["num_episodes"] == 2 and s["num_frames"] == 37
    assert s["camera_keys"] == ["observation.images.front"] and s["tasks"] == ["pick-place", "handover"]
    assert s["features"]["observation.state"]["shape"] == [34]
    assert {"observation.state", "action", "observation.tactile", "observation.images.front"} <= set(s["stats_keys"])


def test_lerobot_frames_hold_what_the_recording_holds(seen: tuple[dict, dict]) -> None:  # type: ignore[type-arg]
    s, images = seen
    by_index = {f["index"]: f for f in s["frames"]}
    for index, episode, k in ((0, 0, 0), (7, 0, 7), (20, 0, 20), (21, 1, 0), (36, 1, 15)):
        f = by_index[index]
        assert (f["episode_index"], f["frame_index"]) == (episode, k)
        assert f["timestamp"] == pytest.approx(k / 10)
        assert f["observation.state"][0] == pytest.approx(q0_of(k / 10, episode), abs=1e-4)
        assert f["action"][0] == pytest.approx(q0_of(k / 10, episode) + 0.1, abs=1e-4)
        assert f["task"] == ("pick-place" if episode == 0 else "handover")
        # the camera frame held at t = k / 10 s: the latest at or before it, j = floor(3 k)
        expected = picture(int(np.floor(k * 3 + 1e-6))).astype(float)
        decoded = images[f"{index}/observation.images.front"].astype(float)
        assert decoded.shape == (H, W, 3)
        assert np.abs(decoded - expected).mean() < 2.0, f"frame {index}: the video is not the camera's frame"
        assert np.abs(decoded - picture(int(np.floor(k * 3 + 1e-6)) + 2)).mean() > 4.0  # nor a neighbour's


def test_a_torch_dataloader_iterates_every_frame_and_chunks_pad_at_the_end(seen: tuple[dict, dict]) -> None:  # type: ignore[type-arg]
    s, _ = seen
    assert sum(b["observation.state"][0] for b in s["batches"]) == 37
    assert s["batches"][0]["observation.images.front"][1:] == [3, H, W]
    chunk = s["action_chunk"]  # frame 0 with delta_timestamps {action: 0, 0.1, 0.2, 0.3}
    assert [a[0] for a in chunk["action"]] == pytest.approx([q0_of(k / 10, 0) + 0.1 for k in range(4)], abs=1e-4)
    assert chunk["is_pad"] == [False] * 4


# ----------------------------------------------------------------------------- bad input
def test_an_episode_with_a_hole_is_left_out_and_the_report_says_where_and_how_long(
        episodes: list[Path], tmp_path: Path) -> None:
    holed = record(tmp_path / "holed.mcap", 2, hole_s=(0.8, 0.7))
    rep = export_lerobot([episodes[0], holed], tmp_path / "ds", fps=10)
    assert [e["file"] for e in rep.episodes] == ["a.mcap"] and rep.steps == 21
    (skip,) = rep.skipped
    assert skip["file"] == "holed.mcap"
    assert "bunny/robot/left/state stops 0.79 s in for 0.71 s" in skip["reason"]
    with pytest.raises(ExportError, match=r"no episode to export.*stops 0\.79 s in for 0\.71 s"):
        export_lerobot([holed], tmp_path / "none", fps=10)
    assert not (tmp_path / "none").exists()  # nothing half-written
    filled = export_lerobot([holed], tmp_path / "filled", fps=10, max_gap_s=1.0)  # a stated, wider limit
    assert filled.steps == 21 and not filled.skipped


def test_touch_in_the_state_for_policies_that_read_only_the_state(episodes: list[Path], dataset: Path,
                                                                  tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    root = tmp_path / "touch"
    export_lerobot(episodes, root, fps=10, images=False, state_with_tactile=True)
    f = json.loads((root / "meta/info.json").read_text())["features"]
    plain = json.loads((dataset / "meta/info.json").read_text())["features"]
    names = plain["observation.state"]["names"] + plain["observation.tactile"]["names"]
    assert f["observation.state"]["names"] == names and f["observation.state"]["shape"] == [34 + 30]
    rows = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    state, touch = np.array(rows["observation.state"]), np.array(rows["observation.tactile"])
    np.testing.assert_array_equal(state[:, 34:], touch)  # the same values, appended
    with pytest.raises(ExportError, match="no touch sensors"):
        export_lerobot(episodes, tmp_path / "none", fps=10, images=False, tactile=False, state_with_tactile=True)


def test_objects_by_position_only_for_a_policy_that_should_not_see_a_round_toys_turn(
        episodes: list[Path], dataset: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    root = tmp_path / "xyz"
    export_lerobot(episodes, root, fps=10, images=False, object_fields=("x", "y", "z"))
    f = json.loads((root / "meta/info.json").read_text())["features"]["observation.environment_state"]
    assert f["names"] == ["toy/x", "toy/y", "toy/z"] and f["shape"] == [3]
    env = np.array(pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()["observation.environment_state"])
    full = np.array(pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pydict()[
        "observation.environment_state"])
    np.testing.assert_array_equal(env, full[:, :3])
    with pytest.raises(ExportError, match="yaw is not one of x, y, z, qw"):
        export_lerobot(episodes, tmp_path / "bad", fps=10, images=False, object_fields=("x", "yaw"))

    # where the object is from a hand: the offset a grasp must get right (the recording's left ee is at 0)
    rel = tmp_path / "rel"
    export_lerobot(episodes, rel, fps=10, images=False, object_fields=("left_ee_dx", "left_ee_dy", "left_ee_dz"))
    f = json.loads((rel / "meta/info.json").read_text())["features"]["observation.environment_state"]
    assert f["names"] == ["toy/left_ee_dx", "toy/left_ee_dy", "toy/left_ee_dz"]
    env = np.array(pq.read_table(rel / "data/chunk-000/file-000.parquet").to_pydict()["observation.environment_state"])
    np.testing.assert_allclose(env, full[:, :3], atol=1e-6)
    with pytest.raises(ExportError, match="an ee frame asked for in --object-fields is not in the recorded scene"):
        export_lerobot(episodes, tmp_path / "noee", fps=10, images=False, object_fields=("right_ee_dx",))


def test_one_side_and_some_objects_for_a_one_handed_task(episodes: list[Path], dataset: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """A policy for a one-handed task learns that arm: the idle one's jitter is neither input nor target."""
    import pyarrow.parquet as pq

    root = tmp_path / "left"
    export_lerobot(episodes, root, fps=10, images=False, sides=("left",), objects=("toy",))
    f = json.loads((root / "meta/info.json").read_text())["features"]
    plain = json.loads((dataset / "meta/info.json").read_text())["features"]
    for key, n in (("observation.state", 17), ("action", 13), ("observation.tactile", 30)):
        names = plain[key]["names"]
        assert f[key]["names"] == [x for x in names if x.startswith("left/")] and f[key]["shape"] == [n]
        ours = np.array(pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()[key])
        full = np.array(pq.read_table(dataset / "data/chunk-000/file-000.parquet").to_pydict()[key])
        np.testing.assert_array_equal(ours, full[:, [names.index(x) for x in f[key]["names"]]])
    assert f["observation.environment_state"]["names"][0] == "toy/x"
    with pytest.raises(ExportError, match="the scene has no cup \\(it has toy\\)"):
        export_lerobot(episodes, tmp_path / "cup", fps=10, images=False, objects=("cup",))
    assert export_cli([*map(str, episodes), "--format", "lerobot", "--sides", "middle", "--out",
                       str(tmp_path / "bad")]) == 1
    assert "--sides 'middle': name left, right or both" in capsys.readouterr().err


def test_demonstrations_that_turn_a_joint_both_ways_are_said_and_one_way_can_be_kept(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the right forearm to +3 or −3 rad for the same task: a regressing policy averages them into neither
    turns = {"p1.mcap": 3.1, "m1.mcap": -3.0, "p2.mcap": 3.3, "m2.mcap": -3.2, "small.mcap": 0.4}
    eps = [record(tmp_path / name, i, right_turn_rad=t, camera=False) for i, (name, t) in enumerate(turns.items())]
    both = export_lerobot(eps, tmp_path / "both", fps=10, images=False)
    (warning,) = both.warnings
    assert warning.startswith("right/joint5 turns two ways: + in 2 episodes (by 3.1 to 3.3 rad), − in 2 (by 3.0 "
                              "to 3.2)") and "--turn right/joint5=-" in warning

    one = export_lerobot(eps, tmp_path / "one", fps=10, images=False, turns=[("right/joint5", -1)])
    assert [e["file"] for e in one.episodes] == ["m1.mcap", "m2.mcap"] and not one.warnings
    assert {s["file"] for s in one.skipped} == {"p1.mcap", "p2.mcap", "small.mcap"}
    assert "p1.mcap: right/joint5 turned + by 3.10 rad" in one.skipped[0]["reason"]

    assert export_cli([*map(str, eps), "--format", "zarr", "--no-images", "--out", str(tmp_path / "z"),
                       "--turn", "right/joint5=+"]) == 0
    err = capsys.readouterr().err
    assert "left out m1.mcap: right/joint5 turned − by 3.00 rad" in err and "warning" not in err
    assert export_cli([*map(str, eps), "--out", str(tmp_path / "bad"), "--turn", "right/joint9=+"]) == 1
    assert "--turn right/joint9: no such state column; the state's: left/joint1" in capsys.readouterr().err
    assert export_cli([*map(str, eps), "--out", str(tmp_path / "bad"), "--turn", "right/joint5"]) == 1
    assert "expected JOINT=+ or JOINT=-" in capsys.readouterr().err


def test_odd_image_sizes_and_fractional_fps_are_refused_with_the_fix(episodes: list[Path], tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="positive whole number"):
        export_lerobot(episodes, tmp_path / "a", fps=7.5)  # type: ignore[arg-type]
    with pytest.raises(ExportError, match=r"even sizes \(pass --image-size"):
        export_lerobot(episodes, tmp_path / "b", image_size=(63, 48))
    assert not (tmp_path / "b").exists()


def test_the_command_line_writes_a_lerobot_dataset_at_30_fps(episodes: list[Path], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ds"
    assert export_cli([*map(str, episodes), "--format", "lerobot", "--fps", "30", "--only-success",
                       "--out", str(out)]) == 0
    assert "1 episodes, 61 steps at 30 Hz" in capsys.readouterr().out
    info = json.loads((out / "meta/info.json").read_text())
    assert info["fps"] == 30 and info["total_frames"] == 61
    assert export_cli([*map(str, episodes), "--format", "lerobot", "--out", str(out)]) == 1  # exists
    assert "exists (use --overwrite)" in capsys.readouterr().err
