"""A UDP relay that delays every datagram both ways: a radio link's latency, on loopback.

    python tools/latency_proxy.py --listen 14560 --to 14540 --delay-ms 50 [--jitter-ms 10]
    companion sim --mission M --out udpout:127.0.0.1:14560 --speedup 2     # the vehicle talks to the relay
    companion fly M --connect udpin://127.0.0.1:14540                     # the companion listens behind it

Datagrams from the vehicle (whoever sends to --listen first) go to 127.0.0.1:--to after the delay; what
comes back from there goes to the vehicle after the delay. The delay is wall time: against a sim at N x
speed it is N times as long in the vehicle's time. Order is kept (a later datagram never overtakes).
"""

from __future__ import annotations

import argparse
import asyncio
import random


class Relay(asyncio.DatagramProtocol):
    def __init__(self, to: tuple[str, int], delay_s: float, jitter_s: float):
        self.to, self.delay_s, self.jitter_s = to, delay_s, jitter_s
        self.vehicle: tuple[str, int] | None = None
        self.due = {"up": 0.0, "down": 0.0}  # the last send time each way: order is kept
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        loop = asyncio.get_running_loop()
        if addr == self.to:
            way, dest = "down", self.vehicle
        else:
            self.vehicle = self.vehicle or addr
            way, dest = "up", self.to
        if dest is None:
            return
        at = max(loop.time() + self.delay_s + random.uniform(-self.jitter_s, self.jitter_s), self.due[way])
        self.due[way] = at
        loop.call_at(at, self.transport.sendto, data, dest)


async def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--listen", type=int, required=True, help="UDP port the vehicle sends to")
    p.add_argument("--to", type=int, required=True, help="UDP port of the companion (udpin) on 127.0.0.1")
    p.add_argument("--delay-ms", type=float, default=50.0)
    p.add_argument("--jitter-ms", type=float, default=0.0)
    args = p.parse_args()
    loop = asyncio.get_running_loop()
    await loop.create_datagram_endpoint(
        lambda: Relay(("127.0.0.1", args.to), args.delay_ms / 1e3, args.jitter_ms / 1e3),
        local_addr=("127.0.0.1", args.listen))
    await asyncio.Event().wait()


if __name__ == "__main__":
    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
