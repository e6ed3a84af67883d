"""One installable package: a wheel installed into a fresh venv puts only ``formflight`` into
site-packages and flies ``formflight up`` from an empty directory (the shipped scenario is package data)."""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT


@pytest.mark.slow  # the extended suite (.ci/run runs it after the default one; docs/testing.md)
@pytest.mark.timeout(600)
def test_wheel_installs_one_namespace_and_flies_from_an_empty_directory(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(ROOT)], check=True, timeout=300, capture_output=True)
    (whl,) = wheels.glob("formflight-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    before = set(os.listdir(purelib))
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(whl)], check=True, timeout=300)
    gained = set(os.listdir(purelib)) - before
    assert {g for g in gained if not g.endswith(".dist-info")} == {"formflight"}, gained
    # The fresh venv borrows this one's third-party dependencies (zenoh, mujoco, ...) by path only:
    # a plain path line in a .pth runs none of this venv's own .pth hooks (the editable install's finder).
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (purelib / "_formflight_test_deps.pth").write_text("\n".join(deps) + "\n")

    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    ver = subprocess.run([venv / "bin" / "formflight", "--version"], cwd=empty, capture_output=True, text=True,
                         env=env, timeout=60)
    assert ver.returncode == 0 and ver.stdout.startswith("formflight "), ver.stderr
    where = subprocess.run([py, "-c", "import formflight.wire.scenario as s; print(s.__file__); "
                                      "print(s.scenario_path())"], cwd=empty, capture_output=True, text=True,
                           env=env, check=True).stdout.split()
    assert all(w.startswith(str(purelib)) for w in where), where  # the wheel's copy, not the checkout
    r = subprocess.run([venv / "bin" / "formflight", "up", "--out", "run", "--no-progress", "--log-level", "WARNING",
                        "--set", "leader.duration_s=2"], cwd=empty, capture_output=True, text=True, env=env,
                       timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((empty / "run" / "summary.json").read_text())
    assert summary["fleet"] == "formation" and set(summary["robots"]) == {"1", "2", "3", "4"}
    for rid, rob in summary["robots"].items():
        assert rob["tracking_error_m"]["n"] > 100, rid  # every robot flew the track
