"""No simulated sensor on a real cell: the cell's ``simulated`` flag, the driver's device
default, the device kind in Detection and Health, and the simulator refusing a real cell.
(The arbiter's side is in test_arbiter_core: a simulated device never vouches for a real cell.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from common.config import load_cell
from common.errors import ConfigError
from common.sensor import SensorModel
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.sim import SimDevice

ROOT = Path(__file__).resolve().parents[1]
TESTBED = ROOT / "deploy" / "cells" / "testbed.toml"


def _cell_file(tmp_path, simulated: str) -> Path:
    text = TESTBED.read_text()
    assert "simulated = true" in text
    path = tmp_path / "cell.toml"
    path.write_text(text.replace("simulated = true", f"simulated = {simulated}", 1))
    return path


def test_the_testbed_declares_itself_simulated_and_a_cell_is_real_by_default(tmp_path):
    assert load_cell("testbed").simulated
    text = "\n".join(line for line in TESTBED.read_text().splitlines() if not line.startswith("simulated ="))
    (tmp_path / "c.toml").write_text(text)
    assert not load_cell(tmp_path / "c.toml").simulated


@pytest.mark.parametrize("value", ['"yes"', "1", '"true"'])
def test_a_bad_simulated_value_is_a_config_error_naming_the_field(tmp_path, value):
    with pytest.raises(ConfigError) as e:
        load_cell(_cell_file(tmp_path, value))
    assert e.value.field == "cell.simulated" and str(tmp_path) in str(e.value)


def test_driver_messages_name_their_device():
    cell = load_cell("testbed")
    device = SimDevice(SensorModel.from_config(cell.sensor("plc-blue")), cell, decimate=8)
    core = DriverCore(cell, "plc-blue", device, start_ns=0)
    assert core.health_message(0).device == "sim"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plcsafe", *args, "--no-multicast-scouting"], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_the_driver_has_no_default_device_on_a_real_cell_and_the_sim_refuses_one(tmp_path):
    real = str(_cell_file(tmp_path, "false"))
    out = _run("driver", "--cell", real, "--sensor", "plc-blue")
    assert out.returncode == 2 and "--device: required" in out.stderr and "not simulated" in out.stderr
    out = _run("sim", "--cell", real)
    assert out.returncode == 2 and "not simulated" in out.stderr
