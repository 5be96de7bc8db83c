"""Remake capture.jsonl: the worked example's "real cell", captured through the proxy.

docs/real-cell-workflow.md starts from a capture made on a cell. The repository has
no cell, so this script plays one: the emulator serves simulated_cell.toml under
simulated_profile.toml (the wire format to be discovered), ``mmkuka proxy`` sits in
front of it logging every record, exactly as on the cell, and robot_program.py runs
through the proxy, speaking the cell's format as the real robot would::

    python examples/real_cell/make_capture.py                     # rewrites capture.jsonl
    python examples/real_cell/make_capture.py --output other.jsonl

Everything runs on 127.0.0.1 with free ports.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import robot_program

from mmkuka.emulator import Emulator

HERE = Path(__file__).resolve().parent
CELL = HERE / "simulated_cell.toml"
PROFILE = HERE / "simulated_profile.toml"
LISTENING = re.compile(r"listening on 127\.0\.0\.1:(\d+),")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--output", default=str(HERE / "capture.jsonl"), help="the capture")
    args = parser.parse_args(argv)
    output = Path(args.output)
    output.unlink(missing_ok=True)  # the proxy appends
    with Emulator(cell=CELL, profile=PROFILE) as emulator:
        # The proxy as an engineer runs it on the cell, here between loopback ports.
        proxy = subprocess.Popen(
            [sys.executable, "-m", "mmkuka", "proxy", "--quiet", "--listen", "127.0.0.1:0",
             "--to", f"127.0.0.1:{emulator.port}", "--log", str(output)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert proxy.stdout is not None
            match = LISTENING.search(proxy.stdout.readline())
            if match is None:
                print("make_capture: the proxy did not start", file=sys.stderr)
                return 1
            port = match.group(1)
            robot_program.main(["--port", port, "--profile", str(PROFILE)])
        finally:
            proxy.terminate()  # SIGTERM: the proxy stops cleanly, its log complete
            proxy.wait(timeout=30)
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
