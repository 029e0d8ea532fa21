"""Episodes -> a training dataset in the zarr layout Diffusion Policy and DP3 read.

Alignment (the paper's appendix): every stream is put on one time grid by its capture stamps
(``stamp_ns``), ``t_k = t_0 + k / rate_hz`` from the latest first sample to the earliest last
sample of the required streams (joint states of every recorded side). Joint positions,
commands and tactile counts are linearly interpolated; images are sample-and-hold (the latest
frame captured at or before ``t_k``; the first frame before it arrives). Nothing is filled across a
hole longer than ``max_gap_s`` (``MAX_GAP_S``) in a stream the export uses: such an episode is left
out, and the report says which stream, where and how long (``GapError``).

Layout (zarr format 2, as ``zarr<3`` and DP's ``ReplayBuffer`` read it)::

    data/stamp_ns         (N,)          int64   grid times
    data/state            (N, Ds)       float32 per side: arm q (7), hand q (10)      [left, right]
    data/action           (N, Da)       float32 per side: applied arm q (7), applied hand q_active (6)
                                        (the project's robot; another robot: its joints, named by its file)
    data/img_<camera>     (N, H, W, 3)  uint8   RGB
    data/environment_state (N, 7 x K)  float32 the sim's K objects: x, y, z (m), qw, qx, qy, qz (when recorded)
    data/tactile_force    (N, 30 x S)   float32 FSR counts (wire order per side; a robot file's sensors)
    data/tactile_impulse  (N, 30 x S)   float32 F_k - F_(k-1): counts per export step (0 at k = 0)
    data/tactile_points   (N, 30 x S, 5) float32 FSR site (x, y, z) in the world by FK of the
                                        state, force_active (F > 500), impulse_active (|I| > 50)
    meta/episode_ends     (E,)          int64   cumulative step counts (DP's convention)

The robot is the one the recorder ran (its config in the file), unless given. Actions fall back to
the commanded targets (``bunny/arm/{side}/command``, ...) when the applied ones were not recorded,
and to the next step's measured state when neither was. Root attributes name every column, the
rate, and each episode's file, task and success.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bunny import features as F
from bunny import keys
from bunny.errors import BunnyError
from bunny.messages import SIDES, Side
from bunny.robots.robotfile import Robot, RobotFileError, load_robot
from bunny.service import DEFAULT_ROBOT
from bunny_services.tools.episodes.episode_file import EpisodeFile, Stream, read_episode
from bunny_services.tools.episodes.ways import Turn, Ways, check_turns, wrong_way

log = logging.getLogger("bunny.recorder.export")

FORCE_THRESHOLD = 500.0
IMPULSE_THRESHOLD = 50.0


#: the longest hole in a stream the export fills by interpolation or hold; a longer one skips the episode
MAX_GAP_S = 0.5


class ExportError(BunnyError, ValueError):
    """An episode that cannot be exported (the message says which and why)."""


class GapError(ExportError):
    """A stream of the episode stops for longer than ``max_gap_s`` inside the export window."""


@dataclass
class Aligned:
    """One episode on the export grid."""

    stamp_ns: np.ndarray
    state: np.ndarray
    action: np.ndarray
    state_names: list[str]
    action_names: list[str]
    images: dict[str, np.ndarray] = field(default_factory=dict)
    tactile_force: np.ndarray | None = None
    tactile_impulse: np.ndarray | None = None
    tactile_points: np.ndarray | None = None
    #: ``{side}/<sensor>`` of every recorded hand's touch sensors, the tactile columns' order
    tactile_sites: list[str] = field(default_factory=list)
    #: the sim's objects (``bunny.features``: ``<object>/x .. qz``), when the scene was recorded
    environment: np.ndarray | None = None
    environment_names: list[str] = field(default_factory=list)


def grid(streams: list[Stream], rate_hz: float) -> np.ndarray:
    t0 = max(int(s.t_ns[0]) for s in streams)
    t1 = min(int(s.t_ns[-1]) for s in streams)
    if t1 < t0:
        raise ExportError("the required streams do not overlap in time")
    step_ns = 1e9 / rate_hz
    n = int(np.floor((t1 - t0) / step_ns + 1e-9)) + 1
    return t0 + np.round(np.arange(n) * step_ns).astype(np.int64)


def gaps(stream: Stream, t0_ns: int, t1_ns: int, max_gap_s: float) -> list[tuple[float, float]]:
    """The holes longer than ``max_gap_s`` in ``stream`` within ``[t0_ns, t1_ns]``: (start s after t0, length s).

    The window's ends count as samples' neighbours: a stream that starts late or ends early has a hole there.
    """
    t = stream.t_ns[(stream.t_ns >= t0_ns) & (stream.t_ns <= t1_ns)]
    edges = np.concatenate([[t0_ns], t, [t1_ns]]).astype(np.int64)
    d = np.diff(edges)
    return [(float(edges[i] - t0_ns) * 1e-9, float(d[i]) * 1e-9) for i in np.flatnonzero(d > max_gap_s * 1e9)]


def check_gaps(name: str, streams: list[Stream], t: np.ndarray, max_gap_s: float) -> None:
    """Refuse (``GapError``) to fill any hole longer than ``max_gap_s``: name the stream, where and how long."""
    found = [f"{s.key} stops {start:.2f} s in for {length:.2f} s" for s in streams
             for start, length in gaps(s, int(t[0]), int(t[-1]), max_gap_s)]
    if found:
        raise GapError(f"{name}: {'; '.join(found)} (longer than the {max_gap_s:g} s the export fills; "
                       "raise max_gap_s to fill it anyway)")


def interp(t_ns: np.ndarray, stream: Stream, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (M, D) sampled at ``stream.t_ns`` onto ``t_ns`` (clamped at the ends)."""
    x = (stream.t_ns - stream.t_ns[0]).astype(np.float64)
    xq = (t_ns - stream.t_ns[0]).astype(np.float64)
    values = values.reshape(len(values), -1)
    return np.stack([np.interp(xq, x, values[:, j]) for j in range(values.shape[1])], axis=1)


