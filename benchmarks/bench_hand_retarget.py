"""Hand retargeting benchmark: loop-joint variants and solvers, side by side with dex-retargeting.

    python benchmarks/bench_hand_retarget.py                 # table (markdown) on stdout
    python benchmarks/bench_hand_retarget.py --json          # one JSON object
    python benchmarks/bench_hand_retarget.py --no-dex        # without dex-retargeting
    python benchmarks/bench_hand_retarget.py --robots xarm7-ability,ur5e-leap   # per robot file and hand

Everything runs in this one process, pinned to one core (``--cpu``), on the same model (the
bunny.robots Ability hand; dex-retargeting reads the same model exported as URDF with its
``<mimic>`` tags) and the same keypoints: a scripted operator (``bunny.human_hand``) going
through open, fist, pinch and spread poses at 90 Hz with a slight tremor, then (right hand)
300 frames of real human motion (``data/human_hand_right_dev.npy``). Each row is a
warm-started sequence from the open hand; the time is one ``solve`` per frame (the optimiser
alone: no output filter, for every row). The error is the mean over frames and the five
wrist -> fingertip vectors of ``|alpha v_i - FK_i(q)|`` in mm, computed with our FK on the
joint vector each method outputs. For (a), whose passive joints are free, a second error is
given for the hand as it really moves: its passive joints put back on the linkage.

dex-retargeting needs torch (``pip install torch==2.13.0 dex-retargeting six``): a benchmark-only
dependency, never imported by the service or the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bunny.frames import mano21, operator_keypoints
from bunny.human_hand import blend, fist, joint_poses, open_hand, pinch, spread
from bunny.robots import build_urdf
from bunny_services.hand_retarget.config import HandSpec, SolverSpec, load_hand_spec
from bunny_services.hand_retarget.optimizer import VectorRetargeter

PAPER_SPEEDUP = 10.2  # constraints vs reduced, the paper's Tab. 1 (34.98 ms vs 3.43 ms)
REAL_MOTION = Path(__file__).with_name("data") / "human_hand_right_dev.npy"
PYTHON_ROW = "(d) reduced, exact law, objective in Python"


# --------------------------------------------------------------------------- the operator
def scripted_operator(side: str, frames: int, seed: int = 0) -> np.ndarray:
    """MANO-21 keypoints (frames, 21, 3) in the operator frame: poses held ~0.2 s, moved ~0.6 s."""
    poses = {"open": open_hand(), "fist": fist(), "pinch": pinch(), "spread": spread()}
    order = ["open", "fist", "open", "pinch", "open", "spread", "fist", "pinch", "spread", "open"]
    hold, move = 18, 54
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, (5, 4))
    out = []
    k = 0
    while len(out) < frames:
        a, b = poses[order[k % len(order)]], poses[order[(k + 1) % len(order)]]
        for i in range(hold + move):
            t = 0.0 if i < hold else 0.5 - 0.5 * np.cos(np.pi * (i - hold) / move)
            n = len(out)
            tremor = np.radians(1.0) * np.sin(2 * np.pi * 8.0 * n / 90.0 + phases)  # 1 deg, 8 Hz
            out.append(mano21(operator_keypoints(joint_poses(blend(a, b, t) + tremor, side), side)))  # type: ignore[arg-type]
        k += 1
    return np.array(out[:frames])


# --------------------------------------------------------------------------- measuring
def summarize_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean())}


def run_rows(solve: Callable[[np.ndarray], np.ndarray], targets: np.ndarray, judge: VectorRetargeter,
             warmup: int = 30) -> dict[str, Any]:
    """Time ``solve`` (target vectors -> q_full in hand-file order) over the sequence."""
    for t in targets[:warmup]:
        solve(t)
    times, errors, real = [], [], []
    qs = []
    for t in targets:
        t0 = time.perf_counter()
        q_full = solve(t)
        times.append(time.perf_counter() - t0)
        qs.append(q_full)
    for t, q_full in zip(targets, qs, strict=True):
        errors.append(np.linalg.norm(judge.robot_vectors(q_full) - t, axis=1).mean())
        # The real hand: its active joints as commanded, its PIPs where the four-bar puts them.
        q_real = judge.full_from_active(_active_of(judge, q_full))
        real.append(np.linalg.norm(judge.robot_vectors(q_real) - t, axis=1).mean())
    return summarize_ms(times) | {"error_mm": 1e3 * float(np.mean(errors)),
                                  "error_real_hand_mm": 1e3 * float(np.mean(real))}


def _active_of(r: VectorRetargeter, q_full: np.ndarray) -> np.ndarray:
    by_name = dict(zip(r.spec.full_joints, q_full, strict=True))
    return np.array([by_name[n] for n in r.spec.active_joints])


def ours(spec: HandSpec, urdf: str, variant: str, coupling: str, solver: SolverSpec,
         cold: bool = False) -> Callable[[np.ndarray], np.ndarray]:
    """Our retargeter; ``cold``: every frame from the neutral pose (no warm start)."""
    r = VectorRetargeter(spec, urdf, variant=variant, coupling=coupling, solver=solver)  # type: ignore[arg-type]
    if variant == "reduced" and solver.codegen and not r.compiled:
        raise SystemExit("the compiled objective did not build (no C compiler?): not timing Python under its name")
    stats = {"failures": 0, "evaluations": 0, "solves": 0}

    def solve(target: np.ndarray) -> np.ndarray:
        if cold:
            r.reset()
        sol = r.solve(target)
        stats["failures"] += not sol.success
        stats["evaluations"] += sol.evaluations
        stats["solves"] += 1
        return sol.q_full

    solve.stats = stats  # type: ignore[attr-defined]
    return solve


def scipy_slsqp(spec: HandSpec, urdf: str, solver: SolverSpec) -> Callable[[np.ndarray], np.ndarray]:
    """The same objective and gradient (reduced, exact law) under SciPy's SLSQP."""
    from scipy.optimize import minimize

    r = VectorRetargeter(spec, urdf, variant="reduced", coupling="exact", solver=solver)
    bounds = list(zip(r.x_lower, r.x_upper, strict=True))
    state = {"x": r._x_last.copy()}
    scale = solver.objective_scale

    def solve(target: np.ndarray) -> np.ndarray:
        x_prev = state["x"]

        def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
            v, g = r.objective(x, target, x_prev)
            return scale * v, scale * g

        res = minimize(fun, x_prev, jac=True, bounds=bounds, method="SLSQP",
                       options={"ftol": 1e-6, "maxiter": 100})
        state["x"] = np.clip(res.x, r.x_lower, r.x_upper)
        return r.full_from_active(state["x"])

    return solve


