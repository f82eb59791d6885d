"""The MAVLink bridge: a proxy between an offboard controller and an autopilot that filters setpoints.

Two threads, one per direction:

* **offboard → autopilot** (:meth:`Bridge._offboard_loop`): every message is
  written to the autopilot as it arrived, in arrival order, except the setpoints
  (:mod:`rta_mavlink.setpoints`). A setpoint is decided at once, in this thread
  (so nothing that came after it overtakes it): parsed into NED, turned into the
  desired acceleration of the multirotor scenario, decided by the RTA service
  (:mod:`rta_mavlink.decider`), and replaced by the safe setpoint when the
  service moved it. The same thread keeps the autopilot's stream going at
  ``rate`` Hz when the offboard side is slower (the latest setpoint decided
  again against the latest state) and streams the **hold** when it must.
* **autopilot → offboard** (:meth:`Bridge._autopilot_loop`): every message is
  written to the offboard side as it arrived; ``LOCAL_POSITION_NED``,
  ``ATTITUDE``, ``HEARTBEAT`` and ``HOME_POSITION`` also update the vehicle
  state (:mod:`rta_mavlink.vehicle_state`), and each new state is published to
  the service.

The multirotor model the decisions use (``rta_service.zoo.multirotor``): the
autopilot tracks a velocity setpoint with ``a = k_v (v_sp − v)`` within the
acceleration bounds. So a velocity setpoint's desired acceleration is
``clip(k_v (v_sp − v))``; when the service returns ``a_safe`` instead, the safe
velocity setpoint is ``v + a_safe / k_v`` (which the autopilot's tracking turns
into ``a_safe``). An acceleration setpoint is filtered as it is. A position
setpoint asks for the velocity ``position_gain · (p_target − p)`` (at most
``speed``) and is always **replaced by the filtered velocity toward it** (never
forwarded as it is: the autopilot's own position controller would fly it at its
own speed, not the velocity the service decided). Commands and mode changes
pass only as :mod:`rta_mavlink.commands` allows (refused: ``COMMAND_ACK`` DENIED).

Fail-safes (each a *hold*: zero-velocity ``SET_POSITION_TARGET_LOCAL_NED``
streamed at ``rate`` Hz, and a ``STATUSTEXT``): no decision within
``deadline`` (``service_silent``, CRITICAL), an unusable decision
(``bad_reply``), stale state (``stale_state``: no ``LOCAL_POSITION_NED`` within
``state_timeout``), the offboard stream stopped (``offboard_lost``: no setpoint
within ``offboard_timeout``), a refused setpoint (its reason: non-finite, out of
range, wrong frame, another motion command, addressed to another system, …). The hold stream runs while the vehicle is armed (or its
arming is unknown) and stops when a fresh valid setpoint is decided again. A
``STATUSTEXT`` goes to both sides when an intervention starts and ends and at
every change into or out of a fallback or hold.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from rta_mavlink import commands as C
from rta_mavlink import setpoints as S
from rta_mavlink.decider import NoDecision
from rta_mavlink.mavlink_io import Link, LinkSpec, mavlink
from rta_mavlink.vehicle_state import VehicleState

log = logging.getLogger("rta_mavlink")

SEVERITY = {"critical": mavlink.MAV_SEVERITY_CRITICAL, "warning": mavlink.MAV_SEVERITY_WARNING,
            "notice": mavlink.MAV_SEVERITY_NOTICE, "info": mavlink.MAV_SEVERITY_INFO}
STATUSTEXT_LEN = 50
# |u - u_des| up to which the service "passed" the setpoint: the library's own intervention threshold
# (rta_service.filters.fail_safe.INTERVENTION_EPS; not imported: that module loads JAX, the bridge does not)
PASS_TOLERANCE = 1e-6


@dataclass(frozen=True)
class BridgeOptions:
    """Everything a bridge runs with (built from the command line by ``bridge_cli``, or directly)."""

    offboard: LinkSpec
    autopilot: LinkSpec
    agent: str = "uav1"
    service: str = "rta"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_mode: str = "peer"
    lease_ms: int = 1000
    k_v: float = 2.0  # the scenario's velocity-tracking gain [1/s]
    rate: float = 50.0  # decisions (and hold setpoints) per second at least, while engaged [Hz]
    deadline: float = 0.1  # a decision later than this is none: hold [s]
    offboard_timeout: float = 0.5  # no setpoint for this long: hold [s]
    state_timeout: float = 0.2  # no LOCAL_POSITION_NED for this long: hold [s]
    position_gain: float = 1.0  # a position setpoint's velocity toward its target per metre [1/s]
    speed: float = 5.0  # the most a position setpoint's velocity asks for [m/s]
    limits: S.Limits = S.Limits()
    component: int = 191  # the bridge's component id in its STATUSTEXTs (MAV_COMP_ID_ONBOARD_COMPUTER)
    ready_timeout: float = 30.0
    zenoh_config: str | None = None  # a Zenoh json5 file as the session's base (user/password, TLS; docs/deploy.md)
    filter_setpoints: bool = True  # False: a plain proxy (the latency benchmark's baseline), nothing decided
    pass_estimates: bool = False  # opt-in: offboard VIO/mocap/GPS estimates pass (rta_mavlink.commands.ESTIMATE_TYPES)
    scenario_options: dict = field(default_factory=dict)  # the service's [scenario] options (fence, keep-outs)


class Counters:
    """What the bridge did (the demo and the tests read it)."""

    def __init__(self):
        self.forwarded = collections.Counter()  # per direction
        self.setpoints = 0
        self.decisions = 0
        self.passed = 0
        self.interventions = 0  # decisions the service moved
        self.replaced = 0  # safe setpoints sent instead of the original
        self.holds = 0  # hold setpoints sent
        self.refused = collections.Counter()  # per reason
        self.fallbacks = collections.Counter()  # the service's own fallbacks, per kind
        self.hold_reasons = collections.Counter()
        self.statustexts: list[tuple[int, str]] = []
        self.latency_us: collections.deque = collections.deque(maxlen=100_000)  # setpoint in -> out, this process
        self.service_us: collections.deque = collections.deque(maxlen=100_000)  # of which inside the service


class Bridge:
    """The proxy; ``decider`` is a :class:`~rta_mavlink.decider.ServiceDecider` (or None with
    ``filter_setpoints=False``); ``path_check(p0, p1)`` returns None when the segment lies in the static
    safe set, else why not (the take-off check of :mod:`rta_mavlink.commands`; None: every take-off is refused)."""

    def __init__(self, options: BridgeOptions, decider=None,
                 path_check: Callable[[np.ndarray, np.ndarray], str | None] | None = None):
        if options.filter_setpoints and decider is None:
            raise ValueError("a filtering bridge needs a decider (the RTA service)")
        self.options = options
        self.decider = decider
        self.path_check = path_check
        self.period = 1.0 / float(options.rate)
        self.state = VehicleState(options.state_timeout)
        self.counters = Counters()
        self.offboard = Link(options.offboard)
        try:
            self.autopilot = Link(options.autopilot)
        except Exception:
            self.offboard.close()
            raise
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._latest: S.Setpoint | None = None  # the last valid setpoint and when it came
        self._latest_at = -math.inf
        self._engaged = False  # a setpoint has arrived: from now on the autopilot's stream is ours to keep
        self._hold_reason: str | None = None  # holding, and why
        self._intervening = False
        self._fallback: str | None = None
        self._intervention_len = 0
        self._last_out = -math.inf
        self._service_ok = True
        self._last_target = (1, 1)  # before the autopilot's first heartbeat: whom the offboard side addressed
        self._last_source = (255, 190)  # the hold's (system, component): the offboard controller's, once seen
        self._text_seq = 0
        self._text_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Bridge":
        for target, name in ((self._offboard_loop, "offboard"), (self._autopilot_loop, "autopilot")):
            t = threading.Thread(target=self._guard, args=(target, name), name=f"rta-mavlink-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _guard(self, loop, name):
        try:
            loop()
        except Exception:  # noqa: BLE001 - a dead direction must be loud; the other side then sees silence
            log.exception("the %s reader stopped", name)
            self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5)
        if self._engaged and self.options.filter_setpoints:
            # the vehicle would otherwise fly its last safe velocity setpoint until its own offboard timeout
            # (PX4 0.5 s, ArduPilot 3 s): decided for one period, it is not known to be safe for longer
            try:
                self._hold("bridge_stopped", "bridge stopping")
            except Exception:  # noqa: BLE001 - a closed link at exit; the autopilot's own timeout remains
                log.warning("the stop hold could not be sent", exc_info=True)
        self.offboard.close()
        self.autopilot.close()
        if self.decider is not None:
            self.decider.close()

    @property
    def running(self) -> bool:
        return not self._stop.is_set() and all(t.is_alive() for t in self._threads)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ autopilot -> offboard
    def _autopilot_loop(self):
        while not self._stop.is_set():
            msg = self.autopilot.recv(0.1)
            if msg is None:
                continue
            if self.offboard.forward(msg):
                self.counters.forwarded["autopilot->offboard"] += 1
            if self.state.observe(msg) and self.decider is not None:
                x, _ = self.state.latest()
                try:
                    self.decider.publish_state(x)
                except Exception:  # noqa: BLE001 - a lost state publish shows as stale at the service
                    log.debug("state publish failed", exc_info=True)

    # ------------------------------------------------------------------ offboard -> autopilot
    def _offboard_loop(self):
        next_tick = time.monotonic() + self.period
        while not self._stop.is_set():
            msg = self.offboard.recv(max(0.0, next_tick - time.monotonic()))
            if msg is not None:
                self._dispatch(msg)
            now = time.monotonic()
            if now >= next_tick:
                self._tick(now)
                next_tick = now + self.period

    def _dispatch(self, msg) -> None:
        """One offboard message: a filtered setpoint is decided, a policed command checked, any other
        forwarded (the one place this rule lives: bench/bridge_profile.py's experiment calls it too)."""
        if self.options.filter_setpoints and msg.get_type() in S.FILTERED_TYPES:
            self._on_setpoint(msg, time.perf_counter())
        elif self.options.filter_setpoints and C.policed(msg.get_type()):
            self._on_command(msg)
        elif self.autopilot.forward(msg):
            self.counters.forwarded["offboard->autopilot"] += 1

    def _on_setpoint(self, msg, t_in: float):
        self.counters.setpoints += 1
        self._engaged = True
        self._last_source = (msg.get_srcSystem(), msg.get_srcComponent())
        target = getattr(msg, "target_system", 0)  # MANUAL_CONTROL, refused below, has none
        if target:
            self._last_target = (target, getattr(msg, "target_component", 0) or 1)
        x = self.state.fresh_state()
        try:
            # decided against this vehicle's state: another system's (or a broadcast to several) would fly unchecked
            msg = S.addressed(msg, self.state.system, self.state.foreign > 0)
            sp = S.parse(msg, x[:3] if x is not None else np.zeros(3), self.state.fresh_yaw(), self.state.home,
                         self.options.limits)
        except Exception as exc:  # noqa: BLE001 - a refusal, or a message the parser could not read: never forwarded
            reason = exc.reason if isinstance(exc, S.SetpointRefused) else "unreadable"
            if reason == "unreadable":
                log.exception("a %s the bridge could not read: refused", msg.get_type())
            self.counters.refused[reason] += 1
            self._latest = None  # the previous setpoint is not to be kept alive by fill-ins either
            self._hold(reason, f"refused {reason}")
            return
        self._latest, self._latest_at = sp, time.monotonic()
        self._decide(sp, t_in)

    def _on_command(self, msg):
        """A command (or mode change) forwarded only if the policy passes it (rta_mavlink.commands); refused:
        COMMAND_ACK DENIED to the sender, a STATUSTEXT, nothing to the autopilot."""
        hb = self.state.heartbeat
        try:
            vehicle = C.Vehicle(self.state.system, hb.autopilot if hb is not None else None, self.state.foreign > 0,
                                None if (x := self.state.fresh_state()) is None else x[:3], self.state.home,
                                self.path_check, int(self.options.scenario_options.get("n_vehicles", 1)),
                                hb.custom_mode if hb is not None else None)
            C.check(msg, vehicle, self.options.pass_estimates)
        except Exception as exc:  # noqa: BLE001 - a refusal, or one the policy could not judge: not forwarded
            reason = exc.reason if isinstance(exc, C.CommandRefused) else "unreadable"
            if reason == "unreadable":
                log.exception("a %s the command policy could not judge: refused", msg.get_type())
            self.counters.refused[reason] += 1
            what = msg.get_type()
            if what in C.COMMAND_TYPES:
                what = C.command_name(getattr(msg, "command", -1))
            self._text("warning", f"RTA refused {what.removeprefix('MAV_CMD_')}: {reason}")
            reply = C.denied_reply(msg)  # COMMAND_ACK / MISSION_ACK denied, so the sender knows
            if reply is not None:
                sysid, compid = self._target()
                self.offboard.send_message(reply, sysid, compid, self._text_seq)
            return
        if self.autopilot.forward(msg):
            self.counters.forwarded["offboard->autopilot"] += 1

    def _tick(self, now: float):
        """Keep the autopilot's stream: the latest setpoint decided again, or the hold."""
        if not self._engaged or now - self._last_out < 0.9 * self.period:
            return
        hb = self.state.heartbeat
        if hb is not None and not hb.armed and self._latest is None:
            return  # disarmed and nothing to fly: the hold stream has done its job
        if self._latest is None:
            self._hold(self._hold_reason or "offboard_lost", "holding")
        elif now - self._latest_at > self.options.offboard_timeout:
            self._latest = None
            self._hold("offboard_lost", "offboard stream lost")
        else:
            self._decide(self._latest, time.perf_counter())

    # ------------------------------------------------------------------ decisions
    def _desired(self, sp: S.Setpoint, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """The desired acceleration, and whether the original may be forwarded if the service passes it."""
        o, v = self.options, x[3:]
        lo, hi = self.decider.lower, self.decider.upper
        if sp.kind == S.ACCELERATION:
            return sp.vector, True
        if sp.kind == S.VELOCITY:
            return np.clip(o.k_v * (sp.vector - v), lo, hi), True
        toward = o.position_gain * (sp.vector - x[:3])
        norm = float(np.linalg.norm(toward))
        if norm > o.speed:
            toward *= o.speed / norm
        # never forwarded as it is: the autopilot's own position controller would fly it at its own speed and
        # gain (PX4 MPC_XY_VEL_MAX 12 m/s), not the velocity the service decided; the filtered velocity goes
        return np.clip(o.k_v * (toward - v), lo, hi), False

    def _decide(self, sp: S.Setpoint, t_in: float):
        x = self.state.fresh_state()
        if x is None:
            self._hold("stale_state", "no fresh LOCAL_POSITION_NED")
            return
        u_des, forwardable = self._desired(sp, x)
        wait = self.options.deadline if self._service_ok and self.decider.alive else min(self.options.deadline, 0.5 * self.period)
        try:
            reply = self.decider.decide(u_des, self.period, wait)
        except NoDecision as exc:
            self._service_ok = False
            self._hold(exc.reason, "RTA service silent" if exc.reason == "service_silent" else "RTA reply unusable")
            return
        if not self._service_ok:
            self._service_ok = True
        self.counters.decisions += 1
        self.counters.service_us.append(reply.latency_us)
        self._note_fallback(reply.fallback if reply.fallback is not None or reply.status == "ok" else reply.status)
        self._note_intervention(bool(reply.intervening), reply.active)
        # the original goes out only when the service passed exactly it: a fallback, a status other than
        # ok, or a command that differs is sent as the safe message (whatever `intervening` says)
        passed = (forwardable and not reply.intervening and reply.fallback is None and reply.status == "ok"
                  and np.linalg.norm(np.asarray(reply.u, np.float64) - np.asarray(u_des, np.float64)) <= PASS_TOLERANCE)
        out_ok = self.autopilot.forward(sp.msg) if passed else False
        if passed and out_ok:
            self.counters.passed += 1
        else:  # also when the original could not be forwarded (e.g. a MAVLink 1 frame onto a signed link)
            u = reply.u
            if sp.kind == S.ACCELERATION:
                out = S.safe_message(sp, S.ACCELERATION, u)
            else:
                out = S.safe_message(sp, S.VELOCITY, x[3:] + u / self.options.k_v)
            hdr = sp.msg.get_header()
            out_ok = self.autopilot.send_message(out, hdr.srcSystem, hdr.srcComponent, hdr.seq)
            self.counters.replaced += 1
        if out_ok:
            self._last_out = time.monotonic()
            self.counters.latency_us.append((time.perf_counter() - t_in) * 1e6)
        if self._hold_reason is not None:
            self._text("info", f"RTA: hold ended ({self._hold_reason})")
            self._hold_reason = None

    def _hold(self, reason: str, text: str):
        """Send one hold setpoint; a STATUSTEXT when the hold (or its reason) is new."""
        if self._hold_reason != reason:
            severity = "critical" if reason == "service_silent" else "warning"
            self._text(severity, f"RTA hold: {text}")
            self._hold_reason = reason
            self._note_intervention(False, ())
        sysid, compid = self._target()
        seq = self._latest.msg.get_header().seq if self._latest is not None else 0
        src = self._last_source
        msg = S.hold_message(sysid, compid, int(time.monotonic() * 1e3))
        if self.autopilot.send_message(msg, src[0], src[1], seq):
            self.counters.holds += 1
            self.counters.hold_reasons[reason] += 1
            self._last_out = time.monotonic()

    def _target(self) -> tuple[int, int]:
        """The autopilot's (system, component): its heartbeat's, else what the offboard side addressed."""
        if self.state.heartbeat is not None:
            return self.state.target()
        return self._last_target

    # ------------------------------------------------------------------ STATUSTEXT
    def _note_intervention(self, intervening: bool, active) -> None:
        if intervening and not self._intervening:
            rows = ", ".join(active) if active else "fallback"
            self._text("notice", f"RTA intervening: {rows}")
            self._intervention_len = 0
        elif not intervening and self._intervening:
            self._text("info", f"RTA intervention ended ({self._intervention_len} setpoints)")
        if intervening:
            self.counters.interventions += 1
            self._intervention_len += 1
        self._intervening = intervening

    def _note_fallback(self, fallback: str | None) -> None:
        if fallback is not None:
            self.counters.fallbacks[fallback] += 1
        if fallback != self._fallback:
            if fallback is not None:
                self._text("warning", f"RTA fallback: {fallback}")
            else:
                self._text("info", f"RTA fallback ended ({self._fallback})")
            self._fallback = fallback

    def _text(self, severity: str, text: str) -> None:
        """A STATUSTEXT to both sides (as the vehicle's system, the bridge's component)."""
        self.counters.statustexts.append((SEVERITY[severity], text))
        log.info("%s: %s", severity, text)
        body = text.encode("utf-8")[:STATUSTEXT_LEN]
        msg = mavlink.MAVLink_statustext_message(SEVERITY[severity], body, 0, 0)
        sysid, _ = self._target()
        with self._text_lock:
            self._text_seq = (self._text_seq + 1) & 0xFF
            seq = self._text_seq
        for link in (self.offboard, self.autopilot):
            link.send_message(msg, sysid, self.options.component, seq)
