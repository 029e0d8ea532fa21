"""hand-retarget logic: couplings, Eq. 1 and its gradient, the variants, known shapes, safety."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from bunny.frames import mano21, operator_keypoints
from bunny.human_hand import blend, fist, joint_poses, open_hand, pinch, spread
from bunny.messages import HandPose
from bunny.robots import (
    FINGERTIP_NAMES,
    HAND_ACTIVE_JOINT_NAMES,
    HAND_JOINT_NAMES,
    pip_exact_derivative,
    pip_exact_joint,
    pip_linear_joint,
)
from bunny_services.hand_retarget.config import HandSpec, SolverSpec, load_hand_spec
from bunny_services.hand_retarget.coupling import EXACT_LAWS
from bunny_services.hand_retarget.filters import LowPass, limit_step
from bunny_services.hand_retarget.optimizer import VectorRetargeter
from bunny_services.hand_retarget.retarget import HandChannel

SIDES = ("left", "right")
PASSIVE = {"index_q2": "index_q1", "middle_q2": "middle_q1", "ring_q2": "ring_q1", "pinky_q2": "pinky_q1"}


@cache
def spec_and_urdf(name: str) -> tuple[HandSpec, str]:
    spec, base = load_hand_spec(name)
    return spec, spec.model_urdf(base)


def retargeter(side: str, variant: str = "reduced", coupling: str | None = None,
               pinch_vector: bool = False) -> VectorRetargeter:
    spec, urdf = spec_and_urdf(f"{side}_ability{'_pinch' if pinch_vector else ''}.yaml")
    return VectorRetargeter(spec, urdf, variant=variant, coupling=coupling)  # type: ignore[arg-type]


def channel(side: str, **kw: object) -> HandChannel:
    spec, urdf = spec_and_urdf(f"{side}_ability.yaml")
    return HandChannel(spec, urdf, **kw)  # type: ignore[arg-type]


def keypoints(angles: np.ndarray, side: str) -> np.ndarray:
    return mano21(operator_keypoints(joint_poses(angles, side), side))  # type: ignore[arg-type]


def random_q_active(rng: np.random.Generator, r: VectorRetargeter) -> np.ndarray:
    return rng.uniform(r.active_lower + 0.05, r.active_upper - 0.05)


def passive_ok(r: VectorRetargeter, q_full: np.ndarray, law: str) -> None:
    """q_full follows the coupling exactly and is inside every limit."""
    assert np.all(q_full >= r.full_lower - 1e-12) and np.all(q_full <= r.full_upper + 1e-12)
    by_name = dict(zip(r.spec.full_joints, q_full, strict=True))
    for passive, source in PASSIVE.items():
        expected = pip_exact_joint(by_name[source]) if law == "exact" else pip_linear_joint(by_name[source])
        assert by_name[passive] == pytest.approx(float(np.clip(expected, 0.0, 1.844)), abs=1e-12)


# ----------------------------------------------------------------------------- hand files
@pytest.mark.parametrize("side", SIDES)
def test_shipped_hand_files_use_the_wire_and_mujoco_joint_orders(side: str) -> None:
    for name in (f"{side}_ability.yaml", f"{side}_ability_pinch.yaml"):
        spec, _ = load_hand_spec(name)
        assert spec.side == side
        assert tuple(spec.active_joints) == HAND_ACTIVE_JOINT_NAMES
        assert tuple(spec.full_joints) == HAND_JOINT_NAMES
        assert {v.robot_task for v in spec.vectors[:5]} == set(FINGERTIP_NAMES)
        assert [v.human_task for v in spec.vectors[:5]] == [4, 8, 12, 16, 20]


def test_a_hand_file_with_inconsistent_joints_or_a_bad_rotation_is_rejected() -> None:
    spec, _ = spec_and_urdf("right_ability.yaml")
    data = spec.model_dump()
    with pytest.raises(ValidationError, match="full_joints"):
        HandSpec.model_validate({**data, "full_joints": data["full_joints"][:-1]})
    with pytest.raises(ValidationError, match="rotation"):
        HandSpec.model_validate({**data, "R_robot_operator": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]})
    with pytest.raises(ValidationError, match="source"):
        bad = [{**p, "source": "index_q2"} for p in data["passive_joints"]]
        HandSpec.model_validate({**data, "passive_joints": bad})


# ----------------------------------------------------------------------------- couplings
def test_the_fast_exact_law_matches_the_reference_and_its_derivative_is_right() -> None:
    for q1 in np.linspace(0.0, 1.74, 97):
        q2, dq2 = EXACT_LAWS["ability_pip"](float(q1))
        assert q2 == pytest.approx(float(pip_exact_joint(q1, clamp=False)), abs=1e-12)
        assert dq2 == pytest.approx(float(pip_exact_derivative(q1)), abs=1e-12)
        h = 1e-6
        fd = (EXACT_LAWS["ability_pip"](q1 + h)[0] - EXACT_LAWS["ability_pip"](q1 - h)[0]) / (2 * h)
        assert dq2 == pytest.approx(fd, abs=1e-7)


# ----------------------------------------------------------------------------- Eq. 1 gradient
@pytest.mark.parametrize("variant, coupling", [("reduced", "exact"), ("reduced", "linear"),
                                               ("free", "linear"), ("constrained", "exact")])
def test_the_gradient_is_the_gradient_of_the_objective(variant: str, coupling: str) -> None:
    rng = np.random.default_rng(7)
    for side in SIDES:
        r = retargeter(side, variant, coupling, pinch_vector=True)
        for _ in range(5):
            x = rng.uniform(r.x_lower + 0.05, r.x_upper - 0.05)  # away from the clamped ends
            x_prev = rng.uniform(r.x_lower, r.x_upper)
            target = rng.normal(0.0, 0.08, (len(r.spec.vectors), 3))
            value, grad = r.objective(x, target, x_prev)
            h = 1e-6
            fd = np.array([(r.objective(x + h * e, target, x_prev)[0]
                            - r.objective(x - h * e, target, x_prev)[0]) / (2 * h)
                           for e in np.eye(r.nx)])
            assert value > 0
            np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def test_a_clamped_passive_joint_has_zero_slope_and_the_gradient_stays_exact() -> None:
    r = retargeter("right", "reduced", "exact")
    x = np.array([0.002, 0.3, 0.5, 0.7, 0.4, -0.5])  # index at q1 ~ 0: exact law below 0, clamped
    target = np.random.default_rng(1).normal(0.0, 0.08, (5, 3))
    _, grad = r.objective(x, target, x)
    h = 1e-7
    fd = [(r.objective(x + h * e, target, x)[0] - r.objective(x - h * e, target, x)[0]) / (2 * h) for e in np.eye(6)]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


# ----------------------------------------------------------------------------- recoverability
@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("coupling", ["exact", "linear"])
def test_targets_made_by_the_robot_itself_are_recovered_with_zero_error(side: str, coupling: str) -> None:
    rng = np.random.default_rng(3)
    r = retargeter(side, "reduced", coupling)
    for _ in range(6):
        q_true = random_q_active(rng, r)
        target = r.robot_vectors(r.full_from_active(q_true))
        r.reset()
        for _ in range(4):  # the smoothness term pulls towards the previous frame: a few frames
            sol = r.solve(target)
        assert sol.success
        err = np.linalg.norm(r.robot_vectors(sol.q_full) - target, axis=1)
        assert err.max() < 1e-3, err
        np.testing.assert_allclose(sol.q_active, q_true, atol=0.02)
        passive_ok(r, sol.q_full, coupling)


@pytest.mark.parametrize("variant", ["free", "constrained"])
def test_comparison_variants_solve_the_same_problem(variant: str) -> None:
    rng = np.random.default_rng(5)
    r = retargeter("right", variant, "linear")
    q_true = random_q_active(rng, r)
    target = r.robot_vectors(r.full_from_active(q_true))
    for _ in range(6):
        sol = r.solve(target)
    assert sol.success
    assert np.linalg.norm(r.robot_vectors(sol.q_full) - target, axis=1).max() < 3e-3
    passive_ok(r, sol.q_full, "linear") if variant == "constrained" else None


# ----------------------------------------------------------------------------- known shapes
@pytest.mark.parametrize("side", SIDES)
def test_a_flat_hand_gives_fingers_near_their_lower_limits(side: str) -> None:
    r = retargeter(side)
    sol = r.solve(r.target_vectors(keypoints(open_hand(), side)))
    q = dict(zip(r.spec.active_joints, sol.q_active, strict=True))
    for finger in ("index_q1", "middle_q1", "ring_q1", "pinky_q1"):
        assert q[finger] < 0.2, q
    assert q["thumb_q2"] < 0.6, q  # flexor mostly open


@pytest.mark.parametrize("side", SIDES)
def test_a_fist_gives_fingers_near_their_upper_limits(side: str) -> None:
    r = retargeter(side)
    sol = r.solve(r.target_vectors(keypoints(fist(), side)))
    q = dict(zip(r.spec.active_joints, sol.q_active, strict=True))
    for finger in ("index_q1", "middle_q1", "ring_q1", "pinky_q1"):
        assert q[finger] > 1.3, q
    assert q["thumb_q1"] < -1.0, q  # the rotator brings the thumb across the palm


@pytest.mark.parametrize("side", SIDES)
def test_a_pinch_brings_thumb_and_index_tips_within_a_centimetre(side: str) -> None:
    r = retargeter(side, pinch_vector=True)
    for _ in range(3):
        sol = r.solve(r.target_vectors(keypoints(pinch(), side)))
    tips = r.robot_vectors(sol.q_full)  # vectors 0 and 1: base -> thumb tip, base -> index tip
    assert np.linalg.norm(tips[0] - tips[1]) < 0.010
    # Spread: the opposite: thumb far from the index.
    sol = r.solve(r.target_vectors(keypoints(spread(), side)))
    tips = r.robot_vectors(sol.q_full)
    assert np.linalg.norm(tips[0] - tips[1]) > 0.08


def test_left_and_right_hands_retarget_mirror_poses_to_the_same_joints() -> None:
    for angles in (open_hand(), fist(), pinch(), blend(open_hand(), fist(), 0.4)):
        sols = [retargeter(side).solve(retargeter(side).target_vectors(keypoints(angles, side))) for side in SIDES]
        np.testing.assert_allclose(sols[0].q_active, sols[1].q_active, atol=0.12)


# ----------------------------------------------------------------------------- the channel
def scripted_sequence(n: int) -> list[np.ndarray]:
    poses = [open_hand(), fist(), pinch(), spread(), open_hand()]
    return [blend(poses[(i // 40) % 4], poses[(i // 40) % 4 + 1], (i % 40) / 40) for i in range(n)]


@pytest.mark.parametrize("coupling", ["exact", "linear"])
def test_every_command_is_inside_the_limits_and_on_the_coupling(coupling: str) -> None:
    """Inside by the robot-driver's margin too (``limit_inset_rad``), so it clamps none: the
    open hand, whose fingers want their lower limit, gets it plus the inset."""
    rng = np.random.default_rng(11)
    for side in SIDES:
        ch = channel(side, coupling=coupling)
        inset = ch.spec.filter.limit_inset_rad
        lo, hi = ch.retargeter.active_lower + inset, ch.retargeter.active_upper - inset
        assert inset == 0.01
        stamp, at_inset = 0, False
        for angles in scripted_sequence(120):
            stamp += 11_111_111
            noisy = keypoints(angles, side) + rng.normal(0, 0.01, (21, 3))  # noisy tracking
            out = ch.step_keypoints(noisy, stamp)
            assert out.q_active.shape == (6,) and out.q_full.shape == (10,)
            assert np.all(out.q_active >= lo) and np.all(out.q_active <= hi), (out.q_active, lo, hi)
            at_inset |= bool(np.any(out.q_active == lo))
            passive_ok(ch.retargeter, out.q_full, coupling)
            np.testing.assert_array_equal(out.q_full[[HAND_JOINT_NAMES.index(n) for n in HAND_ACTIVE_JOINT_NAMES]],
                                          out.q_active)
        assert at_inset


def tracked_pose(angles: np.ndarray, side: str, tracked: bool = True) -> HandPose:
    return HandPose(tracked=tracked, T_world_wrist=np.eye(4), T_avp_wrist=np.eye(4),
                    T_wrist_joints=joint_poses(angles, side))  # type: ignore[arg-type]


@pytest.mark.parametrize("side", SIDES)
def test_untracked_nan_and_garbage_input_hold_the_last_command(side: str) -> None:
    ch = channel(side)
    stamp = 0
    for _ in range(30):
        stamp += 11_111_111
        good = ch.step_pose(tracked_pose(fist(), side), stamp)
    assert not good.held
    kp = keypoints(open_hand(), side)
    nan = kp.copy()
    nan[8, 1] = np.nan
    far = kp.copy()
    far[12] = [0.0, 0.0, 3.0]
    cases = [("untracked", lambda: ch.step_pose(tracked_pose(open_hand(), side, tracked=False), stamp)),
             ("non_finite", lambda: ch.step_keypoints(nan, stamp)),
             ("non_finite", lambda: ch.step_keypoints(kp[:20], stamp)),
             ("out_of_range", lambda: ch.step_keypoints(far, stamp))]
    for reason, step in cases:
        out = step()
        assert out.held and out.reason == reason
        np.testing.assert_array_equal(out.q_active, good.q_active)
        np.testing.assert_array_equal(out.q_full, good.q_full)


def test_a_solver_failure_holds_the_last_good_command() -> None:
    ch = channel("right")
    good = ch.step_keypoints(keypoints(pinch(), "right"), 10_000_000)

    def broken(x0: np.ndarray) -> np.ndarray:
        raise RuntimeError("nlopt failure")

    ch.retargeter._opt.optimize = broken  # type: ignore[method-assign]
    out = ch.step_keypoints(keypoints(fist(), "right"), 20_000_000)
    assert out.held and out.reason == "solver_failure"
    np.testing.assert_array_equal(out.q_active, good.q_active)


def test_a_large_jump_becomes_a_ramp_at_the_speed_limit() -> None:
    ch = channel("right")
    spec = ch.spec
    stamp = 0
    for _ in range(40):
        stamp += 11_111_111
        opened = ch.step_keypoints(keypoints(open_hand(), "right"), stamp)
    previous = opened.q_active
    for k in range(60):  # the operator's hand teleports to a fist
        dt = 11_111_111 if k else 2_000_000_000  # and the first frame comes after a 2 s gap
        stamp += dt
        out = ch.step_keypoints(keypoints(fist(), "right"), stamp)
        max_step = spec.filter.max_speed_rad_s * min(dt * 1e-9, spec.filter.max_dt_s)
        assert np.max(np.abs(out.q_active - previous)) <= max_step + 1e-12
        previous = out.q_active
    assert out.q_active[0] > 1.3  # it got there


def test_low_pass_and_step_limit() -> None:
    lp = LowPass(0.5)
    assert lp(np.array([2.0])) == pytest.approx([2.0])  # the first sample initialises
    assert lp(np.array([0.0])) == pytest.approx([1.0])
    assert lp(np.array([0.0])) == pytest.approx([0.5])
    with pytest.raises(ValueError):
        LowPass(0.0)
    np.testing.assert_allclose(limit_step(np.zeros(2), np.array([1.0, -0.001]), 0.01, 2.0, 0.05), [0.02, -0.001])
    np.testing.assert_allclose(limit_step(np.zeros(1), np.array([1.0]), 5.0, 2.0, 0.05), [0.1])  # gap clamped
    np.testing.assert_allclose(limit_step(np.zeros(1), np.array([1.0]), -1.0, 2.0, 0.05), [0.0])


# ----------------------------------------------------------------------------- a new hand, no code
GRIPPER_URDF = """<?xml version="1.0"?>
<robot name="two_finger">
  <!-- fingers along +z from the palm, flexing towards +y (like the Ability hand); a: index side -->
  <link name="palm"/>
  <link name="a_prox"/><link name="a_dist"/><link name="b_prox"/><link name="b_dist"/>
  <link name="a_tip"/><link name="b_tip"/>
  <joint name="a_j1" type="revolute"><parent link="palm"/><child link="a_prox"/>
    <origin xyz="-0.02 0 0.05"/><axis xyz="-1 0 0"/><limit lower="-0.3" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="a_j2" type="revolute"><parent link="a_prox"/><child link="a_dist"/>
    <origin xyz="0 0 0.04"/><axis xyz="-1 0 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="a_tip_fixed" type="fixed"><parent link="a_dist"/><child link="a_tip"/><origin xyz="0 0 0.03"/></joint>
  <joint name="b_j1" type="revolute"><parent link="palm"/><child link="b_prox"/>
    <origin xyz="0.02 0 0.05"/><axis xyz="-1 0 0"/><limit lower="-0.3" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="b_j2" type="revolute"><parent link="b_prox"/><child link="b_dist"/>
    <origin xyz="0 0 0.04"/><axis xyz="-1 0 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="b_tip_fixed" type="fixed"><parent link="b_dist"/><child link="b_tip"/><origin xyz="0 0 0.03"/></joint>
