"""arm-control solve time per arm: the paper's Table 1 motion-control rows, on one core.

    python benchmarks/bench_arm_control.py [--ticks 600] [--solvers gauss_newton_c,gauss_newton,ipopt]

Both arms follow a scripted bimanual wrist trajectory (figure-eights with wrist rotations, the
arms passing close to each other and to the table); the left arm's solves are timed. Rows: IK
only, + collision (self, arm-arm, table), + singularity, + both; per solver p50 / p99 ms of the
solver call alone, and of the whole step (solver + safety filter). Comparisons on the same
targets, IK only: a plain damped-least-squares IK like the paper's public code
(v = Jᵀ(JJᵀ + 1e-5 I)⁻¹ e, step 0.05... here up to 100 iterations of full steps) and pink (if
installed: ``pip install pin-pink``, benchmark-only). Compiled solvers are built once into the
cache (first run: ~1-2 min of gcc).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bunny.frames import rot_x, rot_z
from bunny_services.arm_control.config import ArmControlConfig
from bunny_services.arm_control.controller import ArmController

DT = 1 / 90
Q_HOME = np.array([0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0])
ROWS = {
    "IK only": {"collision": False, "environment": False, "singularity": False},
    "+ collision": {"collision": True, "environment": True, "singularity": False},
    "+ singularity": {"collision": False, "environment": False, "singularity": True},
    "+ collision + singularity": {"collision": True, "environment": True, "singularity": True},
}
SOLVERS = {
    # compiled rows build before they are timed (never the uncompiled solver while gcc runs)
    "gauss_newton_c": {"kind": "gauss_newton", "codegen": True, "background_build": False},
    "gauss_newton": {"kind": "gauss_newton", "codegen": False},
    "ipopt": {"kind": "ipopt", "codegen": False},
    "ipopt_c": {"kind": "ipopt", "codegen": True, "background_build": False},  # compiled callbacks, IPOPT
}


def trajectory(ctl: dict[str, ArmController], ticks: int) -> dict[str, list[np.ndarray]]:
    out: dict[str, list[np.ndarray]] = {"left": [], "right": []}
    for s, sign in (("left", 1.0), ("right", -1.0)):
        T0 = ctl[s].models.fine.T_world_ee(Q_HOME)
        for k in range(ticks):
            t = k * DT
            T = T0.copy()
            T[:3, 3] += [0.15 * np.sin(0.7 * t), -sign * 0.18 * (1 - np.cos(0.5 * t)), 0.12 * np.sin(1.4 * t) - 0.05]
            T[:3, :3] = rot_z(0.4 * np.sin(0.6 * t)) @ rot_x(0.3 * np.sin(0.9 * t)) @ T[:3, :3]
            out[s].append(T)
    return out


def run(row: dict, solver: dict, ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                      dict[str, list]]:
    cfg = ArmControlConfig.model_validate({"terms": row, "solver": solver})
    ctl = {s: ArmController(s, cfg) for s in ("left", "right")}
    if cfg.solver.codegen and not all(c.compiled and c.measure.compiled for c in ctl.values()):
        raise SystemExit(f"{cfg.solver.kind} compiled: the library did not build (no C compiler?): "
                         "not timing the uncompiled solver under its name")
    targets = trajectory(ctl, ticks)
    q = {s: Q_HOME.copy() for s in ctl}
    solve_ms, step_ms, err, iters, hinge = [], [], [], [], []
    for k in range(ticks):
        for s, o in (("left", "right"), ("right", "left")):
            t0 = time.perf_counter()
            st = ctl[s].step(q[s], targets[s][k], dt_s=DT, q_other=q[o])
            if s == "left":
                step_ms.append((time.perf_counter() - t0) * 1e3)
                solve_ms.append(st.solve.solve_s * 1e3 if st.solve else np.nan)
                err.append(st.pos_err_m)
                iters.append(st.solve.iterations if st.solve else np.nan)
                hinge.append(st.hands_hinge)
            q[s] = st.q_rad
    return (np.array(solve_ms), np.array(step_ms), np.array(err), np.array(iters, float), np.array(hinge),
            targets)


def dls_ik(kin, targets: list[np.ndarray]) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The paper's public arm IK: v = Jᵀ(JJᵀ + 1e-5 I)⁻¹ log6(error), warm-started, ≤ 100 iterations."""
    q, ms = Q_HOME.copy(), []
    for T in targets:
        t0 = time.perf_counter()
        for _ in range(100):
            Tq = kin.T_world_ee(q)
            e_p = T[:3, 3] - Tq[:3, 3]
            R = T[:3, :3] @ Tq[:3, :3].T
            ang = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
            w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
            e_r = w * (ang / (2 * np.sin(ang))) if ang > 1e-9 else w / 2
            e = np.r_[e_p, e_r]
            if np.linalg.norm(e) < 1e-4:
                break
            J = kin.jac(q)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-5 * np.eye(6), e)
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.array(ms)


