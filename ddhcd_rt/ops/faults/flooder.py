"""A foreign node that floods a bus (the ``flood`` and ``gain-flood`` faults): a process of
its own, started ahead by the fault runner, that waits for a line on stdin, then sends one
frame id at a rate for a time and prints how many frames it sent.

    python -m ddhcd_rt.ops.faults.flooder BUS ID HZ SECONDS RANDOM SEED
"""

from __future__ import annotations

import contextlib
import random
import subprocess
import sys
import time

import can

from ddhcd_rt.wire.bus import open_bus


def start_flooder(bus: str, frame_id: int, hz: float, seconds: float, random_data: bool,
                  seed: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-P", "-m", "ddhcd_rt.ops.faults.flooder", bus,
                             str(frame_id), str(hz), str(seconds), "1" if random_data else "0",
                             str(seed)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)


def main(argv: list[str]) -> None:
    spec, fid, hz, secs, rand, seed = argv
    rng = random.Random(int(seed))
    n, period = 0, 1.0 / float(hz)
    frames = [can.Message(arbitration_id=int(fid), is_extended_id=False,
                          data=rng.randbytes(8) if rand == "1" else bytes(8))
              for _ in range(512)]
    with open_bus(spec) as bus:
        send, items = bus.send, list(frames)
        mc = getattr(bus, "_multicast", None)
        if mc is not None:  # udp_multicast: each datagram packed once, then sent as it is
            from can.interfaces.udp_multicast.utils import pack_message

            send, items = mc.send, [pack_message(m) for m in frames]
        sys.stdin.readline()  # go
        t0 = time.monotonic()
        t_end, nxt = t0 + float(secs), t0
        while (now := time.monotonic()) < t_end:
            if now < nxt:
                time.sleep(min(nxt - now, 1e-3))
                continue
            burst = min(64, int((now - nxt) / period) + 1)
            nxt = max(nxt + burst * period, now - 0.01)  # behind by 10 ms: no catch-up
            for _ in range(burst):
                with contextlib.suppress(can.CanError, OSError):
                    send(items[n % len(items)])
                    n += 1
    print(n, flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
