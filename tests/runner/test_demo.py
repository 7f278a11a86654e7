"""``ftc demo`` end to end, with the library already in place (so no training): the twin pipeline's story
is told (identified fault, ranking of policies and rules, rehearsal, gate, fault-to-swap time, four
phases), the telemetry and figure are written, the controller is stopped, and the command exits 0."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from service.commands.demo import DEMO_LIBRARY_FAULTS, STORY_PHASES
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
def test_demo_tells_the_twin_story_and_stops_the_controller(tmp_path: Path) -> None:
    data_dir = tmp_path / "ftc"
    data_dir.mkdir()
    seed_demo_library(f"sqlite:///{(data_dir / 'library.db').resolve()}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
    # the environment asks for the paper's method: the demo flies the twin pipeline whatever it says
    env.update(FTC_DATA_DIR=str(data_dir), OMP_NUM_THREADS="1", FTC_ADAPTATION="paper")
    out_dir = tmp_path / "out"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--finetune-steps",
            "2000",
            "--buffer-steps",
            "100",
            "--rehearsal-steps",
            "500",
            "--rehearsal-wall-s",
            "5",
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
    assert "FTC_ADAPTATION=twin, rehearsal 500 PPO steps / 5 s, budget 2000 steps" in output
    assert re.search(r"adaptation \d+: completed, scorer twin", output), output
    # the identified fault beside the diagnosis
    assert "diagnosis: leak 0.005 m^3/s in tank 0" in output
    assert re.search(r"identified from the buffer: identified .+ \(", output), output
    # the twin's ranking holds the policies and the rules, each with its score and interval
    assert "the twin's ranking" in output
    for name in ("mpc (rule)", "closed (rule)", "nominal (policy "):
        assert re.search(re.escape(name) + r".*score +-?\d+\.\d+ +\[-?\d", output), (name, output)
    # the rehearsal, done or with the reason it was not
    assert re.search(r"rehearsal on the twin: from \S+, .* stopped by (steps|wall)"
                     r"|rehearsal: (skipped|timed out|failed)", output), output
    # the gate's decision, and a rule said plainly
    gate = re.search(r"gate \((after rehearsal|on the ranking);.*\): (.+) flies, score -?\d", output)
    assert gate is not None, output
    assert re.search(r"best policy .+ -?\d+\.\d+; best rule .+; fallback ", output), output
    if gate.group(2).endswith("(rule)"):
        assert "the gate chose a rule:" in output and "behind it on the twin" in output
    else:
        assert "the gate chose a rule" not in output
    swap = re.search(r"fault to swap: (\d+) steps \((\d+) s simulated, [\d.]+ s wall\)", output)
    assert swap is not None and int(swap.group(1)) >= 100 + 5, output  # after the diagnosis and the buffer
    assert STORY_PHASES == ("before the fault", "right after it (until the swap)", "after the swap",
                            "after adaptation")
    for phase in STORY_PHASES:
        assert re.search(re.escape(phase) + r" +\d+ ", output), (phase, output)

    rows = read_telemetry(out_dir / "demo-leak.csv")
    assert {"buffering", "ranking"} <= {row["mode"] for row in rows}
    # what flew: policies and the twin gate's rules, a rule by its name (and then without a policy id)
    flown = {row["flying"] for row in rows if row["fallback"] == "0"}
    assert "policy" in flown and flown <= {"policy", "mpc", "closed"}, flown
    assert all(not row["policy_id"] for row in rows if row["flying"] in ("mpc", "closed"))
    if gate.group(2).endswith("(rule)"):
        assert gate.group(2).split()[0] in flown, (gate.group(2), flown)
    assert any(row["fault"] == "leaks-1" for row in rows)
    assert (out_dir / "demo-leak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    port = int(re.search(r"starting the controller on 127\.0\.0\.1:(\d+)", output).group(1))
    with socket.socket() as sock, pytest.raises(OSError):
        sock.connect(("127.0.0.1", port))  # the controller is gone
