"""Review: paths that failed open, each proven on real pymavlink endpoints (free loopback UDP ports) and fixed.

The bridge runs in-process with :func:`SilentService` as its decider: a service that never answers (every
decision is ``service_silent``, as a dead service's is). With it nothing the offboard side sends may reach the
autopilot except the bridge's own hold; anything else that arrives there was forwarded unchecked.
"""

from __future__ import annotations

import contextlib
import time

import jax.numpy as jnp
import numpy as np
import pytest

from mavlink_bridge_procs import Peer, ScriptedDecider, free_udp_port
from rta_mavlink.bridge import Bridge, BridgeOptions
from rta_mavlink.decider import NoDecision
from rta_mavlink.mavlink_io import LinkSpec, mavlink
from rta_mavlink import setpoints as S


def _silent(asked, u_des):
    raise NoDecision("service_silent", "the service is silent")


def SilentService() -> ScriptedDecider:
    """A decider whose service never answers: what a dead or partitioned service looks like to the bridge."""
    return ScriptedDecider(_silent, bound=3.0, alive=False)


@contextlib.contextmanager
def bridged(decider):
    """offboard Peer (245) -> in-process bridge deciding with ``decider`` -> autopilot Peer (system 1, a point
    mass); yields (offboard, autopilot, bridge) once the vehicle's heartbeat came through the bridge."""
    p_off, p_ap = free_udp_port(), free_udp_port()
    autopilot = Peer(f"udpout:127.0.0.1:{p_ap}", 1, 1, vehicle=True, x0=(-10.0, 10.0, -5.0, 0.0, 0.0, 0.0))
    offboard = Peer(f"udpin:127.0.0.1:{p_off}", 245, 190)
    opts = BridgeOptions(offboard=LinkSpec("offboard", f"udpout:127.0.0.1:{p_off}"),
                         autopilot=LinkSpec("autopilot", f"udpin:127.0.0.1:{p_ap}"), agent="uav1")
    br = Bridge(opts, decider=decider).start()
    try:
        offboard.wait_for(lambda m: m.get_type() == "HEARTBEAT")  # the vehicle's, through the bridge
        yield offboard, autopilot, br
    finally:
        br.stop()
        offboard.close()
        autopilot.close()


@pytest.fixture()
def rig():
    with bridged(SilentService()) as r:
        yield r


def _not_holds(msgs):
    """Messages on the autopilot side other than the bridge's hold and STATUSTEXTs."""
    out = []
    for m in msgs:
        if m.get_type() == "STATUSTEXT":
            continue
        if m.get_type() == S.LOCAL_TYPE and m.type_mask == S.HOLD_MASK and (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0):
            continue
        out.append(m)
    return out


CONTROL_MESSAGES = {
    # full thrust, a 90° roll: PX4 and ArduPilot fly this in OFFBOARD / GUIDED
    "SET_ATTITUDE_TARGET": lambda: mavlink.MAVLink_set_attitude_target_message(
        0, 1, 1, 0b00000111, [0.7071, 0.7071, 0.0, 0.0], 0.0, 0.0, 0.0, 1.0),
    "SET_ACTUATOR_CONTROL_TARGET": lambda: mavlink.MAVLink_set_actuator_control_target_message(
        0, 0, 1, 1, [1.0] * 8),
    "MANUAL_CONTROL": lambda: mavlink.MAVLink_manual_control_message(1, 1000, 1000, 1000, 0, 0),
    "RC_CHANNELS_OVERRIDE": lambda: mavlink.MAVLink_rc_channels_override_message(1, 1, *([2000] * 8)),
}


