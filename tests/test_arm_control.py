"""arm-control logic: kinematics, objective, solvers, safety filter, init modes, clutch, filtering."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from bunny.robots import ARM_JOINT_NAMES, BIMANUAL_BASE_POS_M, load_pinocchio
from bunny_services.arm_control.config import ArmControlConfig, Teleop
from bunny_services.arm_control.controller import (
    HANDS_NEAR_SLACK_M,
    ArmController,
    arm_models,
    get_solver,
    hand_spheres,
    rotation_angle,
)
from bunny_services.arm_control.kinematics import ArmKinematics, load_arm_model
from bunny_services.arm_control.teleop import Event, EventKind, TeleopMapper, WristFilter, yaw_frame

DT = 1 / 90


def fast_config(**over: object) -> ArmControlConfig:
    """The default objective with the SX (not compiled) Gauss-Newton solver: builds in ~0.1 s."""
    data: dict = {"solver": {"codegen": False}}
    data.update(over)
    return ArmControlConfig.model_validate(data)


@pytest.fixture(scope="module")
def arms() -> dict[str, ArmController]:
    cfg = fast_config()
    return {s: ArmController(s, cfg) for s in ("left", "right")}


def rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


Q_HOME = np.array([0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0])  # ee in front of the base, above the table


# ----------------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("side", ["left", "right"])
def test_symbolic_kinematics_match_pinocchio_to_1e9(side: str) -> None:
    model = load_pinocchio("arm_hand", side)
    data = model.createData()
    kin = ArmKinematics(load_arm_model(side))
    fid = model.getFrameId("base")
    idx = [model.joints[model.getJointId(n)].idx_q for n in ARM_JOINT_NAMES]
    rng = np.random.default_rng(1)
    for _ in range(20):
        q_arm = rng.uniform(-2.0, 2.0, 7)
        q = pin.neutral(model)
        q[idx] = q_arm
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        J_pin = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        T = kin.T_world_ee(q_arm)
        p_pin = data.oMf[fid].translation + np.asarray(BIMANUAL_BASE_POS_M[side])
        assert np.abs(T[:3, 3] - p_pin).max() < 1e-9
        R_hand = data.oMf[fid].rotation
        assert np.abs(T[:3, :3] - R_hand @ kin.model.T_j7_ee[:3, :3]).max() < 1e-9
        assert np.abs(kin.jac(q_arm) - J_pin[:, [model.joints[model.getJointId(n)].idx_v
                                                 for n in ARM_JOINT_NAMES]]).max() < 1e-9


def test_sphere_centres_match_pinocchio_link_frames() -> None:
    model = load_pinocchio("arm_hand", "left")
    data = model.createData()
    kin = arm_models("left").fine
    q_arm = np.array([0.3, -0.4, 0.2, 1.1, -0.5, 0.9, 0.4])
    q = pin.neutral(model)
    q[[model.joints[model.getJointId(n)].idx_q for n in ARM_JOINT_NAMES]] = q_arm
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    C = kin.centers_world(q_arm)
    base = np.asarray(BIMANUAL_BASE_POS_M["left"])
    for s, c in zip(kin.model.spheres, C, strict=True):
        M = data.oMf[model.getFrameId(s.link)]
        if s.link.startswith("link"):
            T_j = data.oMi[model.getJointId(ARM_JOINT_NAMES[s.joint - 1])] if s.joint else pin.SE3.Identity()
            expect = T_j.rotation @ s.center_m + T_j.translation + base
            assert np.abs(c - expect).max() < 1e-9
        else:  # fingers at the open pose (q = 0 for the hand): their own link frame agrees
            assert np.linalg.norm(c - (M.translation + base)) < 0.2


def test_ee_frame_axes_are_the_operator_wrist_axes() -> None:
    """x out of the palm (= hand base +y), z towards the fingers (= hand base +z)."""
    R = load_arm_model("right").T_j7_ee[:3, :3]
    assert np.allclose(R[:, 0], [0, 1, 0]) and np.allclose(R[:, 2], [0, 0, 1])
    assert np.isclose(np.linalg.det(R), 1.0)


# ----------------------------------------------------------------------------- config
def test_paper_forms_need_ipopt() -> None:
    with pytest.raises(ValueError, match="ipopt"):
        ArmControlConfig.model_validate({"terms": {"collision_form": "paper"}})
    ArmControlConfig.model_validate({"terms": {"collision_form": "paper"}, "solver": {"kind": "ipopt"}})


# ----------------------------------------------------------------------------- tracking
def _run_both(arms: dict[str, ArmController], targets: dict[str, list[np.ndarray]], q0: dict[str, np.ndarray],
              *, check: bool = True) -> dict[str, list]:
    """Run both arms tick by tick (left sees right's last command, right sees left's new one)."""
    q = {s: q0[s].copy() for s in arms}
    log: dict[str, list] = {s: [] for s in arms}
    n = len(next(iter(targets.values())))
    for k in range(n):
        for s, other in (("left", "right"), ("right", "left")):
            ctl = arms[s]
            st = ctl.step(q[s], targets[s][k], dt_s=DT, q_other=q[other])
            if check:
                assert_safe(ctl, q[s], st.q_rad, q[other])
            q[s] = st.q_rad
            log[s].append(st)
    return log


def assert_safe(ctl: ArmController, q_prev: np.ndarray, q: np.ndarray, q_other: np.ndarray) -> None:
    s = ctl.config.safety
    assert np.all(np.isfinite(q))
    assert np.all(q >= ctl.models.fine.model.q_min_rad) and np.all(q <= ctl.models.fine.model.q_max_rad)
    # (inside the robot-driver's v_max by the planning share: commands arrive with jitter)
    assert np.all(np.abs(q - q_prev) <= s.plan_speed_fraction * ctl.v_max * DT + 1e-12)
    other_fine, _ = ctl.other_spheres(q_other)
    c, _ = ctl.checks(q, other_fine)
    assert c.self_m >= s.margin_m, c
    assert c.other_m >= s.margin_m, c
    assert c.hand_m >= s.hand_margin_m, c
    assert c.env_m >= s.env_margin_m, c
    if ctl.config.terms.singularity:
        assert c.sigma_min >= s.sigma_floor, c


def test_tracks_a_smooth_reachable_bimanual_trajectory_within_5mm_and_2deg(arms) -> None:  # type: ignore[no-untyped-def]
    q0 = {s: Q_HOME for s in arms}
    T0 = {s: arms[s].models.fine.T_world_ee(Q_HOME) for s in arms}
    n = 240
    targets: dict[str, list[np.ndarray]] = {s: [] for s in arms}
    for k in range(n):
        t = k * DT
        for s, sign in (("left", 1), ("right", -1)):
            T = T0[s].copy()
            T[:3, 3] += [0.08 * np.sin(0.8 * t), sign * 0.05 * (1 - np.cos(0.8 * t)), 0.05 * np.sin(0.6 * t)]
            T[:3, :3] = rot("z", 0.3 * np.sin(0.5 * t)) @ rot("x", 0.2 * np.sin(0.7 * t)) @ T[:3, :3]
            targets[s].append(T)
    log = _run_both(arms, targets, q0)
    for s in arms:
        pos = np.array([st.pos_err_m for st in log[s]])
        ang = np.array([st.rot_err_rad for st in log[s]])
        assert pos.max() <= 0.005, (s, pos.max())
        assert np.degrees(ang.max()) <= 2.0, (s, np.degrees(ang.max()))


# ----------------------------------------------------------------------------- adversarial safety
def _scenario_targets(arms: dict[str, ArmController], name: str, n: int) -> dict[str, list[np.ndarray]]:
    T0 = {s: arms[s].models.fine.T_world_ee(Q_HOME) for s in arms}
    out: dict[str, list[np.ndarray]] = {s: [] for s in arms}
    rng = np.random.default_rng(3)
    for k in range(n):
        for s in arms:
            T = T0[s].copy()
            if name == "through_each_other":  # each wrist to the other arm's side
                T[1, 3] = -T0[s][1, 3] * min(1.0, k / 60)
                T[0, 3] = 0.45
            elif name == "into_the_table":
                T[0, 3], T[2, 3] = 0.55, 0.25 - 0.5 * min(1.0, k / 80)
            elif name == "straight_elbow":  # straight out at shoulder height
                T[:3, 3] = [1.2, BIMANUAL_BASE_POS_M[s][1], 0.27]
                T[:3, :3] = rot("y", np.pi / 2) @ rot("z", np.pi / 2)
            elif name == "out_of_reach":
                T[:3, 3] = [0.2, 3.0 * np.sign(BIMANUAL_BASE_POS_M[s][1]), 2.0]
            elif name == "teleports":
                T[:3, 3] = rng.uniform([-0.5, -1.0, -0.5], [1.2, 1.0, 1.2])
                T[:3, :3] = rot("z", rng.uniform(-3, 3)) @ rot("y", rng.uniform(-3, 3))
            elif name == "nan":
                if k % 3 == 0:
                    T[0, 3] = np.nan
                else:
                    T[:3, 3] += rng.normal(0, 0.3, 3)
            out[s].append(T)
    return out


SCENARIOS = ["through_each_other", "into_the_table", "straight_elbow", "out_of_reach", "teleports", "nan"]


@pytest.fixture(scope="module")
def adversarial_logs(arms) -> dict[str, tuple[dict, list]]:  # type: ignore[no-untyped-def]
    out = {}
    for name in SCENARIOS:
        n = 240 if name == "straight_elbow" else 100  # the elbow needs ~2 s to unfold
        targets = _scenario_targets(arms, name, n)
        q = {s: Q_HOME.copy() for s in arms}
        log = _run_both(arms, targets, q)  # asserts every tick (limits, |Δq|, distances, σ_min)
        out[name] = (log, [(log["left"][k].q_rad, log["right"][k].q_rad) for k in range(n)])
    return out


@pytest.mark.parametrize("name", SCENARIOS)
def test_adversarial_targets_never_leave_the_safe_set(adversarial_logs, name: str) -> None:  # type: ignore[no-untyped-def]
    log, _ = adversarial_logs[name]
    # _run_both asserted every tick; also check the arms were actually pushed (not trivially held)
    moved = max(np.abs(log[s][-1].q_rad - Q_HOME).max() for s in log)
    assert moved > 0.05 or name == "nan"


def test_mujoco_finds_no_arm_arm_or_arm_table_contact_for_the_commands(adversarial_logs) -> None:  # type: ignore[no-untyped-def]
    """MuJoCo's own geoms (capsules, boxes) at every commanded configuration: no contact with the
    table/pedestal (MuJoCo contacts) and a positive distance between the two arms' geoms
    (``mj_geomDistance``: robot geoms do not collide with each other in the scene)."""
    mujoco = pytest.importorskip("mujoco")
    from bunny.robots import load_mujoco

    m = load_mujoco("bimanual")
    d = mujoco.MjData(m)
    adr = {s: [m.joint(f"{s}_{n}").qposadr[0] for n in ARM_JOINT_NAMES] for s in ("left", "right")}
    body_side = {}
    for g in range(m.ngeom):
        name = m.body(m.geom_bodyid[g]).name
        body_side[g] = "left" if name.startswith("left_") else "right" if name.startswith("right_") else None
    arm_geoms = {s: [g for g in range(m.ngeom) if body_side[g] == s and m.geom_contype[g]] for s in ("left", "right")}
    world = {m.geom("table").id, m.geom("pedestal").id}
    base_links = {"left_link_base", "right_link_base"}  # stand on the pedestal by design
    checked = 0
    for name, (_, qs) in adversarial_logs.items():
        for ql, qr in qs[::5]:
            d.qpos[:] = 0
            d.qpos[adr["left"]], d.qpos[adr["right"]] = ql, qr
            mujoco.mj_forward(m, d)
            for c in d.contact[: d.ncon]:
                pair = {c.geom1, c.geom2}
                if pair & world:
                    other = (pair - world).pop() if len(pair - world) == 1 else None
                    if other is not None and m.body(m.geom_bodyid[other]).name not in base_links:
                        assert c.dist >= 0, (name, m.body(m.geom_bodyid[other]).name)
            for gl in arm_geoms["left"]:
                for gr in arm_geoms["right"]:
                    dist = mujoco.mj_geomDistance(m, d, gl, gr, 0.05, None)
                    assert dist > 0, (name, m.body(m.geom_bodyid[gl]).name, m.body(m.geom_bodyid[gr]).name)
            checked += 1
    assert checked > 100


def test_singularity_term_keeps_sigma_min_above_its_floor_at_a_straight_arm(adversarial_logs, arms) -> None:  # type: ignore[no-untyped-def]
    log, _ = adversarial_logs["straight_elbow"]
    sig = np.array([st.checks.sigma_min for st in log["left"]])
    assert sig.min() >= arms["left"].config.safety.sigma_floor
    assert any(st.sin_active for st in log["left"])  # the term did engage


def test_without_the_singularity_term_the_same_target_goes_more_singular(arms) -> None:  # type: ignore[no-untyped-def]
    cfg = fast_config(terms={"singularity": False})
    ctl = ArmController("left", cfg)
    targets = _scenario_targets(arms, "straight_elbow", 240)["left"]
    q_on, q_off = Q_HOME.copy(), Q_HOME.copy()
    for T in targets:
        q_on = arms["left"].step(q_on, T, dt_s=DT).q_rad
        q_off = ctl.step(q_off, T, dt_s=DT).q_rad
    s_on = ctl.checks(q_on, None)[0].sigma_min
    s_off = ctl.checks(q_off, None)[0].sigma_min
    assert s_on > s_off


def test_nan_target_holds(arms) -> None:  # type: ignore[no-untyped-def]
    T = np.full((4, 4), np.nan)
    st = arms["left"].step(Q_HOME, T, dt_s=DT)
    assert np.array_equal(st.q_rad, Q_HOME) and st.solve is None


def test_startup_phase_moves_at_reduced_speed(arms) -> None:  # type: ignore[no-untyped-def]
    T = arms["left"].models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.15, 0.0, 0.1]
    slow = arms["left"].step(Q_HOME, T, dt_s=DT, startup=True).q_rad
    fast = arms["left"].step(Q_HOME, T, dt_s=DT, startup=False).q_rad
    sf = arms["left"].config.safety
    v = sf.plan_speed_fraction * arms["left"].v_max
    assert np.all(np.abs(slow - Q_HOME) <= v * DT / 3 + 1e-12)
    assert np.abs(fast - Q_HOME).max() > np.abs(slow - Q_HOME).max() * 1.5


def test_ipopt_with_the_papers_forms_also_tracks() -> None:
    cfg = ArmControlConfig.model_validate({"solver": {"kind": "ipopt"},
                                           "terms": {"ik_form": "paper", "collision_form": "paper"}})
    ctl = ArmController("right", cfg)
    T = ctl.models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.03, 0.02, -0.02]
    q = Q_HOME.copy()
    for _ in range(40):
        q = ctl.step(q, T, dt_s=DT).q_rad
    assert np.linalg.norm(ctl.models.fine.T_world_ee(q)[:3, 3] - T[:3, 3]) < 0.005


def _built_name(build_args: tuple) -> str:  # type: ignore[type-arg]
    """What a ``solver._build`` call built: a CasADi function's name, or our C file's (its folder)."""
    fn, folder = build_args[0], build_args[1]
    return fn.name() if fn is not None else folder.name.split("-")[0]


def test_compiled_solver_is_cached_and_agrees_with_the_symbolic_one(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import bunny.compiled as compiled_mod

    builds = []
    real_build = compiled_mod._build
    monkeypatch.setattr(compiled_mod, "_build", lambda *a: (builds.append(a), real_build(*a)))
    over = {"terms": {"collision": False, "environment": False, "singularity": False}}
    fast = ArmController("left", fast_config(**over))
    cfg = ArmControlConfig.model_validate({**over, "solver": {"codegen": True, "background_build": False,
                                                              "cache_dir": str(tmp_path)}})
    compiled = ArmController("left", cfg)
    from bunny_services.arm_control import controller as ctl_mod
    ctl_mod._SOLVERS.clear()  # a new process would look up the disk cache again: no rebuild
    ctl_mod.get_measure.cache_clear()
    ArmController("left", cfg)
    built = sorted(_built_name(b) for b in builds)  # the solver, both arms' safety-filter kinematics, the distances
    assert built == ["arm_gn", "distances", "geometry_left", "geometry_right"]
    assert len(list(tmp_path.glob("*/solver-*.so"))) == 4
    T = fast.models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.05, -0.03, 0.02]
    a, b = fast.step(Q_HOME, T, dt_s=DT).q_rad, compiled.step(Q_HOME, T, dt_s=DT).q_rad
    assert np.abs(a - b).max() < 1e-6


def test_ipopt_with_compiled_callbacks_is_built_once_and_agrees_with_uncompiled_ipopt(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import bunny.compiled as compiled_mod
    from bunny_services.arm_control import controller as ctl_mod

    monkeypatch.setattr(ctl_mod, "_SOLVERS", {})  # fresh solvers: no warm-start state from other tests
    builds = []
    real_build = compiled_mod._build
    monkeypatch.setattr(compiled_mod, "_build", lambda *a: (builds.append(a), real_build(*a)))
    over = {"terms": {"collision": False, "environment": False, "singularity": True}}  # small: ~1 s of gcc
    plain = ArmController("left",
                          ArmControlConfig.model_validate({**over, "solver": {"kind": "ipopt", "codegen": False}}))
    cfg = ArmControlConfig.model_validate({**over, "solver": {"kind": "ipopt", "codegen": True,
                                                               "background_build": False, "cache_dir": str(tmp_path)}})
    compiled = ArmController("left", cfg)
    assert compiled.solver.compiled and not plain.solver.compiled
    ctl_mod._SOLVERS.clear()  # a new process looks the library up on disk: no rebuild
    again = ArmController("left", cfg)
    assert again.solver.compiled and again.solver is not compiled.solver
    assert sorted(_built_name(b) for b in builds) == ["arm_ipopt", "distances", "geometry_left", "geometry_right"]
    assert len(list(tmp_path.glob("*/solver-*.so"))) == 4
    T0 = plain.models.fine.T_world_ee(Q_HOME)
    q_a, q_b = Q_HOME.copy(), Q_HOME.copy()
    for dp in ([0.05, -0.03, 0.02], [0.0, 0.04, -0.03], [-0.04, 0.0, 0.05], [0.02, 0.02, 0.02]):
        T = T0.copy()
        T[:3, 3] += dp
        for _ in range(5):  # the same sequence for both: the same warm starts
            a, b = plain.step(q_a, T, dt_s=DT), compiled.step(q_b, T, dt_s=DT)
            assert a.solve is not None and b.solve is not None
            assert b.solve.iterations == a.solve.iterations > 0
            assert np.abs(a.q_rad - b.q_rad).max() < 1e-8
            q_a, q_b = a.q_rad, b.q_rad
    for _ in range(30):  # v_max·dt limits a tick's step: a few more ticks to reach the last target
        q_b = compiled.step(q_b, T, dt_s=DT).q_rad
    assert np.linalg.norm(plain.models.fine.T_world_ee(q_b)[:3, 3] - T[:3, 3]) < 1e-3  # it tracks


def test_a_solver_missing_from_the_cache_runs_uncompiled_until_its_background_build_swaps_it_in(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bunny_services.arm_control import controller as ctl_mod

    over = {"terms": {"collision": False, "environment": False, "singularity": True}}  # small: seconds of gcc
    cfg = ArmControlConfig.model_validate({**over, "solver": {"codegen": True, "cache_dir": str(tmp_path)}})
    ctl_mod._SOLVERS.clear()
    ctl = ArmController("left", cfg)
    assert not ctl.solver.compiled and ctl.solver.builder is not None  # started at once, uncompiled
    T = ctl.models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.002, 0.0, 0.0]
    before = ctl.step(Q_HOME, T, dt_s=DT)  # it serves while the build runs
    ctl.solver.builder.join(300)
    assert ctl.solver.compiled and list(tmp_path.glob("*/solver-*.so"))
    after = ctl.step(Q_HOME, T, dt_s=DT)
    assert np.abs(before.q_rad - after.q_rad).max() < 1e-6
    ctl_mod._SOLVERS.clear()
    again = ArmController("left", cfg)  # the next start finds it in the cache: compiled at once
    assert again.solver.compiled and again.solver.builder is None
    ctl_mod._SOLVERS.clear()


def test_a_background_build_named_to_wait_starts_when_the_first_is_done(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The hand-to-hand solver is built after the arm's main one, not beside it on the same cores."""
    import time

    from bunny_services.arm_control import controller as ctl_mod
    from bunny_services.arm_control import solver as solver_mod

    spans: list[tuple[str, float, float]] = []
    real = solver_mod.compile_cached

    def timed(fn, key, cache, source):  # type: ignore[no-untyped-def]
        t0 = time.monotonic()
        try:
            return real(fn, key, cache, source)
        finally:
            spans.append((key, t0, time.monotonic()))

    monkeypatch.setattr(solver_mod, "compile_cached", timed)
    cfg = ArmControlConfig.model_validate({"terms": {"collision": False, "environment": False},
                                           "solver": {"codegen": True, "cache_dir": str(tmp_path)}})
    ctl_mod._SOLVERS.clear()
    first, _ = get_solver("left", cfg.terms, cfg.solver)
    second, _ = get_solver("left", cfg.terms.model_copy(update={"singularity": False}), cfg.solver,
                           build_after=first.builder)
    assert first.builder is not None and second.builder is not None
    second.builder.join(300)
    assert first.compiled and second.compiled
    (_, _, first_done), (_, second_started, _) = sorted(spans, key=lambda s: s[1])
    assert second_started >= first_done
    ctl_mod._SOLVERS.clear()


