"""A plant's handover endpoint on the bus (`plant/switch` in, `plant/handover` out, `plant/active` latched).

The twin and the motor bridge each hold one when they run with `--role active|standby` (a run with a standby
plant, `cushion run --standby`). The rules are `services.common.handover`; this class only moves messages and
proofs. Zenoh callbacks queue; the plant's loop thread calls `tick()` once per period *before* it would
publish its state, so a stand-down's answer leaves after the plant's last state (same session, same priority:
zenoh keeps their order), and a take-over's `plant/active` leaves before its first state.

Requests are obeyed only with a valid tag under the deployment key, fresh (newer than the last accepted from
their source, within `auth.HORIZON_S` of the wall clock); answers and `plant/active` are signed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import msgspec

from schemas import PlantActive, PlantHandover, PlantState, PlantSwitch
from services.common import auth
from services.common.handover import PlantRole, active_fields, handover_fields, switch_fields


class HandoverAgent:
    """One plant's side of the handovers.

    facts() -> (estop latched, the last PlantState published or None); on_stop(): stop driving (the bridge
    disarms); on_start(X, Xdot): latch the e-stop and start from this state (m, m, rad; m/s, rad/s).
    """

    def __init__(self, node, plant: str, active: bool, facts: Callable[[], tuple[bool, PlantState | None]],
                 on_stop: Callable[[], None], on_start: Callable[[tuple, tuple], None]):
        self.node, self.facts, self.on_stop, self.on_start = node, facts, on_stop, on_start
        self.role = PlantRole(plant, active)
        self.lock = threading.Lock()
        self.inbox: deque = deque(maxlen=16)
        self.fresh = auth.Freshness()
        self.refused = 0
        self.reply_pub = node.publisher("plant/handover")
        node.subscribe("plant/switch", self._on_switch)
        node.subscribe("plant/active", self._on_active)
        self._extra()

    # -- zenoh threads ------------------------------------------------------------------------
    def _on_switch(self, msg: PlantSwitch) -> None:
        if msg.plant == self.role.plant:  # addressed to the other plant: not ours to judge
            with self.lock:
                self.inbox.append(msg)

    def _on_active(self, msg: PlantActive) -> None:
        if msg.plant == self.role.plant:
            return  # our own (or one naming us: only we announce ourselves)
        if not auth.verify(self.node.auth_key, active_fields(self.node.robot, msg), msg.auth):
            self.node.reject("plant/active", f"plant/active naming {msg.plant} (epoch {msg.epoch}) not authenticated")
            return
        with self.lock:
            self.inbox.append(msg)

    # -- the plant's loop thread -----------------------------------------------------------------
    def start(self) -> None:
        """At the start of the loop: the active plant announces itself (epoch 0); a standby plant learns the
        epoch from whoever serves plant/active."""
        if self.role.active:
            self._announce("the active plant at the start of the run")
        else:
            for msg in self.node.get("plant/active", PlantActive, timeout=0.5):
                self._on_active(msg)

    def tick(self) -> bool:
        """Carry out what arrived; whether the plant publishes its state (and drives) this period."""
        with self.lock:
            items = list(self.inbox)
            self.inbox.clear()
        for msg in items:
            if isinstance(msg, PlantActive):
                if self.role.on_active(msg.plant, msg.epoch) == "stop":
                    self.on_stop()
                    self.node.event(f"the {msg.plant} is active at epoch {msg.epoch}: standing down")
                self._extra()
            else:
                self._request(msg)
        return self.role.active

    def _request(self, msg: PlantSwitch) -> None:
        why = self._proof(msg)
        estop, last = self.facts()
        Xdot = last.Xdot if last is not None else (0.0, 0.0, 0.0)
        if why is None:
            why = self.role.judge(msg.step, msg.epoch, estop=estop, Xdot=Xdot, seed_Xdot=msg.Xdot)
        if why is not None:
            self.refused += 1
            self.node.reject("plant/switch", f"{msg.step} (epoch {msg.epoch}) refused: {why}")
            self._reply(msg, False, why)
            self._extra()
            return
        action = self.role.apply(msg.step, msg.epoch)
        if action == "stop":
            self.on_stop()
            estop, last = self.facts()
            self.node.event(f"{msg.step} (epoch {msg.epoch}): stopped publishing state/plant, no torque")
            if last is None:
                self._reply(msg, True, "stood down")
            else:
                self._reply(msg, True, "stood down", last.X, last.Xdot, last.stamp_ns)
        elif action == "start":
            self.on_start(tuple(msg.X), tuple(msg.Xdot))
            self._announce(f"took over at epoch {msg.epoch}", msg.epoch)
            self.node.event(f"take_over (epoch {msg.epoch}): active from X={tuple(round(v, 4) for v in msg.X)}, "
                            "e-stop latched")
            self._reply(msg, True, "took over; the e-stop stays latched until an authenticated reset")
        elif action == "announce":
            if last is not None:  # from where it stood, under a latched e-stop, as a take-over
                self.on_start(tuple(last.X), tuple(last.Xdot))
            self._announce(f"resumed at epoch {msg.epoch}", msg.epoch)
            self.node.event(f"resume (epoch {msg.epoch}): active again")
            self._reply(msg, True, "resumed")
        else:
            self._reply(msg, True, f"epoch {msg.epoch} void here")
        self._extra()

    def _proof(self, msg: PlantSwitch) -> str | None:
        key = self.node.auth_key
        if key is None:
            return "no deployment key here (--auth-key): switch requests cannot be verified"
        if not auth.verify(key, switch_fields(self.node.robot, msg), msg.auth):
            return "not authenticated" if not msg.auth else "bad authenticator (not the run's deployment key)"
        why = self.fresh.check(msg.source, msg.stamp_ns, time.time_ns())
        if why is None:
            self.fresh.accept(msg.source, msg.stamp_ns)
        return why

    def _sign(self, fields):
        key = self.node.auth_key

        def sign(m):
            return m if key is None else msgspec.structs.replace(m, auth=auth.sign(key, fields(self.node.robot, m)))
        return sign

    def _reply(self, req: PlantSwitch, ok: bool, reason: str, X=(0.0, 0.0, 0.0), Xdot=(0.0, 0.0, 0.0),
               state_ns: int = 0) -> None:
        self.reply_pub.put(PlantHandover(stamp_ns=time.time_ns(), plant=self.role.plant, step=req.step,
                                         epoch=req.epoch, request_ns=req.stamp_ns, ok=ok, reason=reason[:512],
                                         X=tuple(map(float, X)), Xdot=tuple(map(float, Xdot)), state_ns=state_ns),
                           sign=self._sign(handover_fields))

    def _announce(self, reason: str, epoch: int | None = None) -> None:
        if epoch is not None:
            self.role.epoch = epoch
        self.node.latch("plant/active", PlantActive(stamp_ns=time.time_ns(), plant=self.role.plant,
                                                    epoch=self.role.epoch, reason=reason),
                        sign=self._sign(active_fields))

    def _extra(self) -> None:
        r = self.role
        self.node.extra.update(plant_active=float(r.active), plant_epoch=float(r.epoch),
                               plant_stood_down=float(-1 if r.stood_down is None else r.stood_down),
                               plant_voided=float(r.voided), handover_refused=float(self.refused))
