"""``import gapplanner`` pulls in neither torch nor SUMO (libsumo / traci)."""

from __future__ import annotations

import subprocess
import sys


def test_import_gapplanner_imports_neither_torch_nor_sumo() -> None:
    code = (
        "import sys, gapplanner\n"
        "from gapplanner import Planner, EgoState\n"
        "Planner().plan(EgoState(s=0.0, d=4.8, speed=20.0), [])\n"
        "roots = ('torch', 'libsumo', 'traci', 'sumolib')\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in roots)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
