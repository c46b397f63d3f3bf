"""``sqpd.client`` (simulator included) works without torch; the CLI module needs no mujoco."""

from __future__ import annotations

import subprocess
import sys


def test_sim_imports_without_torch_and_cli_without_mujoco() -> None:
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"  # any 'import torch' now raises ImportError
        "import sqpd.client.sim.cli, sqpd.client.sim.dataset_format, sqpd.client.sim.inspect\n"
        "import sqpd.service.cli\n"
        "assert 'mujoco' not in sys.modules, 'cli imported mujoco'\n"
        "import sqpd.client.sim.generate, sqpd.client.sim.episode\n"
        "assert 'mujoco' in sys.modules\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr


def test_dataset_table_height_is_the_simulated_one() -> None:
    from sqpd.client.sim import dataset_format, world

    assert dataset_format.TABLE_Z == world.TABLE_TOP
