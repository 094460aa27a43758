"""The real service for the browser tests: `experact serve` on free ports, answered over HTTP."""

import contextlib
import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 120


def api_bytes(base: str, path: str) -> bytes:
    with urllib.request.urlopen(base + path, timeout=10) as response:
        return response.read()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def api(base: str, path: str, body: dict | None = None):
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(base + path, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


@contextlib.contextmanager
def running_server(tmp: Path, *args: str):
    """`experact serve ARGS` on free ports with a fresh sqlite file in `tmp`; its log is shown if it dies."""
    port, viewer_port = free_port(), free_port()
    command = [
        str(Path(sys.executable).parent / "experact"),
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--viewer-port",
        str(viewer_port),
        "--db",
        f"sqlite:///{tmp / 'e2e.db'}",
        *args,
    ]
    log_path = tmp / "server.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"

    def log_tail() -> str:
        return log_path.read_text(errors="replace")[-4000:]

    deadline = time.monotonic() + START_TIMEOUT_S
    try:
        while True:
            if process.poll() is not None:
                pytest.fail(f"experact serve exited with {process.returncode}:\n{log_tail()}")
            try:
                api(base, "/health")
                break
            except (urllib.error.URLError, ConnectionError, TimeoutError, json.JSONDecodeError):
                if time.monotonic() > deadline:
                    pytest.fail(
                        f"experact serve did not answer /health within {START_TIMEOUT_S} s:\n{log_tail()}"
                    )
                time.sleep(0.5)
        yield {"base": base, "episodes": {}, "log": log_tail}
    finally:
        process.terminate()
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
