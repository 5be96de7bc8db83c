"""Where the microseconds of one KUKA-style call go, layer by layer (a diagnostic).

    PYTHONPATH=. python benchmarks/layers.py [--calls N] [--placement split|shared|os]

Each row adds one layer to the row above it, every row making the same exchange
(``802,1,1`` -> ``802,8101``, a new connection per call) against the minimal server of
``benchmarks/servers.py``:

1. ``raw socket``: the baseline client of ``run.py``;
2. ``+ codec, LineBuffer``: the same socket calls inline, plus ``WireCodec`` encode and
   decode and a ``LineBuffer`` (plus the two ``settimeout`` calls the deadline needs);
3. ``+ Transport``: ``Transport.exchange`` without flags (``Channel``, connect path);
4. ``+ $FLAG mirror``: the same with the alive and receive flags, as the Client has;
5. ``+ Client.request``: the Client layer (argument checks, ``Exchange`` record);
6. ``+ KRL``: ``KrlSession.MSR_Measure_Feature`` (status instead of exceptions).

Rows run in rotation (100 calls each, 30 rounds) so drift falls on all of them; the
figures are medians over rounds of the client thread's CPU time per call and of the
wall time per call.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run  # the sibling script (found through the path set above)

ARGS = {"RobotID": 1, "Index_Num": 1}
ROUTINE = "MSR_Measure_Feature"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=100, help="calls per row per round")
    parser.add_argument("--rounds", type=int, default=30, help="rounds (default 30)")
    parser.add_argument("--placement", choices=("split", "shared", "os"), default="split")
    args = parser.parse_args(argv)
    if not 1 <= args.calls <= 100_000 or not 1 <= args.rounds <= 1000:
        parser.error("--calls must be 1..100000 and --rounds 1..1000")

    from mmkuka._transport import Flags, Transport
    from mmkuka.protocol._framing import LineBuffer
    from mmkuka.protocol.codec import default_codec

    server_cpus, placement = run.place(args.placement)
    codec = default_codec()
    with run.Server("minimal", cpus=server_cpus) as server, contextlib.ExitStack() as stack:
        address = server.address

        def inline() -> None:
            data = codec.encode_request(ROUTINE, ARGS)
            deadline = time.monotonic() + run.TIME_OUT
            buffer = LineBuffer()
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                sock.settimeout(deadline - time.monotonic())
                sock.connect(address)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(deadline - time.monotonic())
                sock.sendall(data)
                record = None
                for _ in range(64):  # bounded; one recv is the rule on loopback
                    sock.settimeout(deadline - time.monotonic())
                    buffer.feed(sock.recv(65536))
                    record = buffer.next_record()
                    if record is not None:
                        break
            finally:
                sock.close()
            if record is None or codec.decode_reply(record, ROUTINE).status != 8101:
                raise run.BenchError(f"inline client got {record!r}")

        def through(transport: Transport) -> run.Call:
            def call() -> None:
                data = codec.encode_request(ROUTINE, ARGS)
                record = transport.exchange(data, time.monotonic() + run.TIME_OUT)
                if codec.decode_reply(record, ROUTINE).status != 8101:
                    raise run.BenchError(f"transport got {record!r}")

            return call

        session = stack.enter_context(run.krl_session(address, False))
        request = session.client.request

        def client_request() -> None:
            if request(ROUTINE, ARGS).status != 8101:
                raise run.BenchError("Client.request did not get 8101")

        rows: dict[str, run.Call] = {
            "raw socket": run.raw_per_command(address),
            "+ codec, LineBuffer": inline,
            "+ Transport": through(Transport(*address)),
            "+ $FLAG mirror": through(
                Transport(
                    *address, flags=Flags(), alive_flag=run.ALIVE_FLAG, recv_flag=run.RECV_FLAG
                )
            ),
            "+ Client.request": client_request,
            "+ KRL": run.krl_call(session),
        }
        cpu: dict[str, list[float]] = {name: [] for name in rows}
        wall: dict[str, list[float]] = {name: [] for name in rows}
        for call in rows.values():  # warm-up
            for _ in range(20):
                call()
        for _ in range(args.rounds):
            for name, call in rows.items():
                cpu_start, wall_start = time.thread_time_ns(), time.perf_counter_ns()
                for _ in range(args.calls):
                    call()
                cpu[name].append((time.thread_time_ns() - cpu_start) / args.calls / 1000)
                wall[name].append((time.perf_counter_ns() - wall_start) / args.calls / 1000)
    print(f"per-command call, {placement}; medians over {args.rounds} rounds of {args.calls}")
    print(f"| {'layer':20s} | client CPU µs/call | step | wall µs/call | step |")
    print(f"|{'-' * 22}|{'-' * 20}|{'-' * 6}|{'-' * 14}|{'-' * 6}|")
    previous: tuple[float, float] | None = None
    for name in rows:
        c, w = statistics.median(cpu[name]), statistics.median(wall[name])
        dc = f"{c - previous[0]:+.0f}" if previous else ""
        dw = f"{w - previous[1]:+.0f}" if previous else ""
        print(f"| {name:20s} | {c:18.1f} | {dc:>4s} | {w:12.1f} | {dw:>4s} |")
        previous = (c, w)
    return 0


if __name__ == "__main__":
    sys.exit(main())
