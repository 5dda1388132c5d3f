"""The stages' decisions, without I/O: controllers that take messages and time as
arguments and return the messages to send.

No zenoh, no threads, no clock of their own: ``now`` [s] is a monotonic time given by the
caller (a service adapter, or a unit test's fake clock), ``wall_ns`` the CLOCK_REALTIME
stamp to put in a header. The service adapters in ``atlas_cueing_services`` own the
sessions, subscriptions and timers and do nothing else.
"""

from .cueing_controller import CueingController
from .drive_controller import DriveController
from .streams import StreamFollower, TokenBucket

__all__ = ["CueingController", "DriveController", "StreamFollower", "TokenBucket"]
