"""``ftc demo`` end to end, with the library already in place (so no training): the story is told, the
telemetry and figure are written, the controller is stopped, and the command exits 0."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from service.commands.demo import DEMO_LIBRARY_FAULTS
from simulator.faults import CATALOGUE
from simulator.telemetry import read_telemetry

REPO = Path(__file__).resolve().parents[2]


def seed_demo_library(database_url: str) -> None:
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


@pytest.mark.slow
def test_demo_tells_the_story_and_stops_the_controller(tmp_path: Path) -> None:
    data_dir = tmp_path / "ftc"
    data_dir.mkdir()
    seed_demo_library(f"sqlite:///{(data_dir / 'library.db').resolve()}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
    env.update(FTC_DATA_DIR=str(data_dir), OMP_NUM_THREADS="1")
    out_dir = tmp_path / "out"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--finetune-steps",
            "500",
            "--buffer-steps",
            "50",
            "--out-dir",
            str(out_dir),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "demo library already trained" in output
    assert "candidates, best first" in output and "<- chosen" in output
    assert re.search(r"consolidated as policy \d+", output)
    for phase in ("before the fault", "right after it", "after the adaptation"):
        assert phase in output

    rows = read_telemetry(out_dir / "demo-leak.csv")
    assert {"buffering", "adapting", "nominal"} <= {row["mode"] for row in rows}
    assert any(row["fault"] == "leaks-1" for row in rows)
    assert (out_dir / "demo-leak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    port = int(re.search(r"starting the controller on 127\.0\.0\.1:(\d+)", output).group(1))
    with socket.socket() as sock, pytest.raises(OSError):
        sock.connect(("127.0.0.1", port))  # the controller is gone
