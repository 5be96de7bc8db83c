"""Hostile TOML files (wire profiles, cell files): deep nesting and non-regular paths.

Both must end in a ``ConfigError`` naming the file (exit status 2 on the command line,
no traceback), promptly: a FIFO must never be opened for a blocking read.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

import mmkuka
from mmkuka._errors import ConfigError
from mmkuka.emulator import load_cell
from mmkuka.protocol.profile import load_profile

REPO = Path(__file__).resolve().parents[2]
DEPTH = 5000

needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")


def deep_documents() -> dict[str, str]:
    """Documents nested ``DEPTH`` levels deep, each a valid TOML shape."""
    return {
        "array": "a = " + "[" * DEPTH + "]" * DEPTH + "\n",
        "inline table": "a = " + "{b = " * DEPTH + "1" + "}" * DEPTH + "\n",
        "mixed": "a = " + "[{b = " * (DEPTH // 2) + "1" + "}]" * (DEPTH // 2) + "\n",
    }


def outcome_within(call: Callable[[], object], seconds: float = 10.0) -> BaseException | None:
    """Run ``call`` in a thread; the exception it raised (None if none). Fails on a hang."""
    result: list[BaseException | None] = []

    def run() -> None:
        try:
            call()
            result.append(None)
        except BaseException as exc:
            result.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), f"{call} still blocked after {seconds} s"
    return result[0]


def cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    return subprocess.run(
        [sys.executable, "-m", "mmkuka", *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip


# -- deep nesting ----------------------------------------------------------------------


@pytest.mark.parametrize("shape", sorted(deep_documents()))
@pytest.mark.parametrize("loader", ["profile", "cell"])
def test_deeply_nested_toml_is_a_config_error_naming_the_file(
    tmp_path: Path, shape: str, loader: str
) -> None:
    path = tmp_path / "deep.toml"
    path.write_text(deep_documents()[shape])
    load = load_profile if loader == "profile" else load_cell
    with pytest.raises(ConfigError, match=r"deep\.toml: .*nested too deeply"):
        load(path)  # type: ignore[operator]


def test_mm_init_socket_with_a_deep_profile_raises_config_error(tmp_path: Path) -> None:
    path = tmp_path / "deep_profile.toml"
    path.write_text(deep_documents()["array"])
    with pytest.raises(mmkuka.ConfigError, match=r"deep_profile\.toml"):
        mmkuka.MM_Init_Socket("XML_Kuka_MSR", 20, 30, 5, host="127.0.0.1", port=9, profile=path)


def test_nesting_a_real_file_needs_still_loads(tmp_path: Path) -> None:
    # The guard is about recursion, not about arrays: an ordinary cell loads.
    path = tmp_path / "ok.toml"
    path.write_text(
        "[parts.1.features.1]\n[[parts.1.features.1.items]]\n"
        'name = "d"\nnominal = 1.0\ntol1 = 0.1\ntol2 = 0.2\ntol3 = 0.3\n'
        "[calibration]\npoints = [[1, 2, 3, 4, 5, 6]]\n"
    )
    assert load_cell(path).parts[1].features[1].items[0].name == "d"


@pytest.mark.parametrize(
    "argv",
    [
        ("emulator", "--port", "0", "--cell", "{path}"),
        ("emulator", "--port", "0", "--profile", "{path}"),
        ("proxy", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--profile", "{path}"),
        ("send", "--port", "9", "--profile", "{path}", "800,1,1"),
        ("profile", "show", "--profile", "{path}"),
    ],
    ids=["emulator-cell", "emulator-profile", "proxy", "send", "profile-show"],
)
def test_cli_refuses_a_deep_toml_with_exit_2_and_no_traceback(
    tmp_path: Path, argv: tuple[str, ...]
) -> None:
    path = tmp_path / "nested.toml"
    path.write_text(deep_documents()["array"])
    done = cli(*(a.format(path=path) for a in argv))
    assert done.returncode == 2, done
    assert "Traceback" not in done.stderr
    assert "nested.toml" in done.stderr and "nested too deeply" in done.stderr


# -- FIFOs and other files that are not regular ----------------------------------------


@needs_fifo
@pytest.mark.parametrize("loader", ["profile", "cell"])
def test_a_fifo_is_refused_without_blocking(tmp_path: Path, loader: str) -> None:
    path = tmp_path / "pipe.toml"
    os.mkfifo(path)
    load = load_profile if loader == "profile" else load_cell
    error = outcome_within(lambda: load(path))  # type: ignore[operator]
    assert isinstance(error, ConfigError), error
    assert "pipe.toml" in str(error) and "not a regular file" in str(error)


@pytest.mark.parametrize("loader", ["profile", "cell"])
def test_a_directory_is_refused(tmp_path: Path, loader: str) -> None:
    path = tmp_path / "dir.toml"
    path.mkdir()
    load = load_profile if loader == "profile" else load_cell
    error = outcome_within(lambda: load(path))  # type: ignore[operator]
    assert isinstance(error, ConfigError) and "not a regular file" in str(error), error


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_a_device_is_refused_not_read() -> None:
    error = outcome_within(lambda: load_cell("/dev/zero"))
    assert isinstance(error, ConfigError) and "not a regular file" in str(error), error


@needs_fifo
def test_cli_emulator_with_a_fifo_cell_exits_2_promptly(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    os.mkfifo(path)
    done = cli("emulator", "--port", "0", "--cell", str(path), timeout=30)
    assert done.returncode == 2, done
    assert "cell.toml" in done.stderr and "not a regular file" in done.stderr
    assert "Traceback" not in done.stderr
