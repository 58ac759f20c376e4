"""How far ahead a message's stamp may lie: the rule that keeps one forged stamp from capturing a clock.

A service whose clock follows `state/plant` (the reference source, the controller, the safety
monitor, the run's supervisor) would be captured by one state stamped in the far future: every
genuine state after it looks "older". So a state is judged before it moves anything
(`state_rejection`): on the sim clock it may lie at most `horizon_s` ahead of the newest state
already accepted (consecutive states are one control tick, 5 ms, apart), on the wall clock at
most `horizon_s` ahead of this machine's clock (the skew allowed between the plant's clock and
ours). Pure: the standard library only.
"""

from __future__ import annotations

#: Default bound (s) on how far a state's stamp may lie ahead: of the last accepted state
#: (sim clock) or of this machine's clock (wall clock: the skew allowed).
STATE_HORIZON_S = 0.25


def state_rejection(stamp_ns: int, last_ns: int | None, clock: str, now_ns: int, horizon_s: float) -> str | None:
    """Why a `state/plant` stamped stamp_ns (ns) must not drive a clock, or None if it may.

    clock "sim": reject if more than horizon_s (s) after last_ns, the newest accepted state's
    stamp (None: nothing accepted yet, anything goes; the first state sets path time 0).
    clock "wall": reject if more than horizon_s after now_ns, this machine's time (ns).
    Older stamps are not rejected here: what an older stamp means is the caller's to say.
    """
    h = int(round(horizon_s * 1e9))
    if clock == "wall":
        if stamp_ns > now_ns + h:
            return (f"state stamped {stamp_ns / 1e9:.3f} s is more than {horizon_s:g} s ahead of the wall clock "
                    f"({now_ns / 1e9:.3f} s)")
        return None
    if last_ns is not None and stamp_ns > last_ns + h:
        return (f"state stamped {stamp_ns / 1e9:.3f} s is more than {horizon_s:g} s ahead of the last accepted "
                f"state ({last_ns / 1e9:.3f} s, sim clock)")
    return None