</robot>
"""

GRIPPER_YAML = """
name: two_finger
side: right
model: {urdf: two_finger.urdf}
active_joints: [a_j1, a_j2, b_j1, b_j2]
full_joints: [a_j1, a_j2, b_j1, b_j2]
vectors:
  - {human_origin: 0, human_task: 8, robot_origin: palm, robot_task: a_tip}
  - {human_origin: 0, human_task: 20, robot_origin: palm, robot_task: b_tip}
  - {human_origin: 8, human_task: 20, robot_origin: a_tip, robot_task: b_tip, weight: 0.5}
scale: 0.6
R_robot_operator: [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
filter: {alpha: 1.0}
"""


def test_a_new_hand_without_loop_joints_needs_only_a_file(tmp_path: Path) -> None:
    (tmp_path / "two_finger.urdf").write_text(GRIPPER_URDF)
    (tmp_path / "two_finger.yaml").write_text(GRIPPER_YAML)
    spec, base = load_hand_spec(tmp_path / "two_finger.yaml")
    ch = HandChannel(spec, spec.model_urdf(base))
    r = ch.retargeter
    rng = np.random.default_rng(2)
    for _ in range(5):
        # distal joints bent (>= 0.5 rad): a straight two-link finger is singular, and near it the
        # last millimetre needs many frames
        q_true = rng.uniform([0.0, 0.5, 0.0, 0.5], [1.2, 1.4, 1.2, 1.4])
        target = r.robot_vectors(q_true)
        r.reset()
        for _ in range(5):
            sol = r.solve(target)
        assert np.linalg.norm(r.robot_vectors(sol.q_full) - target, axis=1).max() < 1e-3
    # and it takes human keypoints like any hand: closing the hand closes both fingers
    opened = [ch.step_keypoints(keypoints(open_hand(), "right"), 10**7 * k) for k in range(1, 30)][-1]
    closed = [ch.step_keypoints(keypoints(fist(), "right"), 10**9 + 10**7 * k) for k in range(1, 60)][-1]
    assert np.all(closed.q_active[[0, 2]] > opened.q_active[[0, 2]] + 0.3)


def test_the_solver_settings_are_used() -> None:
    spec, urdf = spec_and_urdf("right_ability.yaml")
    r = VectorRetargeter(spec, urdf, solver=SolverSpec(max_evaluations=2))
    sol = r.solve(r.target_vectors(keypoints(fist(), "right")))
    assert sol.evaluations <= 2
    with pytest.raises(ValueError, match="slsqp"):
        VectorRetargeter(spec, urdf, variant="constrained", solver=SolverSpec(algorithm="lbfgs"))


# ----------------------------------------------------------------------------- the benchmark
def test_the_benchmark_runs_and_reports_every_variant(capsys: pytest.CaptureFixture[str]) -> None:
    import importlib.util
    import json

    path = Path(__file__).parents[1] / "benchmarks" / "bench_hand_retarget.py"
    spec = importlib.util.spec_from_file_location("bench_hand_retarget", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert len(bench.scripted_operator("right", 600)) == 600
    assert bench.main(["--no-dex", "--no-solvers", "--no-pin", "--frames", "60", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["rows"]) == 6 and len(out["real_motion"]) == 6 and out["constraints_over_reduced_p50"] > 0
    for row in [*out["rows"].values(), *out["real_motion"].values()]:
        assert 0 < row["p50_ms"] <= row["p99_ms"] and 0 < row["error_mm"] < 50 and row["failures"] == 0
    assert bench.main(["--robots", "xarm7-ability", "--no-pin", "--frames", "60", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["side"], r["input"]) for r in rows] == [("left", "scripted"), ("left", "real"), ("right", "scripted"),
                                                       ("right", "real")]
    assert all(0 < r["error_mm"] < 30 and r["failures"] == 0 for r in rows)  # the left gets the mirrored motion


# ----------------------------------------------------------------------------- compiled objective
@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("coupling", ["exact", "linear"])
def test_the_compiled_objective_equals_the_python_one_value_and_gradient(side: str, coupling: str) -> None:
    """Everywhere in the box, passive joints clamped at their limits included (x near the edges)."""
    r = retargeter(side, coupling=coupling)
    assert r.compiled
    rng = np.random.default_rng(3)
    target = r.target_vectors(keypoints(fist(), side))
    for k in range(60):
        lo, hi = (r.x_lower - 0.02, r.x_lower + 0.05) if k % 3 == 0 else (r.x_lower, r.x_upper)
        x, x_prev = np.clip(rng.uniform(lo, hi), r.x_lower, r.x_upper), rng.uniform(r.x_lower, r.x_upper)
        noisy = target + rng.normal(0, 0.01, target.shape)
        v_c, g_c = r.objective(x, noisy, x_prev)
        v_p, g_p = r.python_objective(x, noisy, x_prev)
        assert v_c == pytest.approx(v_p, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(g_c, g_p, rtol=1e-10, atol=1e-13)


def test_a_urdf_hand_with_unaligned_axes_and_a_mimic_compiles_to_the_same_objective(tmp_path: Path) -> None:
    """The LEAP hand (axes 0 0 -1: Pinocchio's RevoluteUnaligned) with one of its joints made a mimic of
    another, from a robot file: the compiled objective equals the Python one, and a solve holds the
    mimic's law and the URDF's limits."""
    import yaml
    from robot_files import xarm7_leap

    from bunny.robots.robotfile import load_robot
    from bunny_services.hand_retarget.config import hand_spec_from_robot

    robot_file = xarm7_leap(tmp_path)
    urdf_path = Path(load_robot(robot_file).hands["right"].urdf_path or "")
    coupled = tmp_path / "leap_coupled.urdf"
    coupled.write_text(urdf_path.read_text().replace('<joint name="3" type="revolute">', '<joint name="3" '
                       'type="revolute"><mimic joint="2" multiplier="0.5" offset="0.1"/>'))
    data = yaml.safe_load(robot_file.read_text())
    right = data["hands"]["right"]
    right["urdf"], right["joints"] = str(coupled), [j for j in right["joints"] if j != "3"]  # "3" is not commanded
    robot_file.write_text(yaml.safe_dump(data))
    spec, urdf = hand_spec_from_robot(load_robot(robot_file), "right")
    assert "3" not in spec.active_joints and [p.joint for p in spec.passive_joints] == ["3"]
    r = VectorRetargeter(spec, urdf)
    assert r.compiled
    rng = np.random.default_rng(5)
    target = r.target_vectors(keypoints(fist(), "right"))
    for _ in range(30):
        x, x_prev = rng.uniform(r.x_lower, r.x_upper), rng.uniform(r.x_lower, r.x_upper)
        noisy = target + rng.normal(0, 0.01, target.shape)
        v_c, g_c = r.objective(x, noisy, x_prev)
        v_p, g_p = r.python_objective(x, noisy, x_prev)
        assert v_c == pytest.approx(v_p, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(g_c, g_p, rtol=1e-10, atol=1e-13)
    q_full = r.solve(target).q_full
    assert np.all(q_full >= r.full_lower) and np.all(q_full <= r.full_upper)
    q = dict(zip(spec.full_joints, q_full, strict=True))
    lo = dict(zip(spec.full_joints, r.full_lower, strict=True))
    hi = dict(zip(spec.full_joints, r.full_upper, strict=True))
    assert q["3"] == pytest.approx(float(np.clip(0.5 * q["2"] + 0.1, lo["3"], hi["3"])), abs=1e-9)


def test_compiled_and_python_solves_give_the_same_joints() -> None:
    spec, urdf = spec_and_urdf("right_ability.yaml")
    fast = VectorRetargeter(spec, urdf)
    slow = VectorRetargeter(spec, urdf, solver=SolverSpec(codegen=False))
    assert fast.compiled and not slow.compiled
    for pose in (open_hand(), fist(), pinch(), spread()):
        t = fast.target_vectors(keypoints(pose, "right"))
        a, b = fast.solve(t), slow.solve(t)
        assert a.success and b.success and a.evaluations == b.evaluations
        np.testing.assert_allclose(a.q_full, b.q_full, atol=1e-9)


def test_without_a_compiler_the_objective_runs_in_python(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import bunny.compiled as compiled_mod

    monkeypatch.setattr(compiled_mod, "compiler", lambda: None)
    spec, urdf = spec_and_urdf("right_ability.yaml")
    r = VectorRetargeter(spec, urdf, solver=SolverSpec(cache_dir=str(tmp_path)))
    assert not r.compiled and not list(tmp_path.iterdir())
    assert r.solve(r.target_vectors(keypoints(fist(), "right"))).success


# ----------------------------------------------------------------------------- real human motion
REAL_MOTION = Path(__file__).parents[1] / "benchmarks" / "data" / "human_hand_right_dev.npy"


def test_real_human_motion_is_retargeted_within_bounds_limits_and_coupling() -> None:
    """300 frames of a real right hand (MediaPipe, benchmarks/data): motion no script produced,
    ~3 Vision Pro frames apart. Every solve succeeds, every output is inside its limits with its
    PIPs on the four-bar, and the fingertip vectors stay close (today 17.8 mm mean)."""
    keypoints_mano = np.load(REAL_MOTION)
    assert keypoints_mano.shape == (300, 21, 3)
    r = retargeter("right")
    errors_m = []
    for kp in keypoints_mano:
        t = r.target_vectors(kp)
        sol = r.solve(t)
        assert sol.success, sol.status
        passive_ok(r, sol.q_full, "exact")
        errors_m.append(np.linalg.norm(r.robot_vectors(sol.q_full) - t, axis=1).mean())
    assert np.mean(errors_m) < 0.020 and np.max(errors_m) < 0.045