def hold(t_ns: np.ndarray, stream: Stream) -> np.ndarray:
    """Index of the latest sample at or before each ``t_ns`` (the first sample before it exists)."""
    return np.clip(np.searchsorted(stream.t_ns, t_ns, side="right") - 1, 0, len(stream.t_ns) - 1)


def decode_image(data_b64: str, size: tuple[int, int] | None) -> np.ndarray:
    """A recorded camera frame (its JSON form: base64) as RGB."""
    import base64

    return F.rgb(base64.b64decode(data_b64), size)


def _sides(ep: EpisodeFile) -> list[Side]:
    return [s for s in SIDES if keys.JOINT_STATE(side=s).key in ep.streams]


def _action_stream(ep: EpisodeFile, side: Side, part: str) -> Stream | None:
    applied = (keys.APPLIED_ARM if part == "arm" else keys.APPLIED_HAND)(side=side).key
    commanded = (keys.ARM_COMMAND if part == "arm" else keys.HAND_COMMAND)(side=side).key
    return ep.streams.get(applied) or ep.streams.get(commanded)


def recorded_robot(ep: EpisodeFile) -> Robot:
    """The robot the recorder ran (its ``robot`` setting, saved in the episode's ``recorder_config``)."""
    try:
        name = json.loads(ep.metadata.get("recorder_config", {}).get("json", "{}")).get("robot", DEFAULT_ROBOT)
    except ValueError:
        name = DEFAULT_ROBOT
    try:
        return load_robot(name)
    except RobotFileError as exc:
        raise ExportError(f"{ep.path.name} was recorded with the robot {name!r}, which does not load here "
                          f"(pass --robot): {exc}") from None