def test_builds_in_threads_never_change_the_working_directory(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """It is the whole process's: background builds run next to the service's threads."""
    import threading

    import casadi as ca

    from bunny.compiled import compile_cached

    x = ca.SX.sym("x", 40)
    funcs = [ca.Function(f"f{i}", [x], [ca.densify(ca.sin(x) * (i + 1))]) for i in range(4)]
    cwd, seen = os.getcwd(), set()
    threads = [threading.Thread(target=compile_cached, args=(f, f"k{i}", tmp_path)) for i, f in enumerate(funcs)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        seen.add(os.getcwd())
    assert seen <= {cwd} and len(list(tmp_path.glob("k*/solver-*.so"))) == 4
    assert not (Path(cwd) / "solver.c").exists()


def test_a_build_dies_with_the_process_that_started_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Killed mid-compile (kill -9: no handler runs), its compiler is gone within a second: a
    benchmark never times rows against a build still running, and nothing half-built lands."""
    import subprocess
    import sys
    import time

    import casadi as ca
    import psutil

    from bunny.compiled import compile_cached, library_path

    code = ("import casadi as ca, sys, pathlib\n"
            "from bunny.compiled import compile_cached\n"
            "x = ca.SX.sym('x', 60)\n"
            "y = ca.vertcat(*[ca.sin(x[i]) * ca.cos(x[(i * 7) % 60]) for i in range(60)])\n"
            "f = ca.Function('f', [x], [ca.densify(ca.jacobian(ca.jacobian(ca.sumsqr(y), x), x))])\n"
            "compile_cached(f, 'k', pathlib.Path(sys.argv[1]))\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)])
    deadline = time.monotonic() + 60
    while not (shells := psutil.Process(proc.pid).children()):  # the compiler's shell has started
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.01)
    session = shells[0].pid  # the build runs in a session of its own: the shell, gcc, cc1, as
    time.sleep(0.3)  # gcc under way
    proc.kill()
    proc.wait()
    killed = time.monotonic()

    def build_processes() -> list[str]:
        out = []
        for p in psutil.process_iter(["name", "status"]):
            try:
                # A zombie has stopped; it waits only for a reaper (in a container, PID 1 may never reap).
                if os.getsid(p.pid) == session and p.info["status"] != psutil.STATUS_ZOMBIE:
                    out.append(p.info["name"])
            except (ProcessLookupError, PermissionError):
                pass
        return out

    while left := build_processes():
        assert time.monotonic() - killed < 2.0, f"still running after its process died: {left}"
        time.sleep(0.05)
    assert not library_path(tmp_path, "k").exists()
    x = ca.SX.sym("x", 2)  # the lock is free: the next build goes through
    assert compile_cached(ca.Function("g", [x], [2 * x]), "k2", tmp_path) is not None


def test_without_a_compiler_ipopt_runs_uncompiled(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import bunny.compiled as compiled_mod
    import bunny_services.arm_control.solver as solver_mod
    from bunny_services.arm_control import controller as ctl_mod

    monkeypatch.setattr(ctl_mod, "_SOLVERS", {})
    monkeypatch.setattr(solver_mod, "compiler", lambda: None)
    monkeypatch.setattr(compiled_mod, "compiler", lambda: None)
    over = {"terms": {"collision": False, "environment": False, "singularity": False},
            "weights": {"smooth_per_rad2": 0.0}}  # (the optimum is then the target itself)
    ctl = ArmController("left", ArmControlConfig.model_validate(
        {**over, "solver": {"kind": "ipopt", "codegen": True, "cache_dir": str(tmp_path)}}))
    assert not ctl.solver.compiled and not list(tmp_path.iterdir())
    T = ctl.models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.002, 0.0, 0.0]  # within one tick's v_max·dt
    st = ctl.step(Q_HOME, T, dt_s=DT)
    assert st.solve is not None and st.solve.success and st.pos_err_m < 1e-4


def test_the_dls_baseline_steps_towards_the_target_within_its_bounds_and_measures_its_checks() -> None:
    ctl = ArmController("left", ArmControlConfig.model_validate({"solver": {"kind": "dls", "codegen": False}}))
    T = ctl.models.fine.T_world_ee(Q_HOME)
    T[:3, 3] += [0.03, -0.02, 0.02]
    q, errors = Q_HOME.copy(), []
    for _ in range(40):
        lo, hi = ctl.bounds(q, DT, False)
        st = ctl.step(q, T, dt_s=DT)
        assert np.all(st.q_rad >= lo - 1e-12) and np.all(st.q_rad <= hi + 1e-12)
        assert st.pos_err_m == pytest.approx(np.linalg.norm(ctl.models.fine.T_world_ee(st.q_rad)[:3, 3] - T[:3, 3]))
        assert st.checks == ctl.checks(st.q_rad, None)[0]
        q = st.q_rad
        errors.append(st.pos_err_m)
    assert errors[-1] < 1e-3 < errors[0]


@pytest.mark.parametrize("codegen", [True, False])
def test_the_safety_filters_measurements_equal_the_plain_numpy_reference(codegen: bool, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bunny_services.arm_control.checks import Measure, reference_measure
    from bunny_services.arm_control.kinematics import sample_configurations

    models, other = arm_models("left"), arm_models("right")
    measure = Measure.build(models, codegen=codegen, cache_dir=tmp_path)
    other_measure = Measure.build(other, codegen=codegen, cache_dir=tmp_path)
    assert measure.compiled == codegen
    Q = sample_configurations(models.fine.model, 150, seed=11)
    Q_other = sample_configurations(other.fine.model, 150, seed=12)
    actives = []
    for q, q_other in zip(Q, Q_other, strict=True):
        fine, coarse = other_measure.spheres(q_other)
        assert np.abs(fine - np.c_[other.fine.centers_world(q_other), other.fine.radii_m]).max() < 1e-12
        assert np.abs(coarse - np.c_[other.coarse.centers_world(q_other), other.coarse.radii_m]).max() < 1e-12
        for o in (fine, None):
            got, want = measure(q, o, 0.06, 0.015), reference_measure(models, q, o, 0.06, 0.015)
            for a, b in ((got.self_m, want.self_m), (got.other_m, want.other_m), (got.env_m, want.env_m),
                         (got.hand_m, want.hand_m)):
                assert a == b or abs(a - b) < 1e-9
            assert got.active == want.active
            assert np.abs(got.J - want.J).max() < 1e-12 and np.abs(got.T_world_ee - want.T_world_ee).max() < 1e-12
            assert np.abs(got.fine_world - want.fine_world).max() < 1e-12
            assert np.abs(got.coarse_world - want.coarse_world).max() < 1e-12
            J, T = measure.ee(q)
            assert np.abs(J - want.J).max() < 1e-12 and np.abs(T - want.T_world_ee).max() < 1e-12
            actives.append(want.active)
    assert min(actives) < max(actives)  # the samples include configurations near contact and far from it


@pytest.mark.parametrize("codegen", [True, False])
def test_a_non_finite_sphere_measures_nan_and_a_nan_measurement_never_passes_the_filter(
        codegen: bool, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bunny_services.arm_control.checks import Measure
    from bunny_services.arm_control.controller import Checks

    measure = Measure.build(arm_models("left"), codegen=codegen, cache_dir=tmp_path)
    other, _ = Measure.build(arm_models("right"), codegen=codegen, cache_dir=tmp_path).spheres(Q_HOME)
    other[3, 0] = np.nan
    m = measure(Q_HOME, other, 0.06, 0.015)
    assert np.isnan(m.other_m)  # never "far from the other arm"
    if codegen:  # the C code trusts the shapes: a wrong one is refused before the call
        with pytest.raises(ValueError, match="other arm"):
            measure(Q_HOME, other[:10], 0.06, 0.015)
    ctl = ArmController("left", fast_config())
    ok = Checks(0.1, 0.1, 0.1, 0.1, 0.1)
    for i in range(5):  # any one NaN distance (or sigma) is refused
        values = [0.1] * 5
        values[i] = float("nan")
        assert not ctl._acceptable(Checks(*values), ok)
    assert ctl._acceptable(ok, ok)


def test_a_distances_library_that_does_not_build_leaves_the_measurements_to_numpy(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from bunny.compiled import BuildError
    from bunny_services.arm_control import checks

    def broken(*_: object) -> None:
        raise BuildError("gcc failed on distances.c")

    monkeypatch.setattr(checks, "compile_c_file", broken)
    models = arm_models("left")
    measure = checks.Measure.build(models, codegen=True, cache_dir=tmp_path)
    assert measure.compiled and measure._kernel is None  # the kinematics compiled, the distances in numpy
    m, want = measure(Q_HOME, None, 0.06, 0.015), checks.reference_measure(models, Q_HOME, None, 0.06, 0.015)
    assert abs(m.self_m - want.self_m) < 1e-9 and m.active == want.active


# The handover's moment (from a recorded trial): the right hand holds the toy over the middle, the
# left comes from below, palm up, fingers pointing right.
Q_HANDOVER = {"left": np.array([-0.4116, 0.6971, -0.0347, 1.275, -1.8831, 1.2057, 1.0452]),
              "right": np.array([0.7296, 0.3368, 0.0603, 1.2064, 4.1232, 1.0058, -0.6985])}


def _left_hand_rises(arms: dict[str, ArmController], lift_m: tuple[float, float, float],
                     n: int = 300) -> dict[str, list]:
    T0 = {s: arms[s].models.fine.T_world_ee(Q_HANDOVER[s]) for s in arms}
    goal = T0["left"][:3, 3] + np.asarray(lift_m)
    targets: dict[str, list[np.ndarray]] = {"right": [T0["right"]] * n, "left": []}
    for k in range(n):
        T = T0["left"].copy()
        T[:3, 3] += min(1.0, k / 80) * (goal - T0["left"][:3, 3])
        targets["left"].append(T)
    return _run_both(arms, targets, {s: Q_HANDOVER[s].copy() for s in arms})  # asserts every tick


def test_the_two_hands_come_within_centimetres_to_pass_an_object(arms) -> None:  # type: ignore[no-untyped-def]
    """Their coarse spheres would hold them ~12 cm apart: hand to hand is left to the filter."""
    log = _left_hand_rises(arms, (0.0, -0.05, 0.10))
    assert log["left"][0].checks.hand_m > 0.10
    assert log["left"][-1].checks.hand_m < 0.025 and log["left"][-1].pos_err_m < 0.01


def test_the_hands_stop_just_outside_their_margin(arms) -> None:  # type: ignore[no-untyped-def]
    log = _left_hand_rises(arms, (0.0, -0.10, 0.15))  # into the right hand
    s = arms["left"].config.safety
    hand_m = [st.checks.hand_m for st in log["left"]]
    assert min(hand_m) >= s.hand_margin_m  # the filter's floor, every tick (and _run_both's checks)
    assert hand_m[-1] < s.hand_margin_m + s.hands_activation_m + 0.002  # the solver's hinge
    assert log["left"][-1].pos_err_m > 0.03  # held short of the target
    assert log["right"][-1].pos_err_m < 0.02  # the other hand kept (about) its place
    # each step shortened there says which check refused the whole of it (counted so by the service)
    refused = {st.refused_by for st in log["left"] if st.backoff < 1.0}
    assert refused <= {"hand"}, refused
    assert all(st.refused_by is None for st in log["left"] if st.backoff == 1.0)


def test_beside_the_other_arm_the_caps_stay_coupled(arms) -> None:  # type: ignore[no-untyped-def]
    """Capped apart (the default), the travel does not wait for a wide turn in free space. Within
    the solver's hinge against the other arm they stay coupled: apart, the hand stalled 0.7 mm
    further from its target beside the other hand, and uncapped there it pushed that hand away."""
    left, coupled = arms["left"], ArmController("left", fast_config(solver={"codegen": False, "goal_coupled": True}))
    assert not left.config.solver.goal_coupled
    log = _left_hand_rises(arms, (0.0, -0.05, 0.10))
    q, q_right = log["left"][-1].q_rad, log["right"][-1].q_rad
    T = left.models.fine.T_world_ee(q)
    T[:3, 3] += [0.0, 0.0, 0.03]
    T[:3, :3] = T[:3, :3] @ rot("x", 1.2)  # a wide turn: its cap is the smaller fraction
    assert left.checks(q, left.other_spheres(q_right)[0])[1] == 0  # no fine pair near: the goal is capped
    assert np.array_equal(left.step(q, T, dt_s=DT, q_other=q_right).q_rad,
                          coupled.step(q, T, dt_s=DT, q_other=q_right).q_rad)
    assert not np.allclose(left.step(q, T, dt_s=DT).q_rad, coupled.step(q, T, dt_s=DT).q_rad)  # alone: apart


def test_a_joint_target_towards_the_other_hand_is_stopped_and_the_check_named(arms) -> None:  # type: ignore[no-untyped-def]
    """A policy's joint targets pass the same filter as a solved step, and say which check refused
    (here the arm's own spheres, which the straight way in joint space brings together first)."""
    left, q_right = arms["left"], Q_HANDOVER["right"]
    fk = left.models.fine.T_world_ee
    q = Q_HANDOVER["left"].copy()
    into = fk(q_right)[:3, 3] - fk(q)[:3, 3]  # straight at the right hand
    J = np.stack([(fk(q + 1e-6 * e)[:3, 3] - fk(q)[:3, 3]) / 1e-6 for e in np.eye(7)], axis=1)
    q_target = q + np.linalg.pinv(J) @ into
    steps = []
    for _ in range(200):
        st = left.step_joints(q, q_target, dt_s=1 / 30, q_other=q_right)
        steps.append(st)
        q = st.q_rad
    s = left.config.safety
    assert min(st.checks.hand_m for st in steps) >= s.hand_margin_m  # never inside a margin
    assert min(st.checks.self_m for st in steps) >= s.margin_m
    assert np.linalg.norm(q - q_target) > 0.05  # held short of the target
    assert {st.refused_by for st in steps if st.backoff < 1.0} == {"self"}
    assert all(st.refused_by is None for st in steps if st.backoff == 1.0)


# ----------------------------------------------------------------------------- teleop
def wrist(p: tuple[float, float, float], yaw: float = 0.0) -> np.ndarray:
    """An operator wrist, hand flat (palm down: x = -z world), fingers pointing along ``yaw``."""
    T = np.eye(4)
    T[:3, :3] = rot("z", yaw) @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    T[:3, 3] = p
    return T


def ee_pose(p: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot("y", np.pi / 2)
    T[:3, 3] = p
    return T


TCFG = Teleop(filter_pos_alpha=1.0, filter_rot_alpha=1.0, stable_hold_s=0.5, auto_init_mode=None)
# asymmetric: human hands 0.5 m apart off-centre, robot ees 0.8 m apart at other heights
W0 = {"left": (0.30, 0.35, 1.10), "right": (0.32, -0.15, 1.05)}
E0 = {"left": (0.45, 0.40, 0.30), "right": (0.40, -0.40, 0.35)}


def engaged(mode: str, scale: float = 1.0) -> TeleopMapper:
    tm = TeleopMapper(TCFG)
    tm.request_init(mode, scale)  # type: ignore[arg-type]
    ee = {s: ee_pose(E0[s]) for s in E0}
    for k in range(60):
        out = tm.update(k * DT, {s: wrist(W0[s]) for s in W0}, ee)
    assert tm.state == "engaged" and out.targets["left"] is not None
    return tm


def move(tm: TeleopMapper, dl: tuple, dr: tuple) -> dict[str, np.ndarray]:
    ee = {s: ee_pose(E0[s]) for s in E0}
    w = {"left": wrist(tuple(np.add(W0["left"], dl))), "right": wrist(tuple(np.add(W0["right"], dr)))}
    out = tm.update(10.0, w, ee)
    return {s: out.targets[s][:3, 3] for s in ("left", "right")}  # type: ignore[index]


def test_engages_only_after_the_hands_are_held_still() -> None:
    tm = TeleopMapper(TCFG)
    tm.request_init("align_separately")
    ee = {s: ee_pose(E0[s]) for s in E0}
    for k in range(100):  # moving 1 cm per frame: never stable
        out = tm.update(k * DT, {s: wrist(tuple(np.add(W0[s], (0.01 * k, 0, 0)))) for s in W0}, ee)
        assert out.targets == {"left": None, "right": None}
    assert tm.state == "waiting"
    for k in range(100, 200):
        tm.update(k * DT, {s: wrist(W0[s]) for s in W0}, ee)
    assert tm.state == "engaged"


def test_the_mapper_reports_engaging_and_a_lost_hand_as_typed_events() -> None:
    tm = TeleopMapper(TCFG)
    tm.request_init("align_center")
    ee = {s: ee_pose(E0[s]) for s in E0}
    events = [ev for k in range(60) for ev in tm.update(k * DT, {s: wrist(W0[s]) for s in W0}, ee).events]
    assert events == [Event(EventKind.ENGAGED, detail="align_center")]
    lost = tm.update(60 * DT, {"left": None, "right": wrist(W0["right"])}, ee).events
    assert lost == [Event(EventKind.TRACKING_LOST, "left")] and str(lost[0]) == "left: tracking lost"


def test_align_separately_each_ee_starts_where_it_is_and_follows_its_own_wrist() -> None:
    tm = engaged("align_separately", scale=2.0)
    t = move(tm, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert np.allclose(t["left"], E0["left"]) and np.allclose(t["right"], E0["right"])
    t = move(tm, (0.05, 0.0, 0.0), (0.0, 0.0, -0.02))
    assert np.allclose(t["left"], np.add(E0["left"], (0.10, 0, 0)))
    assert np.allclose(t["right"], np.add(E0["right"], (0, 0, -0.04)))


def test_align_center_the_ee_midpoint_follows_the_wrist_midpoint() -> None:
    tm = engaged("align_center")
    mid_e = (np.asarray(E0["left"]) + np.asarray(E0["right"])) / 2
    t = move(tm, (0, 0, 0), (0, 0, 0))
    assert np.allclose((t["left"] + t["right"]) / 2, mid_e)
    # each ee keeps the operator's offset from the midpoint (not the robot's own spacing)
    assert np.allclose(t["left"] - t["right"], np.subtract(W0["left"], W0["right"]))
    t = move(tm, (0.1, 0.02, 0.0), (0.0, 0.04, 0.06))
    assert np.allclose((t["left"] + t["right"]) / 2, mid_e + np.array([0.05, 0.03, 0.03]))


@pytest.mark.parametrize("lead", ["left", "right"])
def test_align_left_or_right_one_sides_frame_for_both(lead: str) -> None:
    other = "right" if lead == "left" else "left"
    tm = engaged(f"align_{lead}")
    t = move(tm, (0, 0, 0), (0, 0, 0))
    assert np.allclose(t[lead], E0[lead])  # the lead ee stays
    assert np.allclose(t[other] - t[lead], np.subtract(W0[other], W0[lead]))  # the other keeps the human offset
    d = {"left": (0.03, 0.0, 0.01), "right": (0.0, -0.02, 0.05)}
    t = move(tm, d["left"], d["right"])
    assert np.allclose(t[lead], np.add(E0[lead], d[lead]))
    assert np.allclose(t[other] - t[lead], np.subtract(np.add(W0[other], d[other]), np.add(W0[lead], d[lead])))


def test_the_human_frame_is_gravity_aligned_by_the_wrist_heading() -> None:
    """An operator facing +y (yaw 90°) moving along their own forward moves the robot along +x."""
    tm = TeleopMapper(TCFG)
    tm.request_init("align_separately")
    ee = {s: ee_pose(E0[s]) for s in E0}
    W = {s: wrist(W0[s], yaw=np.pi / 2) for s in W0}
    for k in range(60):
        tm.update(k * DT, W, ee)
    W2 = {s: W[s].copy() for s in W}
    W2["left"][1, 3] += 0.1  # operator's forward
    out = tm.update(2.0, W2, ee)
    assert np.allclose(out.targets["left"][:3, 3], np.add(E0["left"], (0.1, 0, 0)))  # type: ignore[index]
    assert np.allclose(yaw_frame([W["left"][:3, :3]]), rot("z", np.pi / 2))


def test_wrist_rotation_maps_relative_to_the_ee_at_engage() -> None:
    tm = engaged("align_separately")
    ee = {s: ee_pose(E0[s]) for s in E0}
    w = {s: wrist(W0[s]) for s in W0}
    w["left"][:3, :3] = rot("z", 0.3) @ w["left"][:3, :3]
    out = tm.update(10.0, w, ee)
    R = out.targets["left"][:3, :3]  # type: ignore[index]
    assert np.isclose(rotation_angle(R @ ee["left"][:3, :3].T), 0.3)
    assert np.allclose(out.targets["right"][:3, :3], ee["right"][:3, :3])  # type: ignore[index]


def test_clutch_pauses_and_resumes_without_a_jump() -> None:
    tm = engaged("align_center")
    assert tm.set_clutch(False) == "paused"
    ee = {s: ee_pose(E0[s]) for s in E0}
    for k in range(1, 31):  # the operator moves 37 cm while paused
        far = {s: wrist(tuple(np.add(W0[s], np.multiply((0.3, 0.2, -0.1), k / 30)))) for s in W0}
        out = tm.update(11.0, far, ee)
        assert out.targets == {"left": None, "right": None}  # hold while paused
    assert tm.set_clutch(True) == "engaged"
    out = tm.update(11.1, far, ee)  # first frame after resume: the target is where the ee is
    for s in ("left", "right"):
        assert np.allclose(out.targets[s], ee[s])  # type: ignore[arg-type]
    far2 = {s: far[s].copy() for s in far}
    far2["left"][0, 3] += 0.05
    out = tm.update(11.2, far2, ee)
    assert np.allclose(out.targets["left"][:3, 3], np.add(E0["left"], (0.05, 0, 0)))  # type: ignore[index]


def test_reinitialise_on_request_at_any_time() -> None:
    tm = engaged("align_separately")
    tm.request_init("align_center", 0.5)
    assert tm.state == "waiting" and tm.scale == 0.5
    out = tm.update(20.0, {s: wrist(W0[s]) for s in W0}, {s: ee_pose(E0[s]) for s in E0})
    assert out.targets == {"left": None, "right": None}


def test_an_untracked_hand_holds_its_arm_and_resumes_without_a_jump() -> None:
    tm = engaged("align_separately")
    ee = {s: ee_pose(E0[s]) for s in E0}
    out = tm.update(10.0, {"left": None, "right": wrist(W0["right"])}, ee)
    assert out.targets["left"] is None and out.targets["right"] is not None
    moved = wrist(tuple(np.add(W0["left"], (0.1, 0.1, 0.0))))  # re-found 14 cm away
    out = tm.update(10.1, {"left": moved, "right": wrist(W0["right"])}, ee)
    assert np.allclose(out.targets["left"], ee["left"])  # type: ignore[arg-type]


def test_jump_rejection_holds_then_reanchors_a_wrist_that_stays_at_the_new_place() -> None:
    f = WristFilter(Teleop(filter_pos_alpha=1.0, filter_rot_alpha=1.0, jump_confirm_frames=5))
    assert f.update(wrist((0, 0, 1)))[1] == "first"
    assert f.update(wrist((0.5, 0, 1)))[1] == "jump"  # one teleport frame: dropped
    assert f.update(wrist((0.01, 0, 1)))[1] == "ok"   # back: it was a glitch
    events = [f.update(wrist((0.5, 0, 1)))[1] for _ in range(5)]
    assert events == ["jump"] * 4 + ["rejumped"]


def test_wrist_filter_low_passes_position_and_rotation() -> None:
    f = WristFilter(Teleop(filter_pos_alpha=0.5, filter_rot_alpha=0.5))
    f.update(wrist((0, 0, 1)))
    T, ev = f.update(wrist((0.02, 0, 1), yaw=0.2))
    assert ev == "ok" and np.isclose(T[0, 3], 0.01)  # type: ignore[index]
    assert np.isclose(rotation_angle(T[:3, :3].T @ wrist((0, 0, 1))[:3, :3]), 0.1)  # type: ignore[index]


def test_a_library_built_for_another_objective_is_refused_not_called(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Its entry point would read and write past the buffers (the cache key reused after the
    objective changed, as once happened): the signature is checked on load."""
    import casadi as ca

    from bunny.compiled import BuildError, CFunction, compile_cached

    x, p = ca.SX.sym("x", 3), ca.SX.sym("p", 4)
    built = ca.Function("f", [x, p], [ca.densify(x * p[:3])])
    lib = compile_cached(built, "k", tmp_path)
    CFunction.load(built, lib)
    p_more = ca.SX.sym("p", 5)  # one parameter more, same name
    with pytest.raises(BuildError, match="input 1 is 4x1"):
        CFunction(ca.Function("f", [x, p_more], [ca.densify(x * p_more[:3])]), lib)


def test_the_cache_key_follows_the_objective_itself() -> None:
    from bunny_services.arm_control.objective import ProblemSpec, build_problem

    models, other = arm_models("left"), arm_models("right")
    spec = ProblemSpec("left", True, True, True, n_other=len(other.coarse.model.spheres))
    a, b = build_problem(models.fine, models.coarse, spec), build_problem(models.fine, models.coarse, spec)
    assert a.fingerprint() == b.fingerprint()
    c = build_problem(models.fine, models.coarse, ProblemSpec("left", True, True, False, n_other=spec.n_other))
    assert c.fingerprint() != a.fingerprint()


@pytest.mark.parametrize("n_other_hand", [0, 3])
def test_the_gauss_newton_hessian_is_twice_the_residuals_jacobian_squared(n_other_hand: int) -> None:
    """The solver's Hessian, built through the sphere centres and the ee pose, is 2 JᵣᵀJᵣ of the
    residuals it minimises: at random joints, targets and other-arm spheres, every term active."""
    import casadi as ca

    from bunny_services.arm_control.objective import SCALAR_PARAMS, ProblemSpec, build_problem, pack_params

    models, other = arm_models("left"), arm_models("right")
    spec = ProblemSpec("left", True, True, True, n_other=len(other.coarse.model.spheres), n_other_hand=n_other_hand)
    prob = build_problem(models.fine, models.coarse, spec)
    J_r = ca.jacobian(prob.r, prob.x)
    reference = ca.Function("ref", [prob.x, prob.p], [2 * (J_r.T @ J_r)])
    hessian = ca.Function("H", [prob.x, prob.p], [prob.H_gn])
    rng = np.random.default_rng(7)
    lo, hi = models.fine.model.q_min_rad, models.fine.model.q_max_rad
    scalars = dict.fromkeys(SCALAR_PARAMS, 1.0) | {"d_act_m": 0.3, "d_act_env_m": 0.3, "d_act_hand_m": 0.2,
                                                   "d_act_hands_m": 0.2, "lambda_sin": 0.3}
    active = 0
    for _ in range(30):
        q = lo + (hi - lo) * rng.random(7)
        T = np.eye(4)
        T[:3, 3] = rng.normal([0.4, 0.2, 0.3], 0.2)
        others = np.c_[rng.normal([0.4, 0.0, 0.3], 0.3, (spec.n_other, 3)), rng.uniform(0.03, 0.08, spec.n_other)]
        hands = np.c_[rng.normal([0.4, 0.0, 0.3], 0.2, (n_other_hand, 3)), np.full(n_other_hand, 0.01)]
        p = pack_params(q_prev=q + rng.normal(0, 0.05, 7), T_target=T, scalars=scalars, other_spheres=others,
                        n_other=spec.n_other, other_hand_spheres=hands if n_other_hand else None,
                        n_other_hand=n_other_hand)
        want, got = np.asarray(reference(q, p)), np.asarray(hessian(q, p))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
        active += int(np.count_nonzero(np.asarray(ca.Function("r", [prob.x, prob.p], [prob.r])(q, p))))
    assert active > 30 * 40  # hinge rows active too, not only the IK's and the smoothing's


# A side grasp of the pour's cup (a recorded trial): the right hand low beside it, the wrist above
# the table. The fine spheres are 25 mm off the table (beyond the hinge's 15 mm); link 6's coarse
# enclosing sphere is 5 mm off it.
Q_SIDE_GRASP = np.array([0.4505, 0.7167, -0.1128, 1.0161, -2.758, 1.2569, -0.0452])


def test_the_table_hinge_sees_the_wrist_by_its_fine_spheres(arms) -> None:  # type: ignore[no-untyped-def]
    """The wrist's coarse sphere would hold the hand above a grasp the robot can make safely."""
    import casadi as ca

    from bunny.robots.clearance import box_sdf
    from bunny_services.arm_control.checks import OBSTACLE_BOXES
    from bunny_services.arm_control.objective import SCALAR_PARAMS, ProblemSpec, build_problem, pack_params

    ctl = arms["right"]
    models = ctl.models
    coarse = np.asarray(models.coarse.centers_world(Q_SIDE_GRASP))
    radii = np.asarray(models.coarse.radii_m).ravel()
    wrist = [i for i, s in enumerate(models.coarse.model.spheres) if s.link == "link6"]
    gap_m = min(float(box_sdf(coarse[i], c, h)) - radii[i] for i in wrist for c, h in OBSTACLE_BOXES)
    act_env_m = ctl.config.safety.env_margin_m + ctl.config.safety.env_activation_m
    assert gap_m < act_env_m  # the coarse sphere is inside the table's hinge ...
    assert ctl.checks(Q_SIDE_GRASP, None)[0].env_m > act_env_m  # ... the robot's own spheres are not
    prob = build_problem(models.fine, models.coarse, ProblemSpec("right", False, True, False))
    scalars = dict.fromkeys(SCALAR_PARAMS, 0.0) | {"w_env": 1.0, "d_act_env_m": act_env_m}
    p = pack_params(q_prev=Q_SIDE_GRASP, T_target=np.eye(4), scalars=scalars, other_spheres=None, n_other=0)
    env_cost = float(ca.Function("f", [prob.x, prob.p], [prob.f])(Q_SIDE_GRASP, p))
    assert env_cost == 0.0


def test_the_two_hands_meet_in_the_solver_on_their_fine_spheres_from_the_hinges_activation(arms) -> None:  # type: ignore[no-untyped-def]
    """The hand-to-hand hinge: zero beyond hand_margin + hand_activation of a fine hand sphere,
    growing inside it; never on the coarse spheres (those would hold the hands apart)."""
    import casadi as ca

    from bunny_services.arm_control.objective import SCALAR_PARAMS, ProblemSpec, build_problem, pack_params

    ctl = arms["left"]
    models, s = ctl.models, ctl.config.safety
    fine, _ = ctl.measure.spheres(Q_HOME)
    tip = fine[hand_spheres(models)[0]]  # one fine sphere of this hand, in the world
    prob = build_problem(models.fine, models.coarse, ProblemSpec("left", True, False, False, n_other=0,
                                                                 n_other_hand=1))
    d_act = s.hand_margin_m + s.hands_activation_m
    scalars = dict.fromkeys(SCALAR_PARAMS, 0.0) | {"w_col": 1.0, "d_act_hands_m": d_act, "d_act_m": -1.0}
    cost = ca.Function("f", [prob.x, prob.p], [prob.f])

    def cost_with_the_other_hand_at(gap_m: float) -> float:
        r_other = 0.01
        other = np.r_[tip[:3] + (tip[3] + r_other + gap_m) * np.array([0.0, 0.0, 1.0]), r_other]
        p = pack_params(q_prev=Q_HOME, T_target=np.eye(4), scalars=scalars, other_spheres=None, n_other=0,
                        other_hand_spheres=other[None], n_other_hand=1)
        return float(cost(Q_HOME, p))

    # (other fine spheres of this hand may lie nearer the probe than the one it is placed by)
    assert cost_with_the_other_hand_at(0.5) == 0.0
    near, nearer = cost_with_the_other_hand_at(d_act - 0.001), cost_with_the_other_hand_at(d_act - 0.002)
    assert near == pytest.approx(0.001**2) or 0.001**2 < near
    assert near < nearer
    with pytest.raises(ValueError, match="other_hand_spheres must be"):
        pack_params(q_prev=Q_HOME, T_target=np.eye(4), scalars=scalars, other_spheres=None, n_other=0,
                    other_hand_spheres=np.zeros((2, 4)), n_other_hand=1)


def test_the_solver_steers_a_hand_around_the_other_instead_of_into_the_filters_floor(arms) -> None:  # type: ignore[no-untyped-def]
    """With the hands near at a tick's start the step is solved with the hand-to-hand hinge; without
    it (the solver blind to the other hand) the filter refuses step after step at the margin."""
    s = arms["left"].config.safety
    near_m = s.hand_margin_m + s.hands_activation_m + HANDS_NEAR_SLACK_M
    log = _left_hand_rises(arms, (0.0, -0.10, 0.15))  # into the right hand; asserts safety every tick
    refused = sum(st.refused_by == "hand" for st in log["left"])
    hand_m = [st.checks.hand_m for st in log["left"]]
    # (the last command's distance, with the other arm's last command: ±1 mm from the tick's own)
    starts = list(zip(log["left"][1:], hand_m, strict=False))  # (a step, the distance it started from)
    assert all(st.hands_hinge for st, before in starts if before < near_m - 0.001)
    assert not any(st.hands_hinge for st, before in starts if before > near_m + 0.001)
    assert any(st.hands_hinge for st in log["left"])
    blind = {side: ArmController(side, fast_config()) for side in ("left", "right")}
    for ctl in blind.values():
        ctl.solver_hands = None
    log_blind = _left_hand_rises(blind, (0.0, -0.10, 0.15))
    refused_blind = sum(st.refused_by == "hand" for st in log_blind["left"])
    assert not any(st.hands_hinge for st in log_blind["left"])
    assert refused <= refused_blind / 4, (refused, refused_blind)


# ----------------------------------------------------------------------------- goal speed
def test_goal_speed_caps_how_far_each_frame_aims_but_the_arm_still_arrives() -> None:
    ctl = ArmController("left", fast_config(solver={"codegen": False, "goal_speed_m_s": 0.2,
                                                    "goal_rot_speed_rad_s": 0.5,
                                                    "goal_rot_speed_max_rad_s": None}))  # (the fixed cap)
    fk = ctl.models.fine.T_world_ee
    T = fk(Q_HOME)
    T[:3, 3] += [0.06, -0.04, 0.03]
    T[:3, :3] = T[:3, :3] @ rot("x", 0.3)
    q, errors = Q_HOME.copy(), []
    for _ in range(90):
        st = ctl.step(q, T, dt_s=DT)
        before, after = fk(q), fk(st.q_rad)
        assert np.linalg.norm(after[:3, 3] - before[:3, 3]) <= 0.2 * DT + 1e-4
        assert rotation_angle(before[:3, :3].T @ after[:3, :3]) <= 0.5 * DT + 1e-3
        assert st.pos_err_m == pytest.approx(np.linalg.norm(after[:3, 3] - T[:3, 3]))  # (to the target itself)
        q = st.q_rad
        errors.append(st.pos_err_m)
    assert errors[-1] < 1e-3 and errors[0] > 0.07


def test_a_wide_turn_does_not_hold_the_hands_travel_back_unless_the_caps_are_coupled() -> None:
    """The task suite's reach turns the hand half a turn while it travels: with one fraction for
    both, the hand came within reach of its position a second after a baseline without caps did."""
    fk = ArmController("left", fast_config()).models.fine.T_world_ee
    T = fk(Q_HOME)
    T[:3, 3] += [0.05, -0.03, 0.02]
    T[:3, :3] = T[:3, :3] @ rot("x", 1.2)
    pos_err = {}
    for coupled in (False, True):
        ctl = ArmController("left", fast_config(solver={"codegen": False, "goal_coupled": coupled}))
        q = Q_HOME.copy()
        for _ in range(45):  # 0.5 s: the travel (6 cm) fits at 0.25 m/s, the turn (1.2 rad) at 0.8 rad/s does not
            st = ctl.step(q, T, dt_s=DT)
            before, after = fk(q), fk(st.q_rad)
            assert rotation_angle(before[:3, :3].T @ after[:3, :3]) <= 0.8 * DT + 1e-3  # the turn keeps its cap
            q = st.q_rad
        pos_err[coupled] = st.pos_err_m
    assert pos_err[False] < 0.005 < 0.02 < pos_err[True], pos_err


def test_a_turn_the_joints_have_room_for_runs_above_the_turn_cap() -> None:
    """The pour's tilt turns the hand about its fingers' axis (joint 7's, capped at 1.5 rad/s) at up
    to 1.26 rad/s: at the 0.8 rad/s cap the cup tipped 0.6 s after the baseline's. Where the joints'
    bounds leave room once the travel has its share, the cap rises to ``goal_rot_speed_max_rad_s``."""
    T = ArmController("left", fast_config()).models.fine.T_world_ee(Q_HOME + np.r_[np.zeros(6), 1.0])
    turned = {}
    for w_max in (None, 1.5):
        ctl = ArmController("left", fast_config(solver={"codegen": False, "goal_rot_speed_max_rad_s": w_max}))
        fk, q = ctl.models.fine.T_world_ee, Q_HOME.copy()
        for _ in range(45):  # 0.5 s
            st = ctl.step(q, T, dt_s=DT)
            rate = rotation_angle(fk(q)[:3, :3].T @ fk(st.q_rad)[:3, :3]) / DT
            assert rate <= (w_max or 0.8) + 0.05  # (the solver's fit about the goal)
            q = st.q_rad
        turned[w_max] = 1.0 - st.rot_err_rad
    assert turned[None] < 0.8 * 0.5 + 0.03 and turned[1.5] > 0.55, turned


def test_within_a_hinges_reach_the_goal_is_the_target_itself() -> None:
    """(A goal a few millimetres off pulls too weakly to work the arm past a hinge.)"""
    capped, free = (ArmController("left", fast_config(solver={"codegen": False, "goal_speed_m_s": v,
                                                             "goal_rot_speed_rad_s": None}))
                    for v in (0.05, None))
    fk = capped.models.fine.T_world_ee
    q_low = np.array([0.0, 0.27, 0.0, 0.9, 0.0, 1.2, 0.0])  # the hand 1 cm over the table
    assert capped.checks(q_low, None)[1] > 0 and capped.checks(Q_HOME, None)[1] == 0
    for q, same in ((q_low, True), (Q_HOME, False)):
        T = fk(q)
        T[:3, 3] += [0.05, 0.03, 0.04]
        a, b = capped.step(q, T, dt_s=DT).q_rad, free.step(q, T, dt_s=DT).q_rad
        assert np.allclose(a, b) == same


# ----------------------------------------------------------------------------- damping
def test_near_the_aligned_wrist_the_arm_goes_the_short_way_instead_of_spinning_joints_5_and_7() -> None:
    """With joint 6 near zero, joints 5 and 7 line up and counter-rotating them barely moves the
    hand; an undamped solve spins them (in the lift-box reach, ~π each) where a short way exists.
    The smoothing weight damps that as DLS's damping does."""
    ctl = ArmController("left", fast_config())
    q0 = np.array([0.0, -0.3, 0.0, 0.9, 0.0, 0.06, 0.0])  # joint 6 at 0.06 rad
    T = ctl.models.fine.T_world_ee(np.array([0.0, -0.3, 0.0, 0.9, 1.0, -0.3, -1.0]))
    q, path_rad = q0.copy(), 0.0
    for _ in range(200):
        st = ctl.step(q, T, dt_s=DT)
        path_rad += float(np.abs(st.q_rad - q).sum())
        q = st.q_rad
    assert st.pos_err_m < 1e-3 and st.rot_err_rad < 1e-2
    assert path_rad < 1.25 * float(np.abs(q - q0).sum())  # (undamped, 0.01 /rad²: 1.8 ×)