def dex(spec: HandSpec, side: str, workdir: Path) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """dex-retargeting's vector optimizer with mimic joints, on our URDF (linear law)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from importlib import metadata

    import torch
    from dex_retargeting.retargeting_config import RetargetingConfig

    torch.set_num_threads(1)
    urdf_path = workdir / f"ability_hand_{side}.urdf"
    urdf_path.write_text(build_urdf("hand", side))  # type: ignore[arg-type]
    vectors = spec.vectors
    config = RetargetingConfig(
        type="vector", urdf_path=str(urdf_path),
        target_joint_names=list(spec.active_joints),
        target_origin_link_names=[v.robot_origin for v in vectors],
        target_task_link_names=[v.robot_task for v in vectors],
        target_link_human_indices=np.array([[v.human_origin for v in vectors], [v.human_task for v in vectors]]),
        scaling_factor=spec.scale,
        low_pass_alpha=-1,  # no output filter, as for our rows
    )
    retargeting = config.build()
    names = retargeting.optimizer.robot.dof_joint_names
    to_ours = np.array([names.index(n) for n in spec.full_joints])

    def solve(human_vectors: np.ndarray) -> np.ndarray:
        # dex-retargeting scales the human vectors itself: pass them unscaled
        return retargeting.retarget(human_vectors / spec.scale)[to_ours]

    version = f"dex-retargeting {metadata.version('dex-retargeting')}, torch {torch.__version__}"
    return solve, version


def print_table(rows: dict[str, dict[str, Any]]) -> None:
    print("| method | p50 ms | p99 ms | vector error mm (as output) | on the real hand (exact linkage) "
          "| evaluations / frame | failures |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for label, row in rows.items():
        evals = f"{row['evaluations_per_frame']:.1f}" if "evaluations_per_frame" in row else "-"
        print(f"| {label} | {row['p50_ms']:.3f} | {row['p99_ms']:.3f} | {row['error_mm']:.2f} | "
              f"{row['error_real_hand_mm']:.2f} | {evals} | {row.get('failures', '-')} |")


# --------------------------------------------------------------------------- main
def robots_table(names: list[str], frames: int, as_json: bool) -> int:
    """The service's solve ((d): reduced, exact law where the robot file names one) per robot file and
    hand, on the scripted operator and on the real motion (the left hand gets its mirror image: in a
    hand's operator frame, x out of the palm and z to the middle tip, a left thumb lies at -y)."""
    from bunny.robots.robotfile import load_robot
    from bunny_services.hand_retarget.config import hand_spec_from_robot

    real_kp = np.load(REAL_MOTION)
    out: list[dict[str, Any]] = []
    for name in names:
        robot = load_robot(name)
        for side in ("left", "right"):
            spec, urdf = hand_spec_from_robot(robot, side)
            judge = VectorRetargeter(spec, urdf)
            real = real_kp if side == "right" else real_kp * np.array([1.0, -1.0, 1.0])
            for label, kp in (("scripted", scripted_operator(side, frames)), ("real", real)):
                targets = np.array([judge.target_vectors(k) for k in kp])
                solve = ours(spec, urdf, "reduced", "exact", SolverSpec())
                row = run_rows(solve, targets, judge)
                out.append({"robot": name, "side": side, "input": label, "joints": len(spec.active_joints),
                            "vectors": len(spec.vectors), "p50_ms": row["p50_ms"], "p99_ms": row["p99_ms"],
                            "error_mm": row["error_real_hand_mm"],
                            "failures": solve.stats["failures"]})  # type: ignore[attr-defined]
    if as_json:
        print(json.dumps(out, indent=2))
        return 0
    print("| robot | hand | input | actuated joints | vectors | p50 ms | p99 ms | vector error mm | failures |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in out:
        print(f"| {r['robot']} | {r['side']} | {r['input']} | {r['joints']} | {r['vectors']} | {r['p50_ms']:.3f} | "
              f"{r['p99_ms']:.3f} | {r['error_mm']:.1f} | {r['failures']} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--side", choices=["left", "right"], default="right")
    p.add_argument("--frames", type=int, default=720)
    p.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last one)")
    p.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    p.add_argument("--no-dex", action="store_true")
    p.add_argument("--no-solvers", action="store_true", help="skip the solver comparison")
    p.add_argument("--repeat", type=int, default=3, help="runs of each solver (median reported)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--robots", metavar="A,B", help="only the service's solve, per robot file (bunny robots list) "
                   "and hand")
    args = p.parse_args(argv)

    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[-1] if args.cpu is None else args.cpu
    if not args.no_pin:
        os.sched_setaffinity(0, {cpu})
    if args.robots:
        return robots_table(args.robots.split(","), args.frames, args.json)

    spec, base = load_hand_spec(f"{args.side}_ability.yaml")
    urdf = spec.model_urdf(base)
    judge = VectorRetargeter(spec, urdf)
    kp = scripted_operator(args.side, args.frames)
    targets = np.array([judge.target_vectors(k) for k in kp])
    default = SolverSpec()

    rows: dict[str, dict[str, Any]] = {}
    real_targets = np.array([judge.target_vectors(k) for k in np.load(REAL_MOTION)]) if args.side == "right" else None
    variants = [("(a) all 10 joints free", "free", "linear"),
                ("(b) loop joints as constraints, linear law", "constrained", "linear"),
                ("(b') loop joints as constraints, exact law", "constrained", "exact"),
                ("(c) reduced, linear law", "reduced", "linear"),
                ("(d) reduced, exact law", "reduced", "exact")]
    def measured(solve: Callable[[np.ndarray], np.ndarray]) -> dict[str, Any]:
        row = run_rows(solve, targets, judge)
        st = solve.stats  # type: ignore[attr-defined]
        return row | {"failures": st["failures"], "evaluations_per_frame": st["evaluations"] / st["solves"]}

    for label, variant, coupling in variants:
        rows[label] = measured(ours(spec, urdf, variant, coupling, default))
    python = default.model_copy(update={"codegen": False})
    rows[PYTHON_ROW] = measured(ours(spec, urdf, "reduced", "exact", python))
    real: dict[str, dict[str, Any]] = {}
    if real_targets is not None:  # real human motion (right hand): the harder input
        for label, variant, coupling in [*variants, (PYTHON_ROW, "reduced", "exact")]:
            solver = python if label == PYTHON_ROW else default
            real[label] = run_rows(solve := ours(spec, urdf, variant, coupling, solver), real_targets, judge) | {
                "failures": solve.stats["failures"],  # type: ignore[attr-defined]
                "evaluations_per_frame": solve.stats["evaluations"] / solve.stats["solves"]}  # type: ignore[attr-defined]
    cold: dict[str, dict[str, Any]] = {}
    for label, variant, coupling in variants[1:4]:
        cold[label] = measured(ours(spec, urdf, variant, coupling, default, cold=True))
    dex_version = None
    if not args.no_dex:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                solve, dex_version = dex(spec, args.side, Path(tmp))
            except ImportError as exc:
                print(f"dex-retargeting not available: {exc}", file=sys.stderr)
            else:
                rows["dex-retargeting (vector, mimic)"] = run_rows(solve, targets, judge)
                if real_targets is not None:
                    real["dex-retargeting (vector, mimic)"] = run_rows(solve, real_targets, judge)

    solvers: dict[str, dict[str, Any]] = {}
    if not args.no_solvers:
        makers: dict[str, Callable[[], Callable[[np.ndarray], np.ndarray]]] = {
            f"NLopt {a.upper()}": (lambda a=a: ours(spec, urdf, "reduced", "exact",
                                                    default.model_copy(update={"algorithm": a})))
            for a in ("slsqp", "lbfgs", "mma")}
        makers["NLopt SLSQP, unscaled objective"] = lambda: ours(
            spec, urdf, "reduced", "exact", default.model_copy(update={"objective_scale": 1.0}))
        try:
            import scipy  # noqa: F401

            makers["SciPy SLSQP"] = lambda: scipy_slsqp(spec, urdf, default)
        except ImportError:
            pass
        # Interleaved repeats, median of each statistic: solver differences are near the noise.
        runs: dict[str, list[dict[str, Any]]] = {k: [] for k in makers}
        for _ in range(args.repeat):
            for label, make in makers.items():
                runs[label].append(run_rows(make(), targets, judge))
        solvers = {label: {key: float(np.median([r[key] for r in rs])) for key in rs[0]} for label, rs in runs.items()}

    b, c = rows["(b) loop joints as constraints, linear law"]["p50_ms"], rows["(c) reduced, linear law"]["p50_ms"]
    result: dict[str, Any] = {"side": args.side, "frames": args.frames, "cpu": cpu, "rows": rows, "real_motion": real,
                              "cold_start": cold, "solvers": solvers, "constraints_over_reduced_p50": b / c,
                              "paper_constraints_over_reduced": PAPER_SPEEDUP, "dex": dex_version}
    dex_row = rows.get("dex-retargeting (vector, mimic)")
    if dex_row:
        result["dex_over_reduced_exact_p50"] = dex_row["p50_ms"] / rows["(d) reduced, exact law"]["p50_ms"]
        result["dex_over_reduced_linear_p50"] = dex_row["p50_ms"] / c
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"hand retargeting, {args.side} Ability hand, {args.frames} frames, one core (cpu {cpu})\n")
    print_table(rows)
    if real:
        print(f"\nreal human motion ({REAL_MOTION.name}: MediaPipe, ~3 Vision Pro frames apart):\n")
        print_table(real)
    print("\nwithout warm start (every frame from the open hand):\n")
    print("| method | p50 ms | p99 ms | vector error mm | evaluations / frame |\n| --- | --- | --- | --- | --- |")
    for label, row in cold.items():
        print(f"| {label} | {row['p50_ms']:.3f} | {row['p99_ms']:.3f} | {row['error_mm']:.2f} | "
              f"{row['evaluations_per_frame']:.1f} |")
    bc_cold = cold["(b) loop joints as constraints, linear law"]["p50_ms"] / cold["(c) reduced, linear law"]["p50_ms"]
    print(f"\n(b)/(c) p50: {b / c:.2f}x warm-started, {bc_cold:.2f}x cold (paper: {PAPER_SPEEDUP}x)")
    if dex_row:
        print(f"dex-retargeting / (d) p50: {result['dex_over_reduced_exact_p50']:.1f}x; "
              f"/ (c): {result['dex_over_reduced_linear_p50']:.1f}x ({dex_version})")
    if solvers:
        print(f"\nsolvers on (d), median of {args.repeat} interleaved runs:\n\n"
              "| solver | p50 ms | p99 ms | vector error mm |\n| --- | --- | --- | --- |")
        for label, row in solvers.items():
            print(f"| {label} | {row['p50_ms']:.3f} | {row['p99_ms']:.3f} | {row['error_mm']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