def align(ep: EpisodeFile, rate_hz: float = 10.0, *, images: bool = True,
          image_size: tuple[int, int] | None = None, tactile: bool = True, robot: Robot | None = None,
          max_gap_s: float = MAX_GAP_S, object_fields: Sequence[str] = F.POSE_FIELDS,
          sides: Sequence[Side] | None = None, objects: Sequence[str] | None = None) -> Aligned:
    """``object_fields``: of bunny.features.FIELDS, what each sim object holds in ``environment``;
    ``sides``: the arms and hands whose state, action and touch are exported (None: every one
    recorded); ``objects``: the sim's objects in ``environment`` (None: all)."""
    if bad := [f for f in object_fields if f not in F.FIELDS]:
        raise ExportError(f"--object-fields: {', '.join(bad)} is not one of {', '.join(F.FIELDS)}")
    robot = robot if robot is not None else recorded_robot(ep)
    recorded = _sides(ep)
    if sides is not None and (lacking := [s for s in sides if s not in recorded]):
        raise ExportError(f"{ep.path.name}: --sides {', '.join(lacking)}, which it did not record "
                          f"(it has {', '.join(recorded) or 'none'})")
    sides = recorded if sides is None else [s for s in SIDES if s in sides]
    if not sides:
        raise ExportError(f"{ep.path.name}: no joint states recorded")
    states = [ep.streams[keys.JOINT_STATE(side=s).key] for s in sides]
    t = grid(states, rate_hz)
    used = [*states, *(a for s in sides for part in ("arm", "hand") if (a := _action_stream(ep, s, part)))]
    used += [ep.streams[k] for s in sides if tactile and (k := keys.TACTILE(side=s).key) in ep.streams]
    used += [s for s in ep.streams.values() if images and s.schema == "bunny.CameraFrame"]
    scene = ep.streams.get(keys.SIM_SCENE.key)
    used += [scene] if scene is not None else []
    check_gaps(ep.path.name, used, t, max_gap_s)
    state_cols, state_names = [], []
    action_cols, action_names = [], []
    columns: dict[Side, tuple[slice, slice]] = {}
    width = 0
    for side, js in zip(sides, states, strict=True):
        arm = interp(t, js, js.column("arm_q_rad"))
        hand = interp(t, js, js.column("hand_q_rad"))
        arm_names, hand_part = robot.arm[side].joint_names, robot.hands[side]
        if arm.shape[1] != len(arm_names):
            raise ExportError(f"{ep.path.name}: {arm.shape[1]} arm joints recorded, the {robot.name} robot has "
                              f"{len(arm_names)} (pass --robot)")
        n_arm = arm.shape[1]
        columns[side] = slice(width, width + n_arm), slice(width + n_arm, width + n_arm + hand.shape[1])
        width += n_arm + hand.shape[1]
        state_cols += [arm, hand]
        hand_names = (hand_part.full_joint_names if hand.shape[1] == len(hand_part.full_joint_names)
                      else [f"hand{i}" for i in range(hand.shape[1])])
        state_names += [f"{side}/{n}" for n in (*arm_names, *hand_names)]
        arm_cmd, hand_cmd = _action_stream(ep, side, "arm"), _action_stream(ep, side, "hand")
        if arm_cmd is not None:
            action_cols.append(interp(t, arm_cmd, arm_cmd.column("q_rad")))
        else:  # no command recorded: the next measured arm position
            action_cols.append(np.vstack([arm[1:], arm[-1:]]))
        action_names += [f"{side}/{n}" for n in arm_names]
        if hand_cmd is not None:
            action_cols.append(interp(t, hand_cmd, hand_cmd.column("q_active_rad")))
            action_names += [f"{side}/{n}" for n in hand_part.joint_names]
    out = Aligned(t, np.hstack(state_cols).astype(np.float32), np.hstack(action_cols).astype(np.float32),
                  state_names, action_names)
    if images:
        for _key, stream in sorted(ep.streams.items()):
            if stream.schema == "bunny.CameraFrame":
                name = stream.messages[0]["camera"]
                idx = hold(t, stream)
                cache: dict[int, np.ndarray] = {}
                frames = []
                for i in idx:
                    if int(i) not in cache:
                        cache[int(i)] = decode_image(stream.messages[int(i)]["data"], image_size)
                    frames.append(cache[int(i)])
                out.images[name] = np.stack(frames)
    if scene is not None:
        out.environment, out.environment_names = _environment(t, scene, object_fields, objects)
    elif tuple(object_fields) != F.POSE_FIELDS or objects is not None:
        raise ExportError(f"{ep.path.name}: --object-fields or --objects, but no scene state was recorded "
                          "(simulation only)")
    out.tactile_sites = [f"{s}/{n}" for s in sides if keys.TACTILE(side=s).key in ep.streams
                         for n in robot.spec.hands[s].sensor_names]
    if tactile:
        _tactile(ep, columns, t, out, robot)
    return out


