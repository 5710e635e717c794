"""The README's walk-throughs run as written: the Service section's shell block, run by bash against a fresh
``calibbev serve`` (what ``make serve`` runs) on a free port with an empty data directory, registers its rig, runs
its job and leaves the result and the review log it promises; the set-up section keeps its two commands."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.helpers import free_port

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def shell_block(section: str) -> str:
    """The first ```sh block of the README's ``## <section>``."""
    text = README.read_text()
    m = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"README has no section {section!r}"
    block = re.search(r"^```sh\n(.*?)^```", m.group(1), re.S | re.M)
    assert block, f"README's {section!r} section has no ```sh block"
    return block.group(1)


def test_set_up_is_two_commands():
    lines = [ln.split("#")[0].strip() for ln in shell_block("Set-up").splitlines()]
    assert [ln for ln in lines if ln] == ["make serve", "make test"]


@pytest.mark.slow
def test_the_service_walk_through_runs_as_written(tmp_path: Path):
    block = shell_block("Service")
    assert "${CALIBBEV_URL:-http://127.0.0.1:8000}" in block and "van-042" in block
    if shutil.which("curl") is None:
        pytest.skip("curl is not installed")
    # the block runs from the repository's root: there it finds rigs/ and .venv/bin/calibbev
    work = tmp_path / "root"
    (work / ".venv" / "bin").mkdir(parents=True)
    (work / "rigs").symlink_to(REPO / "rigs")
    shim = work / ".venv" / "bin" / "calibbev"  # this interpreter's calibbev, wherever its environment lives
    shim.write_text(f"#!/bin/sh\nexec {sys.executable} -m calibbev \"$@\"\n")
    shim.chmod(0o755)
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO), "CALIBBEV_URL": f"http://127.0.0.1:{port}"}
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:  # the server starts while the block simulates its drive; the block waits for it
        server = subprocess.Popen([sys.executable, "-m", "calibbev", "serve", "--host", "127.0.0.1", "--port",
                                   str(port), "--data-dir", str(tmp_path / "var")], cwd=REPO, env=env, stdout=out,
                                  stderr=subprocess.STDOUT)
        try:
            run = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", block], cwd=work, env=env,
                                 capture_output=True, text=True, timeout=300)
        finally:
            server.terminate()
            try:
                server.wait(30)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait(5)
    assert run.returncode == 0, f"the block failed:\n{run.stdout}\n{run.stderr}\nserver:\n{log.read_text()[-3000:]}"
    result = json.loads((work / "result.json").read_text())
    assert result["rig_name"] == "synthetic-surround6" and [lr["lidar_id"] for lr in result["lidars"]] == ["lidar_top"]
    for lr in result["lidars"]:
        T = lr["rig_T_lidar"]
        assert len(T) == 4 and all(len(row) == 4 for row in T) and T[3] == [0.0, 0.0, 0.0, 1.0]
        assert f"{lr['lidar_id']} {lr['verdict']} {T}" in run.stdout  # what the block prints
    assert "1" in [ln.strip() for ln in run.stdout.splitlines()]  # rig van-042 created (version 1), fresh server
    assert (work / "review.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert "review.mcap" in result["artifacts"]
