"""Issue 7: ``benchmarks/run.py --quick`` runs to the end and prints every row.

Nothing here is timed: the figures depend on the machine and on whatever else runs on
it, so only completion (exit status 0, no ERROR row) and the presence of each row are
checked. The benchmark starts its servers in subprocesses on 127.0.0.1 and stops them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "run.py"

ROWS = (
    "baseline per-command",
    "baseline persistent",
    "KRL per-command",
    "KRL persistent",
    "Client per-command",
    "Client persistent",
    "aio baseline per-command",
    "aio baseline persistent",
    "aio AsyncClient per-command",
    "aio AsyncClient persistent",
    "aio KRL per-command",
    "aio KRL persistent",
    "emulator per-command",
    "emulator persistent",
    "web view per-command",
    "web view persistent",
    "emulator RSS",
    "bare asyncio.Protocol",
    "fairness",
    "cell 99 parts",
    "cell 99 parts × 2 cycles, one asyncio loop",
    "import mmkuka",
    "MM_Init_Socket",
    "RSS after",
)


@pytest.mark.skipif(not SCRIPT.is_file(), reason="benchmarks/ is not in this tree")
@pytest.mark.slow
def test_quick_benchmark_completes_and_prints_every_row(tmp_path: Path) -> None:
    figures = tmp_path / "figures.json"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--json", str(figures)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    report = f"stdout:\n{done.stdout}\nstderr:\n{done.stderr[-4000:]}"
    assert done.returncode == 0, report
    table = [line for line in done.stdout.splitlines() if line.startswith("| ")]
    for row in ROWS:
        assert any(line.startswith(f"| {row}") for line in table), f"no row {row!r}\n{report}"
    assert not any("| ERROR" in line for line in table), report
    rows = json.loads(figures.read_text(encoding="utf-8"))["rows"]
    for row in ROWS:
        assert any(str(r["row"]).startswith(row) for r in rows), row
