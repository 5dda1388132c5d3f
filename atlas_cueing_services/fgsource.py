"""The FlightGear source stage (``source.kind: flightgear``): FGNetFDM v24 datagrams on
UDP ``source.udp_listen`` -> ``atlas/<id>/vehicle/state``, one state per packet.

Time: FGNetFDM has no simulation clock. ``cur_time``/``warp`` are whole seconds of wall
clock (FlightGear) or a constant (standalone JSBSim sends 1234567890), which cannot time
a 60 Hz frame; so ``t_s`` is the receive time on this machine's monotonic clock, from the
stage's start. A silent sim publishes nothing: cueing's stale handling takes over, as
for any source. A datagram that is not a v24 packet is counted (``decode_errors``),
logged at a bounded rate (the first few, then every thousandth) and dropped.
"""

from __future__ import annotations

import socket
import time

from atlas_cueing.fgfdm import FDMDecodeError, decode, to_state
from atlas_cueing.vehicle_sources import Sample

from .source import SourceStage

#: Ask the kernel for this much receive buffer (capped by net.core.rmem_max): a sim not
#: in real time sends its frames in a burst.
RCVBUF_BYTES = 4 * 1024 * 1024


def parse_hostport(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def bind_udp(text: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        s.bind(parse_hostport(text))
    except OSError:
        s.close()
        raise
    return s


class FlightGearStage(SourceStage):
    name = "source"

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.sock = bind_udp(self.cfg.source.udp_listen)
        self.sock.settimeout(0.1)
        self.t0 = time.monotonic()
        self.packets = 0
        self.rejected: dict[str, int] = {}

    def handle(self, buf: bytes, t_rx: float) -> bool:
        """One datagram: published if it is a packet, else counted and dropped."""
        self.packets += 1
        try:
            st = to_state(decode(buf))
        except FDMDecodeError as err:
            self.rejected[err.kind] = self.rejected.get(err.kind, 0) + 1
            self.error("decode_errors", f"FGNetFDM datagram dropped: {err}")
            return False
        self.publish(Sample(t=t_rx - self.t0, f_B=st.f_B, w_B=st.w_B, q_NB=st.q_NB))
        return True

    def extra_status(self) -> dict:
        return {"kind": "flightgear", "seq": self.seq, "udp_listen": self.cfg.source.udp_listen,
                "packets": self.packets, "rejected": dict(self.rejected)}

    def run(self) -> None:
        self.log.info("FGNetFDM v24 on udp %s", self.cfg.source.udp_listen)
        while not self.stop_event.is_set():
            try:
                buf = self.sock.recv(2048)
            except TimeoutError:
                buf = None
            if buf is not None:
                self.handle(buf, time.monotonic())
            self.maybe_publish_status()

    def close(self) -> None:
        self.sock.close()
        super().close()