def _environment(t: np.ndarray, scene: Stream, fields: Sequence[str],
                 only: Sequence[str] | None = None) -> tuple[np.ndarray, list[str]]:
    """The sim's objects' (those of ``only``, None: all) ``fields`` on the grid: positions
    interpolated, orientations too (then renormalised, w >= 0), offsets from the ee frames too."""
    objects = sorted({b["name"] for b in scene.messages[0]["bodies"]} - F.ROBOT_BODIES)
    if only is not None:
        if lacking := [o for o in only if o not in objects]:
            raise ExportError(f"--objects: the scene has no {', '.join(lacking)} (it has {', '.join(objects)})")
        objects = [o for o in objects if o in only]
    rows = []
    for msg in scene.messages:
        poses = {b["name"]: np.asarray(b["T_world_body"], float) for b in msg["bodies"]}
        ee = {b: poses[b][:3, 3] for b in F.ROBOT_BODIES if b in poses}
        rows.append(np.concatenate([F.object_fields(ee, poses[o]) for o in objects]) if objects else np.zeros(0))
    values = interp(t, scene, np.asarray(rows))
    n = len(F.FIELDS)
    for k in range(len(objects)):
        q = values[:, n * k + 3:n * k + 7]
        values[:, n * k + 3:n * k + 7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    keep = [n * k + F.FIELDS.index(f) for k in range(len(objects)) for f in fields]
    if np.isnan(values[:, keep]).any():
        raise ExportError(f"{scene.key}: an ee frame asked for in --object-fields is not in the recorded scene")
    return values[:, keep].astype(np.float32), F.environment_names(objects, fields)


def _tactile(ep: EpisodeFile, columns: dict[Side, tuple[slice, slice]], t: np.ndarray, out: Aligned,
             robot: Robot) -> None:
    from bunny.foxglove import ArmHandKinematics

    forces, points = [], []
    for side, js_cols in columns.items():
        stream = ep.streams.get(keys.TACTILE(side=side).key)
        if stream is None:
            continue
        force = interp(t, stream, stream.column("fsr_counts"))
        kin = ArmHandKinematics(side, robot)  # (the project's generated sites, or a robot file's sensor links)
        xyz = np.stack([kin.positions(kin.q(s[js_cols[0]].astype(float), s[js_cols[1]].astype(float)),
                                      kin.sensor_frames) for s in out.state])
        if xyz.shape[1] != force.shape[1]:
            raise ExportError(f"{ep.path.name}: {force.shape[1]} touch sensors recorded on the {side} hand, the "
                              f"{robot.name} robot has {xyz.shape[1]} (pass --robot)")
        forces.append(force)
        points.append(xyz)
    if not forces:
        return
    force = np.hstack(forces)
    impulse = np.vstack([np.zeros((1, force.shape[1])), np.diff(force, axis=0)])
    xyz = np.concatenate(points, axis=1)
    flags = np.stack([force > FORCE_THRESHOLD, np.abs(impulse) > IMPULSE_THRESHOLD], axis=-1)
    out.tactile_force = force.astype(np.float32)
    out.tactile_impulse = impulse.astype(np.float32)
    out.tactile_points = np.concatenate([xyz, flags], axis=-1).astype(np.float32)


@dataclass
class ExportReport:
    output: str
    episodes: list[dict[str, Any]]
    steps: int
    #: episodes left out, each ``{"file", "reason"}`` (a gap longer than ``max_gap_s``, a wrong turn)
    skipped: list[dict[str, str]] = field(default_factory=list)
    #: what a policy trained on the dataset would trip on (:class:`~.ways.Ways`)
    warnings: list[str] = field(default_factory=list)


_EXPORTED = tuple(t.pattern.split("/") for t in (
    keys.JOINT_STATE, keys.APPLIED_ARM, keys.APPLIED_HAND, keys.ARM_COMMAND, keys.HAND_COMMAND, keys.TACTILE,
    keys.CAMERA, keys.SIM_SCENE))


def exported_key(key: str) -> bool:
    """A stream the export reads (the others, the operator's hand frames above all, are not even decoded)."""
    chunks = key.split("/")
    return any(len(chunks) == len(p) and all(w in ("*", c) for c, w in zip(chunks, p, strict=True)) for p in _EXPORTED)


def aligned_episodes(paths: list[Path], skipped: list[dict[str, str]], *, only_success: bool = False,
                     turns: Sequence[Turn] = (), ways: Ways | None = None,
                     **align_kw: Any) -> Iterator[tuple[EpisodeFile, Aligned]]:
    """Each episode aligned, one at a time; one with a gap, or that turns a joint of ``turns`` the other
    way, is logged, appended to ``skipped`` and left out. ``ways`` tallies the turns of those yielded."""
    for path in paths:
        ep = read_episode(path, keys=exported_key)
        if only_success and ep.success is not True:
            log.info("skipping %s (success=%s)", path, ep.success)
            continue
        try:
            a = align(ep, **align_kw)
        except GapError as exc:
            log.warning("skipping %s", exc)
            skipped.append({"file": ep.path.name, "reason": str(exc)})
            continue
        try:
            check_turns(turns, a.state_names)
        except KeyError as exc:
            raise ExportError(exc.args[0]) from None
        why = wrong_way(turns, a.state, a.state_names)
        if why is not None:
            log.info("skipping %s: %s", ep.path.name, why)
            skipped.append({"file": ep.path.name, "reason": f"{ep.path.name}: {why}"})
            continue
        if ways is not None:
            ways.add(a.state, a.state_names)
        yield ep, a


def export_zarr(paths: list[Path], output: Path, *, rate_hz: float = 10.0, images: bool = True,
                image_size: tuple[int, int] | None = None, tactile: bool = True,
                overwrite: bool = False, only_success: bool = False, robot: Robot | None = None,
                max_gap_s: float = MAX_GAP_S, turns: Sequence[Turn] = (),
                sides: Sequence[Side] | None = None) -> ExportReport:
    import zarr

    output = Path(output)
    if output.exists() and not overwrite:
        raise FileExistsError(f"{output} exists (use --overwrite)")
    skipped: list[dict[str, str]] = []
    ways = Ways()
    aligned = list(aligned_episodes(paths, skipped, only_success=only_success, turns=turns, ways=ways,
                                    rate_hz=rate_hz, images=images, image_size=image_size, tactile=tactile,
                                    robot=robot, max_gap_s=max_gap_s, sides=sides))
    if not aligned:
        raise ExportError("no episode to export" + "".join(f"; {s['reason']}" for s in skipped))
    first = aligned[0][1]
    for ep, a in aligned[1:]:
        if a.state_names != first.state_names or a.action_names != first.action_names:
            raise ExportError(f"{ep.path.name}: columns differ from {aligned[0][0].path.name}")
    root = zarr.open_group(str(output), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")

    def put(name: str, parts: list[np.ndarray], chunks: tuple[int, ...] | None = None) -> None:
        arr = np.concatenate(parts)
        data.create_array(name, data=arr, chunks=chunks or (min(len(arr), 1024), *arr.shape[1:]))

    put("stamp_ns", [a.stamp_ns for _, a in aligned])
    put("state", [a.state for _, a in aligned])
    put("action", [a.action for _, a in aligned])
    for cam in first.images:
        parts = [a.images[cam] for _, a in aligned]
        put(f"img_{cam}", parts, chunks=(1, *parts[0].shape[1:]))
    if first.environment is not None:
        put("environment_state", [a.environment for _, a in aligned])  # type: ignore[misc]
    if first.tactile_force is not None:
        put("tactile_force", [a.tactile_force for _, a in aligned])  # type: ignore[misc]
        put("tactile_impulse", [a.tactile_impulse for _, a in aligned])  # type: ignore[misc]
        put("tactile_points", [a.tactile_points for _, a in aligned])  # type: ignore[misc]
    ends = np.cumsum([len(a.stamp_ns) for _, a in aligned]).astype(np.int64)
    meta.create_array("episode_ends", data=ends, chunks=(max(1, len(ends)),))
    episodes = [{"file": ep.path.name, "task": ep.task, "success": ep.success, "steps": len(a.stamp_ns)}
                for ep, a in aligned]
    root.attrs.update({
        "format": "bunny-dataset/1", "rate_hz": rate_hz, "state_names": first.state_names,
        "action_names": first.action_names, "environment_names": first.environment_names, "episodes": episodes,
        "tactile": {"force_threshold": FORCE_THRESHOLD, "impulse_threshold": IMPULSE_THRESHOLD,
                    "points_columns": ["x_m", "y_m", "z_m", "force_active", "impulse_active"],
                    "sites": first.tactile_sites},
    })
    return ExportReport(str(output), episodes, int(ends[-1]), skipped, ways.warnings())
