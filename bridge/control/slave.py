"""The slave side: stiffness estimation, the mode switch of Sec. III, and the commands.

Adaptive scheme (Sec. III, Fig. 4 and 5):
  FREE          position control: x_sd = the (delayed) master position. On contact
                (f_e > f_sn) the segment estimator starts at (x_s,0, f_e,0).
  HOLD_CONTACT  entered when the first stiffness is computed: the robot holds its position
                until the master's force command reaches the measured force (f_sd >= f_e).
  FORCE         force control along the normal (`AdaptiveForceController`), tangential
                axes follow the master; every closed segment sends a new k_j.
  HOLD_RELEASE  entered when f_e <= f_sn: hold until the master's position command has come
                back to the slave (x_sd >= x_s - reach_tol), then FREE.
  Four additions the paper does not cover:
  - While the master's watchdog scales its force (m2s `scale` < 1: the slave was silent to
    it for longer than the master renders its model through, and the force command ramps
    to zero and back; or the device's forces are off), the slave in FORCE follows the
    scaled command down (never a force the handle does not render) but no lower than a
    touch (`TOUCH_F_SN`): it stays on the object, lightly, instead of retracting off
    it (a retracted slave coming back is a push of several newtons and a fall of the hand,
    tests/sim/test_outages.py), and its force comes back with the scale, without a step. A low
    f_e is not a release while the scale is below 1, and for `REGAIN_NS` after it is back
    at 1 only a command below f_sn releases.
  - In HOLD_RELEASE, a master that goes on deeper by `REPRESS_M` than at the release is
    pressing on: FREE, and the contact is found again.
    Without these two, one stall of either side, or a light first touch, released the
    contact; the master dropped its model while the operator still pressed, and the slave
    held until the handle came back above the object (the operator fell through).
  - In HOLD_CONTACT, if the operator withdraws above the held position before ever pressing
    hard enough, the slave returns to FREE.
  - A new master incarnation (a restarted master, or on an unkeyed pair any session that
    paired after the old master's silence) starts the slave as from a fresh start: nothing
    of the old master's contact carries over (no model, no force control); a slave that
    was in contact holds where it is until the new master's position has come back to the
    robot (HOLD_RELEASE), then moves freely and finds the contact again, so its force
    follows a master only once that master's own model is built. Without this a session
    that paired after a 150 ms cut took over force control at once and pressed at the
    force limit.
  - After leaving a contact, a new one is looked for only once f_e has fallen below f_sn / 2
    (hysteresis), so a tool still touching the object at release does not start a second,
    phantom contact from the unloading; or once it has risen by f_sn above its lowest value
    since the release, so a tool left resting on the object detects the next press.

Previous MMT and direct reflection: the slave always tracks the delayed master position;
contact (f_e > f_sn, left at f_e < f_sn / 2) starts an RLS estimate whose value is sent
k_rate_hz times a second with the contact position x_c.

The estimators (the segments, their anchor at contact, the previous MMT's RLS and the
force controller's gain RLS) take a period's (x_s, f_e) only when both are new
measurements (`step`'s `fresh`); control and contact detection use every reading. A sensor
or robot whose stream runs slower than the control loop, or stalls for a few periods,
repeats its last reading while the other moves on: an old force with a new position pulls
the estimates down, a new force with an old position (a segment closing while x_s stands
still) up. A loaded 2-core machine running the FRI and Net F/T stand-ins repeated about
half of the slave's force readings; in 6 demos each, the median k_j was 0.40-0.80 of the
object's local stiffness when every period was estimated on, 0.91-1.04 when the periods
with a repeated position or force were skipped; one demo that skipped only the repeated
forces had a k_j of 22 kN/m (the object's is about 0.6 kN/m there) from a force that
changed while the position stood still.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum

from bridge.control.estimators import ForgettingRLS, segment_estimator
from bridge.control.force_control import AdaptiveForceController
from bridge.control.limits import (
    ContactForceCeiling,
    ForceCommandLimit,
    SafetyLimits,
    WorkspaceLimit,
)
from bridge.control.params import ControlParams, Scheme, along_fn, with_normal
from bridge.wire.messages import MasterToSlave, SlaveToMaster, Vec3

MAX_DT_PERIODS = 5
"""A control step longer than this many nominal periods is taken as one period."""
REPRESS_M = 0.002
"""In HOLD_RELEASE, a master position this much deeper than at the release is the operator
pressing on (the force fell below f_sn without the operator letting go: a light first
touch, a dip, an object that gave way): the slave goes back to FREE and finds the contact
again, instead of holding while the master renders nothing and the handle sinks. Well
above hand tremor (tenths of a millimetre); at the tasks' 10-20 mm/s, 0.1-0.2 s of
pressing on."""
TOUCH_F_SN = 2.0
"""While the master's scale is below 1, the slave's force command is at least this many
f_sn (or the force measured when the scale fell, if less): a touch the operator does not
feel (0.2 N with the default f_sn, within the 0.5 N the fault tests allow above the felt
force), above f_sn, so it is no release, and twenty times the sensor's noise. Following the
scaled command to zero took the robot off the object (19-33 mm) and made the resume a
press from the air."""
REGAIN_NS = 500_000_000
"""After the master's watchdog scale is back at 1, force control has this long to bring
f_e back above f_sn (it retracted from the object while the command was scaled towards
zero) before a low f_e releases the contact again; a lost object is pressed for at most
this long at the contact speed limit."""


class SlaveMode(IntEnum):
    FREE = 0
    HOLD_CONTACT = 1
    FORCE = 2
    HOLD_RELEASE = 3
    TRACK = 4
    """Previous MMT / direct: always tracking the master position."""


# The modes as module constants: the controller compares them every period, and reading an
# Enum member through its class costs about 0.1 us in CPython 3.11.
_FREE, _HOLD_CONTACT, _FORCE, _HOLD_RELEASE, _TRACK = (
    SlaveMode.FREE,
    SlaveMode.HOLD_CONTACT,
    SlaveMode.FORCE,
    SlaveMode.HOLD_RELEASE,
    SlaveMode.TRACK,
)


class SlaveController:
    """One slave control period per `step`: measured position and force in, position
    command out. After `step`, `mode`, `k`, `segment`, `episode` and `contact` describe the
    state that `message` sends to the master."""

    def __init__(
        self,
        params: ControlParams,
        dt: float,
        boot: int = 0,
        force_servo: Callable[[float, Vec3], float] | None = None,
    ) -> None:
        self.force_servo = force_servo
        """An exact force servo for the FORCE mode: (f_sd, commanded position) -> the
        normal coordinate at which the object pushes with f_sd. Replaces the force
        controller (`self.fc`) with the paper's Sec. VI virtual slave, f_e = f_sd (the
        simulator's ideal slave; None: the force controller of Sec. V)."""
        self.f_limit: ForceCommandLimit | None = None
        """With `set_limits`: the force command the slave acts on is bounded in level and
        rate, and restarts from the measured force (None: the paper's law unguarded, as the
        simulator runs it by default)."""
        self.workspace: WorkspaceLimit | None = None
        """With `set_limits`: the position command is kept in a box and under a speed."""
        self.ceiling: ContactForceCeiling | None = None
        """With `set_limits`: above the force limit, measured, no command goes deeper."""
        self.p = params
        self.boot = boot
        self.n = params.normal
        self._along = along_fn(self.n)
        self.dt = dt
        self.adaptive = params.scheme is Scheme.ADAPTIVE
        self.mode = _FREE if self.adaptive else _TRACK
        self.seg = segment_estimator(params.f_sn, params.k_min, params.k_max, params.segment_anchor)
        # the previous MMT's model estimator: its own forgetting, prior and start (Sec. V
        # gives only the start, 0.2 N/mm); the force controller's below keeps rls_lambda, k0
        self.rls = ForgettingRLS(
            params.mmt_k0,
            params.mmt_rls_lambda,
            p0=params.mmt_rls_p0,
            k_min=params.k_min,
            k_max=params.k_max,
        )
        self.fc = AdaptiveForceController(
            params.k_f,
            ForgettingRLS(params.k0, params.rls_lambda, k_min=params.k_min, k_max=params.k_max),
        )
        self.k_period_ns = int(round(1e9 / params.k_rate_hz))
        self.next_k_ns = 0
        self.k = 0.0
        self.segment = 0
        self.episode = 0
        self.contact = False
        self.armed = True
        self.f_rest = math.inf
        self.x_contact = 0.0
        self.x_hold: Vec3 | None = None
        self.x_sd_release = -math.inf
        """The master's position (along the normal) when the last contact was released."""
        self.p_cmd: Vec3 | None = None
        self.p_s: Vec3 = (0.0, 0.0, 0.0)
        self.f_e = 0.0
        self.fresh = True
        """Whether the last `step`'s p_s and f_e were both new measurements."""
        self.master: MasterToSlave | None = None
        self.t_last_ns: int | None = None
        self._resume = False
        self.regain_until_ns = -1
        """Until then a low f_e in FORCE releases only with a low command (`REGAIN_NS`)."""
        self.touch: float | None = None
        """In FORCE while the master's scale is below 1: the least force command (N), the
        touch that keeps the contact (`TOUCH_F_SN`); None otherwise."""
        self.seq = 0
        self.rejected_stale = 0
        self.new_masters = 0
        """Times another master incarnation than the last one was taken (a fresh start)."""

    def _receive(self, msg: MasterToSlave | None) -> bool:
        """Take `msg` unless it is stale; True when it is another master incarnation's."""
        if msg is None:
            return False
        old = self.master
        if old is not None and msg.boot == old.boot and msg.seq <= old.seq:
            self.rejected_stale += 1
            return False
        self.master = msg
        return old is not None and msg.boot != old.boot

    def _fresh_start(self, p_s: Vec3) -> None:
        """Another master incarnation: forget the old master's contact (see the module's
        docstring). In contact, hold here until the new master comes back to the robot."""
        self.new_masters += 1
        was_touching = self.mode in (_HOLD_CONTACT, _FORCE, _HOLD_RELEASE) or self.contact
        self.seg.stop()
        self.rls.reset()
        self.fc.rls.reset()
        self.k = 0.0
        self.segment = 0
        self.contact = False
        self.touch = None
        self.regain_until_ns = -1
        self._resume = False
        if self.adaptive and was_touching:
            self._leave_contact(_HOLD_RELEASE)
            self.x_hold = p_s
            self.x_sd_release = -math.inf  # the new master's depth is no re-press

    def set_limits(self, limits: SafetyLimits, p_s: Vec3) -> None:
        """Guard this slave with receive-side limits (`bridge.control.limits`), starting
        from the robot's measured position `p_s`."""
        self.f_limit = limits.force_command_limit()
        self.workspace = limits.workspace_limit()
        self.workspace.reset(p_s)
        self.ceiling = limits.contact_force_ceiling(self.n)
        # in contact, force control presses at most this fast (it releases at full speed)
        self.fc.v_press = min(self.fc.v_max, limits.v_contact)

    def limit_counts(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        if self.f_limit is not None:
            out["force"] = self.f_limit.counts()
        if self.workspace is not None:
            out["workspace"] = self.workspace.counts()
        if self.ceiling is not None:
            out["contact_force"] = self.ceiling.counts()
        return out

    def _start_force(self, x_s: float, f_e: float, f_md: float) -> None:
        """Force control starts (or resumes) where the robot is; guarded, its command
        starts from the measured force and rises at the limited rate."""
        if self.f_limit is not None:
            self.f_limit.reset(f_e)
            self.fc.start(x_s, self.f_limit.f_cmd)
        else:
            self.fc.start(x_s, f_md)

    def step(
        self,
        t_ns: int,
        p_s: Vec3,
        f_e: float,
        msg: MasterToSlave | None,
        fresh: bool = True,
    ) -> Vec3:
        """Inputs: time, robot position, measured normal force f_e, the latest master
        message (or None), and whether p_s and f_e are both new measurements (False: one
        of them is its device's previous reading again; the control uses them, the
        estimators skip them). Returns the position command for the robot."""
        dt = self.dt if self.t_last_ns is None else (t_ns - self.t_last_ns) * 1e-9
        if not 0.0 < dt <= MAX_DT_PERIODS * self.dt:
            # a late or repeated tick: one nominal period, so a stall is never integrated
            # into a single large step of the position command
            if self.f_limit is not None and self.t_last_ns is not None and dt > 0.0:
                self._resume = True  # this slave stalled: resume from the measured state
                if self.workspace is not None:
                    self.workspace.reset(p_s)
            dt = self.dt
        self.t_last_ns = t_ns
        another = self._receive(msg)
        self.p_s, self.f_e = p_s, f_e
        self.fresh = fresh
        x_s = self._along(p_s)
        master = self.master
        if another:
            self._fresh_start(p_s)
        if self._resume:
            self._resume = False
            if self.mode is _FORCE and master is not None:
                self._start_force(x_s, f_e, master.f_md)
        if master is None:  # nothing commanded yet: stay where we are
            if self.p_cmd is None:
                self.p_cmd = p_s
            return self.p_cmd
        if self.adaptive:
            cmd = self._adaptive(t_ns, dt, p_s, x_s, f_e, master)
        else:
            cmd = self._track(t_ns, x_s, f_e, master)
        if self.ceiling is not None:
            cmd = self.ceiling.step(cmd, p_s, f_e)
        if self.workspace is not None:
            cmd = self.workspace.step(cmd, dt)
        self.p_cmd = cmd
        return cmd

    def _adaptive(
        self, t_ns: int, dt: float, p_s: Vec3, x_s: float, f_e: float, master: MasterToSlave
    ) -> Vec3:
        p = self.p
        mode = self.mode
        x_sd = self._along(master.x_m)
        if mode is _FREE:
            if not self.armed:
                # a tool left resting on the object never unloads below f_sn / 2: a rise
                # of f_sn above the lowest force since the release is a new press, which
                # must be felt at the master (without this the slave tracked the master
                # into the object with nothing rendered: 1000 N on a 2 N/mm^2 object)
                self.f_rest = min(self.f_rest, f_e)
                self.armed = f_e < 0.5 * p.f_sn or f_e > self.f_rest + p.f_sn
            elif not self.seg.active:
                if f_e > p.f_sn and self.fresh:  # the segments' anchor: a real sample
                    self.seg.start(x_s, f_e)
                    self.x_contact = x_s
                    self.episode += 1
                    self.segment = 0
            elif f_e < 0.5 * p.f_sn:
                self.seg.stop()  # lost the contact before a stiffness was computed
            else:
                if self._segment_step(x_s, f_e):
                    self.mode = _HOLD_CONTACT
                    self.x_hold = p_s
                    self.fc.rls.reset()
                    self.contact = True
                    return p_s
            return master.x_m
        if mode is _HOLD_CONTACT:
            self._segment_step(x_s, f_e)
            if master.rendering and master.f_md >= f_e:
                self.mode = _FORCE
                self._start_force(x_s, f_e, master.f_md)
            elif x_sd >= x_s + p.reach_tol:  # operator withdrew without pressing
                self._leave_contact(_FREE)
                return master.x_m
            else:
                assert self.x_hold is not None  # set on entering HOLD_CONTACT
                return self.x_hold
        if self.mode is _FORCE:
            self._segment_step(x_s, f_e)
            f_cmd = master.f_md
            if master.scale < 1.0:
                # the master ramps its force for a silent slave (or its device's forces are
                # off): follow the scaled command down, never pressing harder than the
                # handle renders, but keep touching the object (`touch`), so that the
                # contact, the model and the robot's place outlive the ramp; by feedback
                # alone (the ramp fed forward took the robot off the object)
                self.regain_until_ns = t_ns + REGAIN_NS
                if self.touch is None:
                    self.touch = min(TOUCH_F_SN * p.f_sn, f_e)
                if f_cmd < self.touch:
                    f_cmd = self.touch
            else:
                self.touch = None
                if f_e <= p.f_sn and (t_ns >= self.regain_until_ns or master.f_md <= p.f_sn):
                    self._leave_contact(_HOLD_RELEASE)
                    self.x_hold = p_s
                    self.x_sd_release = x_sd
                    return p_s
            f_sd = f_cmd if self.f_limit is None else self.f_limit.step(f_cmd, dt)
            servo = self.force_servo
            if servo is None:
                x_n = self.fc.step(
                    dt, f_sd, f_e, x_s, self.x_contact, self.fresh, self.touch is None
                )
            else:
                x_n = servo(f_sd, master.x_m)
            return with_normal(self.n, master.x_m, x_n)
        # HOLD_RELEASE
        if x_sd >= x_s - p.reach_tol or x_sd < self.x_sd_release - REPRESS_M:
            self.mode = _FREE
            return master.x_m
        assert self.x_hold is not None  # set on entering HOLD_RELEASE
        return self.x_hold

    def _segment_step(self, x_s: float, f_e: float) -> bool:
        """The segments' estimate of this period (a new measurement only: `fresh`); True
        when a segment closed with a new stiffness."""
        k = self.seg.step(x_s, f_e) if self.fresh else None
        if k is None:
            return False
        self._new_k(k)
        return True

    def _new_k(self, k: float) -> None:
        self.k = k
        self.segment += 1

    def _leave_contact(self, mode: SlaveMode) -> None:
        self.mode = mode
        self.seg.stop()
        self.contact = False
        self.armed = False
        self.f_rest = math.inf
        self.regain_until_ns = -1  # a ramp of this contact says nothing about the next
        self.touch = None

    def _track(self, t_ns: int, x_s: float, f_e: float, master: MasterToSlave) -> Vec3:
        p = self.p
        if not self.contact:
            if f_e > p.f_sn:
                self.contact = True
                self.episode += 1
                self.segment = 0
                self.x_contact = x_s
                self.rls.reset()
                self.next_k_ns = t_ns
        elif f_e < 0.5 * p.f_sn:
            self.contact = False
        if self.contact:
            if self.fresh:
                self.k = self.rls.step(self.x_contact - x_s, f_e)
            if t_ns >= self.next_k_ns:
                self.segment += 1
                self.next_k_ns += self.k_period_ns
        return master.x_m

    def observe(self, t_ns: int, p_s: Vec3, f_e: float) -> None:
        """Update the reported position and force without controlling (the service holds
        the robot while the master is silent). The next `step` then starts from here: its
        time step is measured from now, and force control restarts at the held position
        (it must not integrate the silence into one step)."""
        self.p_s, self.f_e = p_s, f_e
        self.t_last_ns = t_ns
        self._resume = True
        if self.workspace is not None:
            self.workspace.reset(p_s)

    def message(self, t_ns: int) -> SlaveToMaster:
        """The s2m message for the state after the last `step`."""
        self.seq += 1
        return SlaveToMaster(
            self.seq,
            t_ns,
            self.k,
            self.segment,
            self.episode,
            self.contact,
            self.x_contact,
            self.f_e,
            self.p_s,
            int(self.mode),
            self.boot,
        )
