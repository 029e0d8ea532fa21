"""The UR backend without a robot: ur-rtde itself (its RTDE, script and dashboard clients) against a
fake controller that speaks those protocols on loopback and does with the registers what the
uploaded control script does. Each test has its own loopback address (UR's ports are fixed)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("rtde_control", reason="ur-rtde (the `ur` extra) is not installed on this platform")

from bunny_services.robot_driver.drivers.base import DriverError
from bunny_services.robot_driver.drivers.fake_ur import FakeURProcess
from bunny_services.robot_driver.drivers.ur import URArm
from bunny_services.robot_driver.safety import JointLimits

HOME_RAD = np.array([-0.1, -1.64, 1.99, -0.36, 1.47, 0.0])
LIMITS = JointLimits(np.full(6, -2 * np.pi), np.array([2 * np.pi] * 5 + [0.5]), np.full(6, 1.0))
_hosts = itertools.count(1)


def _host() -> str:
    return f"127.{os.getpid() % 200 + 20}.{next(_hosts)}.1"


@pytest.fixture
def ur() -> Iterator[tuple[FakeURProcess, URArm]]:
    fake = FakeURProcess(_host(), q0_rad=HOME_RAD, unlock_delay_s=0.3).start()
    arm = URArm(fake.host, LIMITS)
    try:
        arm.connect()
        yield fake, arm
    finally:
        arm.disconnect()
        fake.stop()


def _until(cond, timeout_s: float = 2.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_connecting_uploads_ur_rtdes_control_script_after_the_remote_control_check(ur) -> None:  # type: ignore[no-untyped-def]
    fake, arm = ur
    snap = fake.snapshot()
    assert snap["scripts"] == 1 and snap["program_running"]
    assert "is in remote control" in snap["dashboard_log"]
    np.testing.assert_allclose(arm.read()[0], HOME_RAD)


def test_servoj_streams_towards_the_target_never_faster_than_the_speed_cap(ur) -> None:  # type: ignore[no-untyped-def]
    fake, arm = ur
    n0, t0 = arm.servo_commands, time.monotonic()
    arm.send(HOME_RAD + 0.3)
    time.sleep(0.1)
    q = fake.snapshot()["q_rad"]
    elapsed_s = time.monotonic() - t0
    assert 0.0 < (q - HOME_RAD)[0] <= 1.0 * elapsed_s + 0.002  # the test's 1 rad/s cap (+ one 2 ms step)
    assert arm.servo_commands > n0
    assert _until(lambda: np.allclose(fake.snapshot()["q_rad"], HOME_RAD + 0.3, atol=1e-3))
    assert _until(lambda: np.allclose(arm.read()[0], HOME_RAD + 0.3, atol=1e-3))  # RTDE's 500 Hz reports follow


def test_targets_are_clipped_to_the_joint_range_and_nan_never_reaches_the_controller(ur) -> None:  # type: ignore[no-untyped-def]
    fake, arm = ur
    arm.send(np.append(HOME_RAD[:5], 3.0))  # wrist_3 beyond this test's 0.5 rad upper limit
    assert arm.clamped == 1
    assert _until(lambda: abs(fake.snapshot()["q_rad"][5] - 0.5) < 1e-3)
    before = fake.snapshot()["servo_target_rad"].copy()
    arm.send(np.full(6, np.nan))
    time.sleep(0.05)
    assert arm.errors == 1
    np.testing.assert_allclose(fake.snapshot()["servo_target_rad"], before)
    assert fake.snapshot()["bad_packets"] == 0


def test_a_protective_stop_holds_the_arm_until_release_which_resumes_from_where_it_stands(ur) -> None:  # type: ignore[no-untyped-def]
    fake, arm = ur
    arm.send(HOME_RAD + 0.2)
    time.sleep(0.05)
    fake.protective_stop()  # the controller's own: a collision
    assert _until(lambda: arm.protective_stopped)
    assert arm.protective_stops == 1
    stopped_at = fake.snapshot()["q_rad"]
    sent = arm.servo_commands
    time.sleep(0.05)
    assert arm.servo_commands == sent  # nothing is sent while stopped
    with pytest.raises(DriverError, match="5s after occurrence"):  # UR refuses an unlock within 5 s
        arm.release()
    time.sleep(0.3)
    arm.release()
    snap = fake.snapshot()
    assert not snap["protective_stopped"] and snap["program_running"] and snap["scripts"] == 2
    assert not arm.protective_stopped
    np.testing.assert_allclose(arm.read()[0], stopped_at)  # holds, no jump to the old target
    time.sleep(0.05)
    np.testing.assert_allclose(fake.snapshot()["q_rad"], stopped_at, atol=1e-9)
    arm.send(HOME_RAD)
    assert _until(lambda: np.allclose(fake.snapshot()["q_rad"], HOME_RAD, atol=1e-3))


def test_the_services_e_stop_is_a_protective_stop_on_the_controller(ur) -> None:  # type: ignore[no-untyped-def]
    fake, arm = ur
    arm.stop()
    assert _until(lambda: fake.snapshot()["protective_stopped"])
    assert _until(lambda: arm.protective_stopped)
    time.sleep(0.3)
    arm.release()
    assert fake.snapshot()["program_running"]


def test_an_unreachable_or_protective_stopped_controller_is_a_clear_driver_error() -> None:
    with pytest.raises(DriverError, match="Could not connect"):
        URArm(_host(), LIMITS).connect()
    with FakeURProcess(_host(), q0_rad=HOME_RAD) as fake:
        fake.protective_stop()
        with pytest.raises(DriverError, match="protective-stopped"):
            URArm(fake.host, LIMITS).connect()