@pytest.mark.parametrize("kind", sorted(CONTROL_MESSAGES))
def test_other_control_messages_are_never_forwarded_unchecked(rig, kind):
    """Defect: only SET_POSITION_TARGET_* was filtered; an attitude/thrust, actuator, stick or RC-override
    command went to the autopilot unchecked (the bridge's filter bypassed by another message type)."""
    offboard, autopilot, br = rig
    since = time.monotonic()
    for _ in range(5):
        offboard.send(CONTROL_MESSAGES[kind]())
        time.sleep(0.02)
    time.sleep(0.3)
    arrived = [m for m in autopilot.messages(since=since) if m.get_type() == kind]
    assert arrived == [], f"{kind} reached the autopilot unchecked"
    assert br.counters.refused["unfiltered_control"] == 5
    holds = [m for m in autopilot.messages(S.LOCAL_TYPE, since=since) if m.type_mask == S.HOLD_MASK]
    assert holds and all((m.vx, m.vy, m.vz, m.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for m in holds)
    assert any("refused unfiltered_control" in t for _, t in br.counters.statustexts)


def test_a_second_system_on_the_autopilot_link_is_not_this_vehicle(rig):
    """Defect: LOCAL_POSITION_NED and HEARTBEAT from any system were taken as the vehicle's: another vehicle
    (or a spoofer) on the autopilot link replaced the state the filter decided with, and the hold's target."""
    offboard, autopilot, br = rig
    p_ap = int(br.options.autopilot.url.rsplit(":", 1)[1])
    other = Peer(f"udpout:127.0.0.1:{p_ap}", 2, 1, vehicle=True, x0=(500.0, 500.0, -50.0, 9.0, 9.0, 0.0))
    try:
        time.sleep(1.2)  # the other system's heartbeat and ~60 of its states reach the bridge
        for _ in range(20):
            x = br.state.fresh_state()
            assert x is not None and abs(x[0] - (-10.0)) < 5.0 and abs(x[1] - 10.0) < 5.0, x
            assert br.state.heartbeat.sysid == 1 and br.state.system == 1
            time.sleep(0.02)
        assert br.state.foreign >= 50
    finally:
        other.close()


def test_a_setpoint_for_another_system_is_refused_before_any_decision(rig):
    """Defect: a setpoint addressed to system 2 was decided against system 1's state and, when the service
    passed it, forwarded byte for byte onto the autopilot link, where system 2 flies it unchecked."""
    offboard, autopilot, br = rig
    time.sleep(0.2)  # the vehicle's heartbeat and states have pinned system 1
    assert br.state.heartbeat is not None and br.state.heartbeat.sysid == 1
    asked = br.decider.asked
    since = time.monotonic()
    for _ in range(5):
        offboard.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 4.0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.02)
    time.sleep(0.3)
    assert br.counters.refused["wrong_target"] == 5
    assert br.decider.asked == asked, "the service was asked to decide another vehicle's setpoint"
    assert [m for m in autopilot.messages(S.LOCAL_TYPE, since=since) if m.target_system == 2] == []
    assert _not_holds(autopilot.messages(since=since)) == []


# ---------------------------------------------------------------------------------------------- FMU placement
def _oscillator_that_computes_its_start(tmp_path):
    """The third-party Acme oscillator (FMI 2.0), as a vendor's variant whose initialisation sets its own
    start (pos = 1, vel = 0) over the start values written before it: every call still says OK."""
    import pathlib
    import shutil

    from rta_service.fmu import build_fmu

    src = pathlib.Path(__file__).resolve().parent / "thirdparty_fmus"
    work = tmp_path / "src"
    shutil.copytree(src, work)
    c = work / "acme_oscillator" / "oscillator.c"
    text = c.read_text()
    old = "    o->mode = MODE_STEP;\n"
    assert old in text
    c.write_text(text.replace(old, "    o->pos = 1.0; o->vel = 0.0;  /* its own initial state */\n" + old))
    return build_fmu(tmp_path / "out", model=str(work / "acme_oscillator"), fmi_version="2.0")


def test_an_fmu_that_does_not_start_where_placed_is_a_failure_not_a_rollout(tmp_path):
    """Defect: the propagator placed x0 through the state's start values and trusted the FMU's OK: an FMU
    that initialises elsewhere rolled out from its own state, every step ok (a trajectory of another start)."""
    from rta_service.fmu import FMUPlacementError, FMUPropagator

    path = _oscillator_that_computes_its_start(tmp_path)
    prop = FMUPropagator(path)  # no x0: nothing to check yet
    try:
        x0 = np.array([-0.3, 0.2])
        x1 = prop.step(x0, np.zeros(1), 0.05)
        assert prop.last_ok is False and np.all(np.isnan(x1)), (prop.last_ok, x1)
        assert "do not place the state" in prop.last_error
        with pytest.raises(FMUPlacementError, match="do not place the state"):
            prop.reset(x0)
    finally:
        prop.close()
    with pytest.raises(FMUPlacementError, match=r"x0 = \[-0.3, 0.2\]"):
        FMUPropagator(path, x0=[-0.3, 0.2])


