"""``ftc demo --keep``: after the story the controller and its dashboard stay up, the command says where
the dashboard and the key are (never the key itself), and Ctrl-C stops the controller."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.commands.demo import DEMO_LIBRARY_FAULTS
from simulator.faults import CATALOGUE

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


def seed_demo_library(database_url: str) -> None:
    """The demo's library, untrained (so the demo does not train)."""
    import torch

    from library_store.migrate import upgrade
    from library_store.store import LibraryStore
    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv

    torch.set_num_threads(1)
    upgrade(database_url)
    with LibraryStore.open(database_url) as store:
        for index in DEMO_LIBRARY_FAULTS:
            fault = CATALOGUE[index]
            model = make_ppo(FuelTanksEnv(), seed=index, n_steps=100)
            store.add_policy(model, name=fault.name, fault=fault, training={"note": "untrained"})


def _ignore_sigint() -> None:
    """The demo starts with SIGINT ignored, as a background job of a non-interactive shell (CI) does:
    Ctrl-C must stop it all the same (Python then installs no KeyboardInterrupt of its own)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_demo_keep_leaves_the_dashboard_running_until_ctrl_c(tmp_path: Path) -> None:
    data_dir = tmp_path / "ftc"
    data_dir.mkdir()
    seed_demo_library(f"sqlite:///{(data_dir / 'library.db').resolve()}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
    env.update(FTC_DATA_DIR=str(data_dir), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    command = [
        sys.executable, "-m", "service.cli", "demo", "--keep", "--finetune-steps", "500",
        "--buffer-steps", "50", "--rehearsal-steps", "0", "--out-dir", str(tmp_path / "out"),
    ]
    demo = subprocess.Popen(  # a session of its own, so that a failed test kills the controller it started
        command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True, preexec_fn=_ignore_sigint,
    )
    lines: list[str] = []
    try:
        assert demo.stdout is not None
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline:
            line = demo.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "Ctrl-C stops the controller" in line:
                break
        output = "".join(lines)
        assert "the twin's ranking" in output and "mpc (rule)" in output, output
        assert "rehearsal: skipped (FTC_REHEARSAL_STEPS is 0)" in output, output
        assert re.search(r"gate \(on the ranking;.*\): .+ flies, score", output), output
        url = re.search(r"dashboard (http://127\.0\.0\.1:\d+)/ui", output).group(1)
        key_file = data_dir / "api_key"
        assert f"API key: the file {key_file.resolve()}" in output
        assert key_file.stat().st_mode & 0o777 == 0o600
        key = key_file.read_text().strip()
        assert key not in output

        page = httpx.get(f"{url}/ui", timeout=10)
        assert page.status_code == 200 and 'id="api-key"' in page.text
        assert httpx.get(f"{url}/v1/plants", timeout=10).status_code == 401
        plants = httpx.get(f"{url}/v1/plants", headers={"X-API-Key": key}, timeout=10).json()["plants"]
        assert [p["plant_id"] for p in plants] == ["demo-plant"]
        history = httpx.get(f"{url}/v1/plants/demo-plant/history", headers={"X-API-Key": key}, timeout=10)
        assert history.status_code == 200 and history.json()["episodes"]

        demo.send_signal(signal.SIGINT)  # what Ctrl-C sends
        try:
            rest, _ = demo.communicate(timeout=120)  # the controller is killed 15 s after its SIGINT
        except subprocess.TimeoutExpired:
            log = (tmp_path / "out" / "controller.log").read_text(errors="replace")[-4000:]
            pytest.fail(f"the demo did not stop within 120 s of Ctrl-C; the controller's log ends:\n{log}")
        assert demo.returncode == 0, output + rest
        port = int(url.rsplit(":", 1)[1])
        with socket.socket() as sock, pytest.raises(OSError):
            sock.connect(("127.0.0.1", port))
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.communicate()
