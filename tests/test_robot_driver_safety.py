"""robot-driver pure logic: the safety guard (watchdog, clamps, soft start, e-stop), FSR counts,
and the Ability Hand byte protocol."""

from __future__ import annotations

import numpy as np
import pytest

from bunny_services.robot_driver.drivers import ability_protocol as proto
from bunny_services.robot_driver.safety import GuardConfig, JointGuard, JointLimits
from bunny_services.robot_driver.touch import FsrModel, FsrParams

DT = 0.005
V_MAX = np.array([0.8, 0.8, 0.8, 0.8, 1.0, 1.0, 1.5])


def limits() -> JointLimits:
    return JointLimits(np.full(7, -2.0), np.full(7, 2.0), V_MAX.copy())


def started(q0: np.ndarray | None = None, **cfg: float) -> JointGuard:
    g = JointGuard(limits(), GuardConfig(**cfg))
    g.start(np.zeros(7) if q0 is None else q0)
    return g


def run(g: JointGuard, t0: float, seconds: float, target: np.ndarray | None = None) -> tuple[float, list[np.ndarray]]:
    out, t = [], t0
    for _ in range(round(seconds / DT)):
        t += DT
        if target is not None:
            g.command(target, t)
        out.append(g.step(t, DT))
    return t, out


def test_before_any_command_it_holds_the_measured_position() -> None:
    g = started(np.full(7, 0.3))
    _, out = run(g, 0.0, 0.2)
    assert all(np.array_equal(q, np.full(7, 0.3)) for q in out) and g.mode == "idle"


def test_soft_start_moves_at_a_third_of_the_cap_until_the_first_pose_is_reached() -> None:
    g = started()
    t, out = run(g, 0.0, 0.1, np.full(7, 1.0))
    steps = np.diff(np.array([np.zeros(7), *out]), axis=0)
    assert np.allclose(steps, V_MAX * DT / 3)
    t, out = run(g, t, 5.0, np.full(7, 1.0))
    assert g.mode == "tracking" and np.allclose(out[-1], 1.0)
    t, out = run(g, t, 0.1, np.full(7, -1.0))  # after the soft start: full speed
    assert np.allclose(np.diff(np.array(out), axis=0), -V_MAX * DT)


def test_every_step_respects_the_velocity_cap_and_the_joint_limits() -> None:
    g = started()
    rng = np.random.default_rng(1)
    prev, t = np.zeros(7), 0.0
    for _ in range(400):
        t += DT
        g.command(rng.uniform(-5, 5, 7), t)
        q = g.step(t, DT)
        assert np.all(np.abs(q - prev) <= V_MAX * DT + 1e-12)
        assert np.all(q >= -2.0) and np.all(q <= 2.0)
        prev = q