def _oscillator_with_start_parameters(tmp_path):
    """The Acme oscillator (FMI 2.0) with the tunable parameters ``pos0``, ``vel0`` a vendor adds for the
    start values: written in Step Mode they are taken (status OK) and change nothing of the running state."""
    import pathlib
    import shutil

    from rta_service.fmu import build_fmu

    work = tmp_path / "src"
    shutil.copytree(pathlib.Path(__file__).resolve().parent / "thirdparty_fmus", work)
    model = work / "acme_oscillator"
    md = model / "modelDescription.xml"
    text = md.read_text()
    old = "  </ModelVariables>"
    extra = "".join(f'    <ScalarVariable name="{n}" valueReference="{vr}" causality="parameter" variability="tunable">'
                    f'<Real start="0"/></ScalarVariable>\n' for n, vr in (("pos0", 12), ("vel0", 13)))
    md.write_text(text.replace(old, extra + old))
    c = model / "oscillator.c"
    text = c.read_text()
    c.write_text(text.replace("    if (vr == VR_FORCE) { o->force = v; return 0; }\n",
                              "    if (vr == VR_FORCE) { o->force = v; return 0; }\n"
                              "    if (vr == 12 || vr == 13) return 0; /* start values: used by nothing */\n")
                 .replace("    case VR_TIME: *v = o->time; return 0;\n",
                          "    case VR_TIME: *v = o->time; return 0;\n    case 12: case 13: *v = 0.0; return 0;\n"))
    return build_fmu(tmp_path / "out", model=str(model), fmi_version="2.0")


def test_a_live_setter_the_fmu_ignores_is_a_failure_not_a_rollout(tmp_path):
    """Defect: the live setters (here the ``<state>0`` tunable parameters the naming rule finds) were
    written and trusted to re-seed the state: an FMU that takes them without moving rolled out from its
    live state instead of x0, every step ok."""
    from rta_service.fmu import FMUPropagator

    prop = FMUPropagator(_oscillator_with_start_parameters(tmp_path))
    try:
        assert prop.state_setting == "live" and prop.mode == "rewind"
        x1 = prop.step(np.array([-0.3, 0.2]), np.zeros(1), 0.05)
        assert prop.last_ok is False and np.all(np.isnan(x1)), (prop.last_ok, x1)
        assert "do not place the state" in prop.last_error and "pos0, vel0" in prop.last_error
        traj = prop.rollout(np.array([-0.3, 0.2]), lambda x, c, p: (jnp.zeros(1), c), None, 3, 0.05)
        assert traj.ok is False and np.all(np.isnan(traj.xs[1:])), traj.xs
    finally:
        prop.close()


# ---------------------------------------------------------------------------------------------- the service's word
def _fallback_that_says_not_intervening(asked, u_des):
    from rta_service.service.client import FilterReply

    return FilterReply(seq=asked, u=np.asarray([-1.0, 0.0, 0.0]), intervening=False, active=(), values={},
                       status="fail_safe", fallback="backup", latency_us=10.0, raw={})


def BackupService() -> ScriptedDecider:
    """A service whose reply says `intervening: false` but is a fallback with another command (a foreign or
    buggy service; the library's own never says so): the bridge must send the command, not the original."""
    return ScriptedDecider(_fallback_that_says_not_intervening, bound=3.0)


def test_the_original_setpoint_goes_out_only_when_the_service_passed_exactly_it():
    from rta_mavlink.bridge import PASS_TOLERANCE
    from rta_service.filters.fail_safe import INTERVENTION_EPS

    assert PASS_TOLERANCE == INTERVENTION_EPS
    with bridged(BackupService()) as (offboard, autopilot, br):
        time.sleep(0.2)
        since = time.monotonic()
        for _ in range(5):  # a velocity setpoint: 4 m/s north
            offboard.send(mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 4.0, 0, 0, 0, 0, 0, 0, 0))
            time.sleep(0.02)
        time.sleep(0.3)
        out = [m for m in autopilot.messages(S.LOCAL_TYPE, since=since) if m.type_mask != S.HOLD_MASK]
        assert out, "nothing reached the autopilot"
        assert all(m.vx != 4.0 for m in out), "the original setpoint went out although the service fell back"
        assert br.counters.passed == 0 and br.counters.replaced >= 5
