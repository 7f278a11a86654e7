"""A real ``ftc serve`` process on loopback, for the API's integration tests and the benchmark.

The server runs as a subprocess (so a test can kill it mid-adaptation and start it again on the same
database) on a free port, and is ready when ``/healthz`` answers.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

API_KEY_HEADER = "X-API-Key"


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class LiveServer:
    """One ``ftc serve`` subprocess and how to talk to it."""

    database_url: str
    data_dir: Path
    api_key: str | None = "test-key-not-secret"
    env_overrides: dict[str, str] = field(default_factory=dict)
    port: int = field(default_factory=free_port)
    process: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def headers(self) -> dict[str, str]:
        return {API_KEY_HEADER: self.api_key or ""}

    def environment(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
        env.update(
            FTC_DATABASE_URL=self.database_url,
            FTC_DATA_DIR=str(self.data_dir),
            FTC_LOG_LEVEL="INFO",
            OMP_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
        )
        if self.api_key is not None:
            env["FTC_API_KEY"] = self.api_key
        env.update(self.env_overrides)
        return env

    def start(self, timeout: float = 90.0) -> None:
        """Start the process and wait until it answers /healthz (raises with its log if it dies)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.data_dir / f"server-{self.port}-{time.monotonic_ns()}.log"
        log = self.log_path.open("wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            env=self.environment(),
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"ftc serve exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.base_url + "/healthz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"ftc serve did not answer /healthz within {timeout} s:\n{self.log()}")

    def log(self) -> str:
        """Everything the server process wrote so far."""
        return self.log_path.read_text(errors="replace") if self.log_path and self.log_path.exists() else ""

    def children(self) -> list[int]:
        """Process ids whose parent is the server (the learner process, multiprocessing's tracker)."""
        assert self.process is not None
        return children_of(self.process.pid)

    def kill(self) -> None:
        """SIGKILL: the process gets no chance to clean up (a crash)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=30)

    def stop(self) -> None:
        """SIGTERM and wait (a clean shutdown), killing it if it hangs."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()


def children_of(pid: int) -> list[int]:
    """Ids of the live processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
            found.append(int(entry.name))
    return found


def process_gone(pid: int) -> bool:
    """Whether no live process has that id (a zombie waiting for its reaper counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")


def nominal_artifact(n_steps: int = 64) -> bytes:
    """The SB3 zip of an untrained PPO policy for FuelTanks-v0, standing in for the nominal policy.

    A short rollout (``n_steps``) so that online fine-tuning reaches PPO updates and checkpoints within a
    few hundred steps; the API tests need a real policy, not a good one.
    """
    import torch
    from stable_baselines3 import PPO

    from simulator.env import FuelTanksEnv

    torch.set_num_threads(1)
    model = PPO(
        "MlpPolicy", FuelTanksEnv(), n_steps=n_steps, batch_size=n_steps, n_epochs=2, seed=0, device="cpu"
    )
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def seed_library(database_url: str, artifact: bytes) -> int:
    """Bring the database to head and store the nominal policy; returns its id."""
    from library_store.migrate import upgrade
    from library_store.store import LibraryStore

    upgrade(database_url)
    with LibraryStore.open(database_url) as store:
        return store.add_policy(artifact, name="nominal", fault="nominal", training={"note": "untrained"}).id
