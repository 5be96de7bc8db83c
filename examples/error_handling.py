"""Every status code of the interface, provoked on the emulator and explained.

A KRL routine never raises: it returns a status. The success codes (8100..8105) mean
"done"; the server's error codes (8002..8021) say what Mech-Metrics refused; -99 is
made by the robot side alone when the exchange itself failed (the server may be
down, silent, or talking nonsense). This script provokes each one, prints the
request and reply lines, the OUT values and ``session.last_error``::

    python examples/error_handling.py                               # in-process
    python examples/error_handling.py --host 127.0.0.1 --port 4000  # running server

Against a running server (``mmkuka emulator --cell teaching``) the cases that need
fault injection (8021 and -99 from a misbehaving server) are skipped: only an
in-process emulator can be told to misbehave.
"""

from __future__ import annotations

import contextlib
import socket
import sys
import textwrap
import time

from _common import example_parser, parse_args, server_from_args, show

from mmkuka import (
    MSR_SW_PROJ,
    InvalidArgument,
    KrlSession,
    MM_Init_Socket,
    MSR_End_Measure,
    MSR_Measure_Feature,
    MSR_Start_Measure,
)

# Time_Out is short here so that the "no reply" case takes 2 s, not a minute. A real
# program allows the longest measurement plus a margin (the seed uses 60 s).
TIME_OUT = 2

# What each status code tells the robot program, and what to do.
MEANING = {
    8002: "invalid parameter: a value out of range, a wrong field count or format. "
    "mmkuka refuses such arguments before sending, so from Python you meet 8002 only "
    "when the server's rules differ from the wire profile's (or from a hand-made line)",
    8003: "Mech-Metrics project not open: no such project (with no project open at "
    "all, every command but 800 answers 8003). The active project is unchanged",
    8004: "part not found: the part ID is not in the active project (also: a part "
    "name other than the configured one; 805 with an SN never measured)",
    8005: "measurement task not started: 801 is missing, or the task was ended (803) "
    "or dropped (a project switch, a new 801)",
    8006: "Mech-MSR is not open, or has no project for this feature (Index_Num)",
    8007: "Mech-MSR project run error: the feature's measurement failed (this cell "
    "configures feature 7 so). On the emulator the task stays open: retry the "
    "feature, or end the part",
    8021: "Mech-Metrics is not registered on the IPC: not something the robot "
    "program can fix; it stops and shows the status",
    -99: "robot communication error, made on the robot side, never sent by the "
    "server. OUT values are 0; session.last_error says why",
}
results: list[tuple[int, int, str]] = []  # (expected, seen, provoked by)
WRAP = textwrap.TextWrapper(88, initial_indent=" " * 23 + "=> ", subsequent_indent=" " * 26)


def expect(seen: int, expected: int, how: str) -> None:
    """Explain the status provoked by ``how`` (once per code); remember what was seen."""
    if expected not in {e for e, _, _ in results}:
        print(WRAP.fill(MEANING[expected]))
    results.append((expected, seen, how))


def send_raw(host: str, port: int, line: bytes, timeout: float = 2.0) -> bytes:
    """Send ``line`` exactly as given on a plain socket; return the reply record.

    This bypasses mmkuka's argument checks on purpose: it is what a robot program
    that builds its own lines wrongly would put on the wire.
    """
    deadline = time.monotonic() + timeout
    with socket.create_connection((host, port), timeout=timeout) as sock:
        sock.sendall(line)
        data = b""
        # One recv() is not one reply: read until the end of the record, bounded in
        # size and time.
        while b"\n" not in data and len(data) < 1024 and time.monotonic() < deadline:
            chunk = sock.recv(1024)
            if not chunk:
                break
            data += chunk
    return data.strip()