def pink_ik(side: str, targets: list[np.ndarray]) -> np.ndarray | None:
    try:
        import pink
        import pinocchio as pin
        from pink.tasks import FrameTask
    except ImportError:
        return None
    from bunny.robots import ARM_JOINT_NAMES, BIMANUAL_BASE_POS_M, load_pinocchio
    from bunny_services.arm_control.kinematics import load_arm_model

    model = load_pinocchio("arm_hand", side)
    data = model.createData()
    idx = [model.joints[model.getJointId(n)].idx_q for n in ARM_JOINT_NAMES]
    q = pin.neutral(model)
    q[idx] = Q_HOME
    config = pink.Configuration(model, data, q)
    task = FrameTask("base", position_cost=1.0, orientation_cost=0.3)
    T_ee_base = np.linalg.inv(load_arm_model(side).T_j7_ee)  # base frame == joint7 frame here
    ms = []
    for T in targets:
        Tb = T @ T_ee_base
        Tb[:3, 3] -= np.asarray(BIMANUAL_BASE_POS_M[side])
        task.set_target(pin.SE3(Tb[:3, :3], Tb[:3, 3]))
        t0 = time.perf_counter()
        v = pink.solve_ik(config, [task], DT, solver="quadprog" if _has("quadprog") else "proxqp")
        config.integrate_inplace(v, DT)
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.array(ms)


def _has(mod: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(mod) is not None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated row names")
    ap.add_argument("--ipopt-opt", action="append", default=[], metavar="NAME=VALUE",
                    help="extra IPOPT option to compare settings, e.g. hessian_approximation=limited-memory")
    ap.add_argument("--hands-hinge", choices=("near", "always"), default="near",
                    help="the solver with the hand-to-hand hinge: where the hands are near (as served), "
                         "or on every tick (its cost)")
    args = ap.parse_args()
    from bunny_services.arm_control import controller as controller_mod
    from bunny_services.arm_control import solver as solver_mod

    if args.hands_hinge == "always":
        controller_mod.HANDS_NEAR_SLACK_M = float("inf")
    for kv in args.ipopt_opt:
        name, value = kv.split("=", 1)
        try:
            solver_mod.IPOPT_EXTRA["ipopt." + name] = float(value) if "." in value or "e" in value else int(value)
        except ValueError:
            solver_mod.IPOPT_EXTRA["ipopt." + name] = value
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core, like the paper
    print(f"arm-control, left arm, {args.ticks} ticks of a bimanual trajectory, one core")
    print(f"{'row':28s} {'solver':16s} {'solve p50':>10s} {'p99':>8s} {'step p50':>9s} {'p99':>8s} "
          f"{'err p50 mm':>10s} {'err p99 mm':>10s} {'iters p50':>9s} {'hands hinge':>11s}")
    targets = None
    for name in args.solvers.split(","):
        for row in args.rows.split(","):
            solve, step, err, iters, hinge, targets = run(ROWS[row], SOLVERS[name], args.ticks)
            w = slice(30, None)  # after the warm-up
            print(f"{row:28s} {name:16s} {np.nanpercentile(solve[w], 50):10.3f} {np.nanpercentile(solve[w], 99):8.3f} "
                  f"{np.percentile(step[w], 50):9.3f} {np.percentile(step[w], 99):8.3f} "
                  f"{np.median(err[w]) * 1e3:10.2f} "
                  f"{np.percentile(err[w], 99) * 1e3:10.2f} {np.nanmedian(iters[w]):9.0f} "
                  f"{100 * hinge[w].mean():10.0f}%",
                  flush=True)
    assert targets is not None
    from bunny_services.arm_control.controller import arm_models

    ms = dls_ik(arm_models("left").fine, targets["left"])
    print(f"{'IK only':28s} {'DLS (public)':16s} {np.percentile(ms, 50):10.3f} {np.percentile(ms, 99):8.3f}")
    pk = pink_ik("left", targets["left"])
    if pk is None:
        print(f"{'IK only':28s} {'pink':16s} (not installed: pip install pin-pink)")
    else:
        print(f"{'IK only':28s} {'pink (1 step)':16s} {np.percentile(pk, 50):10.3f} {np.percentile(pk, 99):8.3f}")


if __name__ == "__main__":
    main()
