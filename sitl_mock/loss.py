"""``--loss``: which packets a seeded lossy link drops, decided by what each packet is.

Each packet is dropped with probability ``--loss``, independently, in each direction. The draw
is a keyed hash (BLAKE2b, keyed by the seed and the direction) of what the packet is and which
copy of it this is, not the next number of one random stream: with a stream, the heartbeats
(sent by wall time), the ground's heartbeats and its retries moved every later draw, so which
setpoint or report a lockstep flight lost, and what it then flew, changed with the machine's
load. What a packet is:

- its message id and fields, without those stamped from the ground station's clock or counting
  its sends (its ``time_boot_ms``/``time_usec``, a TIMESYNC's ``ts1``, a PING's ``seq``, and
  their echoes in the vehicle's answers, ``SYSTEM_TIME.time_unix_usec``);
- the vehicle time it is about: its own stamp when it carries one on the vehicle clock (the
  vehicle's reports; a lockstep setpoint naming its step), else the vehicle time at which it
  is sent or handled (a heartbeat, a command and its ACK, a PING);
- the vehicle's boot (``--reboot-at-s`` starts a new one).

The n-th copy of the same packet gets the n-th draw of its own, so a copy sent again has its
own chance, and copies of other packets do not move it. In lockstep the vehicle clock is the
ground's steps, so every packet timed by it (its reports, their answers) is lost or kept alike
in every run; only packets timed by the wall clock (heartbeats, retries) fall at other times.
"""

from __future__ import annotations

import hashlib

from .autopilot import names_its_step

#: fields stamped from the ground's clock or counting its sends (a retry too), and the
#: vehicle's echoes of them: not part of what a packet is
_GROUND_STAMPED = {
    "PING": ("time_usec", "seq"),
    "TIMESYNC": ("ts1",),
    "SYSTEM_TIME": ("time_unix_usec",),
}
#: a message's own stamp: on the vehicle clock in what the vehicle sends, on the ground's in
#: what it receives (but a lockstep setpoint naming its step)
_STAMPS = ("time_boot_ms", "time_usec")
#: packets whose copies are counted, per generation: a packet not seen for a whole generation
#: starts its count again (retries come within a few hundred packets)
GENERATION = 8192


class LossDraw:
    """One direction's drops: ``drops(msg, vehicle_us, boot)`` is True for a lost packet."""

    def __init__(self, loss: float, seed: int, direction: str):
        self.loss = loss
        self._hash_key = f"sitl-mock loss {direction} {seed}".encode()[:64]
        self.vehicle_side = direction == "tx"
        self._plans: dict[type, tuple[tuple[str, ...], bool]] = {}
        self._copies: dict[bytes, int] = {}
        self._older: dict[bytes, int] = {}

    def _plan(self, msg) -> tuple[tuple[str, ...], bool]:
        """(the fields that say what ``msg`` is, whether it carries a vehicle-clock stamp)."""
        cls = type(msg)
        plan = self._plans.get(cls)
        if plan is None:
            skip = set(_GROUND_STAMPED.get(msg.get_type(), ()))
            stamped = False
            for name in _STAMPS:
                if name in msg._fieldnames and name not in skip:
                    if self.vehicle_side:
                        stamped = True
                    else:
                        skip.add(name)
            plan = self._plans[cls] = (tuple(f for f in msg._fieldnames if f not in skip), stamped)
        return plan

    def drops(self, msg, vehicle_us: int, boot: int = 0) -> bool:
        fields, stamped = self._plan(msg)
        values = [getattr(msg, f) for f in fields]
        if not self.vehicle_side and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            if names_its_step(msg):  # keyed by its step, not by when it came
                stamped = True
                values.append(msg.time_boot_ms)
        about = "" if stamped else vehicle_us
        what = f"{boot}|{msg.get_msgId()}|{about}|{values!r}".encode()
        ident = hashlib.blake2b(what, digest_size=16, key=self._hash_key).digest()
        copy = self._copies.get(ident)
        if copy is None:
            copy = self._older.get(ident, 0)
            if len(self._copies) >= GENERATION:
                self._older, self._copies = self._copies, {}
        self._copies[ident] = copy + 1
        draw = hashlib.blake2b(
            ident + copy.to_bytes(8, "little"), digest_size=8, key=self._hash_key
        ).digest()
        return int.from_bytes(draw, "little") < self.loss * 2.0**64