def test_a_command_counts_as_too_fast_on_its_senders_plan_timeline_not_on_its_arrival() -> None:
    """A plan at 0.85 v_max, one command per 12.5 ms, arriving in bunches (two 1 ms apart, then a
    24 ms gap): judged by its plan stamps none is too fast; the same arrivals without plan stamps
    count every bunched one; a plan faster than v_max counts however its commands arrive."""
    plan_dt_s, step = 0.0125, 0.85 * V_MAX * 0.0125
    arrivals = [0.1 + 0.025 * (k // 2) + 0.001 * (k % 2) for k in range(40)]

    def speed_clamps(delta: np.ndarray, *, plan_stamps: bool) -> int:
        g = started()
        for k, t in enumerate(arrivals):
            plan_ns = int(1e9 + k * plan_dt_s * 1e9) if plan_stamps else None
            assert g.command(k * delta, t, plan_stamp_ns=plan_ns) is None
        return g.clamped.get("speed", 0)

    assert speed_clamps(step, plan_stamps=True) == 0
    assert speed_clamps(step, plan_stamps=False) == 20  # every second one
    assert speed_clamps(1.2 * V_MAX * plan_dt_s, plan_stamps=True) == 39


def test_stale_commands_hold_the_last_applied_target_and_resume_with_a_ramp() -> None:
    g = started(timeout_s=0.1)
    t, _ = run(g, 0.0, 10.0, np.full(7, 0.5))  # converged
    g.command(np.full(7, 1.5), t)  # a far target, then silence
    t, out = run(g, t, 0.3)
    held = out[round(0.1 / DT) + 1]
    assert g.mode == "holding"
    assert all(np.array_equal(q, held) for q in out[round(0.1 / DT) + 1:])  # no drift while held
    assert np.all(held < 1.5)  # it did not run on to the stale target
    t, out = run(g, t, 0.2, np.full(7, -1.0))  # commands resume far away
    assert np.all(np.abs(out[0] - held) <= V_MAX * DT + 1e-12)  # no jump: the cap is the ramp
    assert g.mode == "tracking"


def test_nan_and_wrong_shape_commands_are_rejected_and_counted() -> None:
    g = started()
    assert g.command(np.full(7, np.nan), 0.0) == "not_finite"
    assert g.command(np.array([0.0, np.inf, 0, 0, 0, 0, 0]), 0.0) == "not_finite"
    assert g.command(np.zeros(6), 0.0) == "shape"
    assert g.rejected == {"not_finite": 2, "shape": 1}
    assert np.array_equal(g.step(0.01, DT), np.zeros(7))  # nothing moved


def test_emergency_stop_holds_the_measured_position_until_released_then_soft_starts() -> None:
    g = started()
    t, _ = run(g, 0.0, 5.0, np.full(7, 0.4))
    g.estop(np.full(7, 0.39))
    assert g.command(np.full(7, 1.0), t) == "estopped"
    t, out = run(g, t, 0.2)
    assert all(np.array_equal(q, np.full(7, 0.39)) for q in out)
    g.release(np.full(7, 0.39))
    t, out = run(g, t, 0.05, np.full(7, 1.0))
    assert g.mode == "soft_start" and np.allclose(out[0] - 0.39, V_MAX * DT / 3)


def test_a_command_stamped_too_long_ago_or_in_the_future_or_replayed_never_moves_the_joints() -> None:
    g = started(timeout_s=0.1, clock_skew_s=0.02)
    t = 1.0
    assert g.command(np.full(7, 0.5), t, stamp_ns=10**18, stamp_age_s=0.5) == "stale_stamp"  # waited 0.5 s
    assert g.command(np.full(7, 0.5), t, stamp_ns=1, stamp_age_s=1.7e9) == "stale_stamp"  # stamp_ns=1
    assert g.command(np.full(7, 0.5), t, stamp_ns=10**18, stamp_age_s=-0.5) == "future_stamp"  # a clock ahead
    assert g.command(np.full(7, 0.5), t, stamp_ns=10**18, stamp_age_s=0.01) is None
    assert g.command(np.full(7, -0.5), t + DT, stamp_ns=10**18, stamp_age_s=0.01) == "replayed"  # the same stamp
    assert g.command(np.full(7, -0.5), t + DT, stamp_ns=10**18 - 1, stamp_age_s=0.01) == "replayed"  # older
    _, out = run(g, t, 0.05)
    assert np.all(out[-1] > 0)  # only the one fresh command moved it
    assert g.rejected == {"stale_stamp": 2, "future_stamp": 1, "replayed": 2}


def test_a_stall_never_gives_more_than_one_nominal_tick_of_motion() -> None:
    """After 0.5 s without a tick the clamp allowed 0.4-0.75 rad in one step; now one tick's worth."""
    g = started(max_dt_s=DT)
    t, _ = run(g, 0.0, 5.0, np.full(7, 1.0))  # tracking, at rest on the target
    g.command(np.full(7, -1.0), t + 0.5)
    before = g.applied_rad.copy()  # type: ignore[union-attr]
    after = g.step(t + 0.5, 0.5)  # the loop stalled for 0.5 s
    assert np.all(np.abs(after - before) <= V_MAX * DT + 1e-12), np.abs(after - before)


def test_a_non_finite_measurement_is_never_used_as_a_target() -> None:
    nan = np.full(7, np.nan)
    g = JointGuard(limits(), GuardConfig())
    with pytest.raises(ValueError, match="not finite"):
        g.start(nan)  # nowhere to start from: refused, nothing applied
    assert g.applied_rad is None
    g = started(np.full(7, 0.2))
    g.estop(nan)  # a stop while the arm reports garbage: hold the last applied target
    assert g.mode == "estopped" and np.array_equal(g.step(1.0, DT), np.full(7, 0.2))
    with pytest.raises(ValueError, match="not finite"):
        g.release(nan)
    assert g.mode == "estopped" and np.array_equal(g.step(1.1, DT), np.full(7, 0.2))
    assert g.rejected["measured_not_finite"] == 2


def test_limits_shrink_by_a_margin_but_never_past_the_middle() -> None:
    lim = JointLimits(np.array([0.0, -1.0]), np.array([0.01, 1.0]), np.ones(2)).shrunk(0.02)
    assert np.allclose(lim.lower_rad, [0.005, -0.98]) and np.allclose(lim.upper_rad, [0.005, 0.98])


# ---------------------------------------------------------------------------- touch
def test_fsr_counts_scale_force_saturate_and_read_zero_untouched() -> None:
    fsr = FsrModel(FsrParams(counts_per_newton=400.0))
    force = np.zeros(30)
    force[[0, 7, 29]] = [1.0, 2.5, 50.0]
    counts = fsr.counts(force, 0.01)
    assert counts.dtype == np.uint16 and counts[0] == 400 and counts[7] == 1000 and counts[29] == 4095
    assert counts.sum() == 400 + 1000 + 4095


def test_fsr_bias_drift_and_noise_are_seeded_and_calibratable() -> None:
    params = FsrParams(bias_counts_max=80.0, drift_counts_per_sqrt_s=2.0, noise_counts=3.0, seed=7)
    a, b = FsrModel(params), FsrModel(params)
    ra = np.array([a.counts(np.zeros(30), 0.01) for _ in range(200)], dtype=float)
    rb = np.array([b.counts(np.zeros(30), 0.01) for _ in range(200)], dtype=float)
    assert np.array_equal(ra, rb)  # the seed decides everything
    zero = ra[:50].mean(axis=0)
    assert zero.max() > 20 and ra.std(axis=0).mean() > 1.0  # a real offset and real noise
    pressed = a.counts(np.full(30, 2.0), 0.01).astype(float) - zero  # the calibration removes the offset
    assert np.all(np.abs(pressed - 800) < 40)


# ---------------------------------------------------------------------------- hand protocol
def test_position_command_bytes_scale_checksum_and_round_trip() -> None:
    payload = proto.encode_position_command(np.array([30.0, 45.0, 60.0, 90.0, 15.0, -100.0]))
    assert payload[:2] == bytes([0x50, 0x10]) and len(payload) == 15
    assert sum(payload) & 0xFF == 0
    assert int.from_bytes(payload[2:4], "little", signed=True) == round(30 * 32767 / 150)
    _, _, q = proto.decode_position_command(payload)
    assert np.allclose(q, [30, 45, 60, 90, 15, -100], atol=150 / 32767)
    with pytest.raises(proto.AbilityProtocolError, match="checksum"):
        proto.decode_position_command(payload[:-1] + bytes([(payload[-1] + 1) & 0xFF]))
    with pytest.raises(proto.AbilityProtocolError):
        proto.encode_position_command(np.array([0, 0, 0, 0, 0, np.nan]))


def test_byte_stuffing_escapes_delimiter_and_escape_bytes() -> None:
    payload = bytes([0x50, 0x7E, 0x01, 0x7D, 0x5E])
    wire = proto.stuff(payload)
    assert wire == bytes([0x7E, 0x50, 0x7D, 0x5E, 0x01, 0x7D, 0x5D, 0x5E, 0x7E])
    deframer = proto.Unstuffer()
    frames = [f for b in wire + wire for f in deframer.feed(bytes([b]))]  # byte by byte
    assert frames == [payload, payload]


def test_reply_packs_30_twelve_bit_fsr_values_two_per_three_bytes() -> None:
    fsr = np.array([0, 4095, 1, 2048, *range(100, 2700, 100)], dtype=np.uint16)
    reply = proto.HandReply(np.array([10.0, 20, 30, 40, 50, -60]), np.full(6, 0.25), fsr, 1)
    payload = proto.encode_reply(reply)
    assert len(payload) == proto.REPLY_LEN == 72
    assert proto.pack_fsr(fsr)[:3] == bytes([0x00, 0xF0, 0xFF])  # (0, 4095)
    back = proto.decode_reply(payload)
    assert np.array_equal(back.fsr_counts, fsr) and back.status == 1
    assert np.allclose(back.q_deg, reply.q_deg, atol=0.01) and np.allclose(back.current_a, 0.25, atol=0.002)
    with pytest.raises(proto.AbilityProtocolError):
        proto.decode_reply(payload[:-2])
