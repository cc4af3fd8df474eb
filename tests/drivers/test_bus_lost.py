"""The bus itself dies (the python-can-remote server is killed) mid-experiment.

Both ends say so in one line and exit 3: the host (whose drive state can no longer be
confirmed) and ``servotune sim`` (whose drive faults, torque off); no thread traceback,
no lingering process, no exit 70.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from tests.processes import free_port, start_remote_server, start_sim, stop

NODE = 6


def test_a_dead_bus_server_ends_host_and_drive_with_one_line(tmp_path: Path) -> None:
    port = free_port()
    server = start_remote_server(port)
    url = f"ws://127.0.0.1:{port}/"
    sim = start_sim(url, NODE, tmp_path / "flash.json")
    host = None
    try:
        host = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tuner",
                "identify",
                "-i",
                "remote",
                "-c",
                url,
                "-n",
                str(NODE),
                "--profile",
                "virtual",
                "--yes",
                "--duration",
                "20",
                "--archive",
                str(tmp_path / "runs"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(4.0)  # connected and moving
        server.kill()
        server.wait(5)
        _, host_err = host.communicate(timeout=30)
        sim_out, _ = sim.communicate(timeout=30)
    finally:
        for proc in (host, sim, server):
            stop(proc)
    assert host.returncode == 3, host_err
    assert "Traceback" not in host_err
    (line,) = host_err.strip().splitlines()
    assert line.startswith("error: lost the CAN bus on remote channel")
    assert sim.returncode == 3, sim_out
    assert "Traceback" not in sim_out
    assert "error: node 6: lost the CAN bus" in sim_out.strip().splitlines()[-1]
    assert "torque off" in sim_out