def free_port() -> int:
    """A loopback port nothing listens on (bound, then released at once)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def show_error(session: KrlSession) -> None:
    """What kind of error a -99 left behind (``show`` has printed ``last_error`` itself)."""
    error = session.last_error
    print(
        f"{'':<23}(a ConnectionError: {isinstance(error, ConnectionError)}, "
        f"a TimeoutError: {isinstance(error, TimeoutError)})"
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(example_parser(__doc__), argv)

    with contextlib.ExitStack() as stack:
        host, port, emulator = server_from_args(stack, args)  # emulator None: --host/--port
        session = MM_Init_Socket("XML_Kuka_MSR", 20, 30, TIME_OUT, host=host, port=port)
        stack.callback(session.close)
        show(session, MSR_SW_PROJ(1, 1))

        print("\n--- 8002 invalid parameter")
        # mmkuka checks every argument before sending: Index_Num must be 1..999.
        try:
            MSR_Measure_Feature(1, 0)
        except InvalidArgument as exc:
            print(f"MSR_Measure_Feature(1, 0) refused before sending: {exc}")
        # The server checks too. Send the same line by hand to see its answer:
        reply = send_raw(host, port, b"802,1,0\r\n")
        print(f"{'raw socket':<20} -> '802,1,0\\r\\n'")
        print(f"{'':<20} <- {reply.decode('latin-1')!r}")
        expect(int(reply.split(b",")[1]), 8002, "raw 802,1,0")

        print("\n--- 8003 Mech-Metrics project not open")
        MSR_Status = MSR_SW_PROJ(1, 9)  # there is no project 9
        show(session, MSR_Status)
        expect(MSR_Status, 8003, "MSR_SW_PROJ(1, 9)")

        print("\n--- 8004 part not found")
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(42, "zcl", "E0001", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        expect(MSR_Status, 8004, "MSR_Start_Measure(42, ...)")

        print("\n--- 8006 and 8007 need an open task: part 1, SN E0001")
        MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "E0001", 1)
        show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        MSR_Status = MSR_Measure_Feature(1, 99)  # part 1 has no feature 99
        show(session, MSR_Status)
        expect(MSR_Status, 8006, "MSR_Measure_Feature(1, 99)")
        MSR_Status = MSR_Measure_Feature(1, 7)  # feature 7's Mech-MSR project fails
        show(session, MSR_Status)
        expect(MSR_Status, 8007, "MSR_Measure_Feature(1, 7)")
        Judge, Failed_Count, MSR_Status = MSR_End_Measure(1)
        show(session, MSR_Status, Judge=Judge, Failed_Count=Failed_Count)

        print("\n--- 8005 measurement task not started")
        MSR_Status = MSR_Measure_Feature(1, 1)  # the task was just ended by 803
        show(session, MSR_Status)
        expect(MSR_Status, 8005, "802 after 803")

        if emulator is None:
            print(
                "\n--- 8021 and -99 from a misbehaving server: skipped (they need the "
                "in-process emulator's fault injection)"
            )
        else:
            print("\n--- 8021 Mech-Metrics not registered")
            # The emulator has no registration to lose: a "status" fault answers 8021 once.
            emulator.inject("MSR_Start_Measure", "status", status=8021, count=1)
            MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "E0002", 1)
            show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
            expect(MSR_Status, 8021, "fault status=8021")

            # -99 from a server that misbehaves: each fault fires once (count=1).
            print(f"\n--- -99: the server does not answer (waits Time_Out = {TIME_OUT} s)")
            emulator.inject("MSR_Start_Measure", "no_reply", count=1)
            MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "E0002", 1)
            show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
            show_error(session)
            expect(MSR_Status, -99, "fault no_reply")

            print("\n--- -99: the server closes the connection without a reply")
            emulator.inject("MSR_Start_Measure", "close", count=1)
            MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "E0002", 1)
            show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
            show_error(session)
            expect(MSR_Status, -99, "fault close")

            print("\n--- -99: a reply that breaks the protocol (another command's code)")
            emulator.inject("MSR_Start_Measure", "wrong_echo", count=1)
            MSR_Continuous_Mode, MSR_Status = MSR_Start_Measure(1, "zcl", "E0002", 1)
            show(session, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
            show_error(session)
            expect(MSR_Status, -99, "fault wrong_echo")
            # Careful: -99 does not mean "nothing happened". Here the server did open
            # the task; only its reply was unusable. Starting again with 801 is safe
            # (on the emulator, 801 replaces an open task); skipping 801 is not.
            tasks = sorted(emulator.open_tasks)
            print(f"{'':<23}but the server did act on it: open tasks for parts {tasks}")

        print("\n--- -99: the server is down")
        if emulator is not None:
            emulator.stop()  # the IPC is switched off
            down = session
        else:  # a port nothing listens on stands in for a switched-off IPC
            down = MM_Init_Socket(
                "XML_Kuka_MSR", 20, 30, TIME_OUT, host="127.0.0.1", port=free_port()
            )
            stack.callback(down.close)
        started = time.monotonic()
        MSR_Continuous_Mode, MSR_Status = down.MSR_Start_Measure(1, "zcl", "E0003", 1)
        show(down, MSR_Status, MSR_Continuous_Mode=MSR_Continuous_Mode)
        show_error(down)
        # Connect attempts are retried until the deadline, then -99; the request line
        # shown above was built but never sent.
        print(f"{'':<23}(connect retried for {time.monotonic() - started:.1f} s, nothing sent)")
        expect(MSR_Status, -99, "server down")

    print("\nsummary")
    print("expected  seen  provoked by")
    for expected, seen, how in results:
        print(f"{expected:8d}  {seen:4d}  {how}{'' if seen == expected else '   <- UNEXPECTED'}")
    bad = [r for r in results if r[0] != r[1]]
    print(f"{len(results) - len(bad)} of {len(results)} status codes as expected")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
