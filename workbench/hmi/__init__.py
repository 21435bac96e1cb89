"""The patient's visual indicator (HMI) served as a web page.

The deployment runtime publishes the session state to an :class:`HmiServer`; any browser on
the same network (tablet, headset) opens the page and sees the indicator ``v`` in
``{-2, -1, 0, 1, 2}`` (press heel hard, heel, rest, toes, press toes hard), the target and
actual pedal angle, and the session status, pushed live over Server-Sent Events.

See ``docs/hmi.md`` for the page, the event stream and the ``workbench hmi`` command.
"""

from workbench.hmi.server import STATE_KEYS, STATUSES, HmiServer, validate_state

__all__ = ["HmiServer", "STATE_KEYS", "STATUSES", "validate_state"]
