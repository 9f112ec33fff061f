"""What a person sees of the command-line tools: help that lists every command, and no native
noise from PyBullet on stdout or stderr."""
from __future__ import annotations

import subprocess

import pytest

from tests.conftest import ROOT, python_command


@pytest.mark.parametrize("module, commands", [
    ("services.detector.cli", ("synth", "train", "eval", "export")),
    ("services.strategy.cli", ("arrange", "duel", "learn")),
    ("services.arm.cli", ("calibrate",)),
])
def test_help_of_a_service_lists_its_commands(module, commands):
    done = subprocess.run(python_command("-m", module, "--help"), capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    for command in commands:
        assert f" {command} " in done.stdout, (command, done.stdout)
    assert "--connect ENDPOINT" in done.stdout  # and the service's own options after them


def test_the_twin_prints_nothing_of_its_own():
    script = ("from sim.twin import Twin\nfrom services.core.config import CellConfig\n"
              "t = Twin(CellConfig())\nt.render()\nt.close()\nprint('done')\n")
    done = subprocess.run(python_command("-c", script), capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "done\n" and "pybullet build time" not in done.stderr and "argv[0]" not in done.stderr


def test_a_service_with_nothing_to_reach_says_so():
    proc = subprocess.Popen(python_command("-m", "services.strategy.cli"), stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = proc.stderr.readline()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert "nothing to reach: no --connect endpoint" in line
