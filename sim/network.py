"""The straight multi-lane highway: one SUMO edge built with netconvert, and its geometry.

The edge ``hw`` runs along +x from x = 0 to x = length; lane 0 is the rightmost (SUMO's
numbering and ``gapplanner.StraightRoad``'s agree). The road frame of the planner is
``s = x`` (a vehicle's centre) and ``d = y - y_right_edge``. The default network ships under
``sim/data``; any other size is generated once with netconvert into a cache directory
(``$AQLMAP_CACHE`` or ``~/.cache/aql-map/sim``), written atomically.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sim.config import EGO_IDM_TYPE_ID, EGO_TYPE_ID, STEADY_TYPE, HighwayConfig, VehicleTypeSpec
from sim.errors import SumoError
from sim.sumo_runtime import sumo_binary

EDGE_ID = "hw"
"""The single edge of the highway."""
ROUTE_ID = "hw_route"
"""The route every vehicle drives: the whole edge."""
DATA_DIR = Path(__file__).resolve().parent / "data"
"""Shipped networks."""


@dataclass(frozen=True, slots=True)
class HighwayNetwork:
    """A generated highway network and the geometry needed to map SUMO x/y to the road frame."""

    net_file: Path
    """The ``.net.xml`` file."""
    n_lanes: int
    """Lanes."""
    lane_width: float
    """Lane width [m]."""
    length: float
    """Edge length [m]."""
    y_right_edge: float
    """SUMO y coordinate of the right road edge [m]: d = y - y_right_edge."""

    def lane_id(self, lane: int) -> str:
        """SUMO lane id of lane index ``lane``."""
        return f"{EDGE_ID}_{lane}"

    def y_of(self, d: float) -> float:
        """SUMO y of lateral offset ``d`` [m]."""
        return self.y_right_edge + d


def cache_dir() -> Path:
    """Directory for generated networks and vType files (created on demand)."""
    root = os.environ.get("AQLMAP_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "aql-map"
    path = base / "sim"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def network_name(n_lanes: int, lane_width: float, length: float, speed_limit: float) -> str:
    """File name of the network with these dimensions."""
    return f"highway_{n_lanes}x{lane_width:.2f}_{length:.0f}m_{speed_limit:.1f}mps.net.xml"


def build_network(n_lanes: int, lane_width: float, length: float, speed_limit: float, out: Path) -> Path:
    """Run netconvert to build the straight highway into ``out`` (atomically)."""
    with tempfile.TemporaryDirectory(prefix="aqlmap-net-") as tmp:
        t = Path(tmp)
        (t / "n.nod.xml").write_text(
            '<nodes>\n  <node id="start" x="0" y="0"/>\n'
            f'  <node id="end" x="{length:.3f}" y="0"/>\n</nodes>\n'
        )
        (t / "n.edg.xml").write_text(
            f'<edges>\n  <edge id="{EDGE_ID}" from="start" to="end" numLanes="{n_lanes}" '
            f'speed="{speed_limit:.3f}" width="{lane_width:.3f}"/>\n</edges>\n'
        )
        tmp_net = t / "out.net.xml"
        cmd = [
            str(sumo_binary("netconvert")),
            "-n",
            str(t / "n.nod.xml"),
            "-e",
            str(t / "n.edg.xml"),
            "-o",
            str(tmp_net),
            "--no-turnarounds",
            "true",
            "--offset.disable-normalization",
            "true",
            "--no-warnings",
            "true",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0 or not tmp_net.is_file():
            raise SumoError("network", -1, f"netconvert failed: {proc.stderr.strip()[-2000:]}")
        out.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(out, tmp_net.read_text())
    return out


def ensure_network(config: HighwayConfig) -> HighwayNetwork:
    """The network for ``config``: shipped, cached, or generated now."""
    name = network_name(config.n_lanes, config.lane_width, config.road_length, config.speed_limit)
    path = DATA_DIR / name
    if not path.is_file():
        path = cache_dir() / name
        if not path.is_file():
            build_network(config.n_lanes, config.lane_width, config.road_length, config.speed_limit, path)
    return read_network(path)


def read_network(path: Path) -> HighwayNetwork:
    """Geometry of a highway network file built by :func:`build_network`."""
    root = ET.parse(path).getroot()
    edge = next((e for e in root.iter("edge") if e.get("id") == EDGE_ID), None)
    if edge is None:
        raise SumoError("network", -1, f"{path} has no edge {EDGE_ID!r}")
    lanes = sorted(edge.iter("lane"), key=lambda e: int(e.get("index", "0")))
    width = float(lanes[0].get("width", "3.2"))
    length = float(lanes[0].get("length", "0"))
    y0 = float(lanes[0].get("shape", "0,0").split()[0].split(",")[1])
    return HighwayNetwork(
        net_file=path,
        n_lanes=len(lanes),
        lane_width=width,
        length=length,
        y_right_edge=y0 - 0.5 * width,
    )


def _vtype_xml(t: VehicleTypeSpec, max_speed: float) -> str:
    return (
        f'  <vType id="{t.id}" vClass="passenger" carFollowModel="{t.car_follow_model}" '
        f'laneChangeModel="SL2015" length="{t.length}" width="{t.width}" minGap="{t.min_gap}" '
        f'accel="{t.accel}" decel="{t.decel}" emergencyDecel="{t.emergency_decel}" tau="{t.tau}" '
        f'sigma="{t.sigma}" speedFactor="1" speedDev="0" maxSpeed="{max_speed}" '
        f'latAlignment="center" maxSpeedLat="{t.max_speed_lat}" lcSpeedGain="{t.lc_speed_gain}" '
        f'lcKeepRight="{t.lc_keep_right}" lcCooperative="{t.lc_cooperative}" '
        f'lcAssertive="{t.lc_assertive}" lcSpeedGainRight="{t.lc_speed_gain_right}"/>\n'
    )


def vtypes_text(config: HighwayConfig) -> str:
    """The SUMO additional file with every vType and the route (see :func:`ensure_vtypes`)."""
    types: Sequence[VehicleTypeSpec] = (*config.traffic.types, STEADY_TYPE)
    vmax = config.speed_limit
    body = "".join(_vtype_xml(t, vmax) for t in types)
    # The planner-driven ego: speed and lane-change modes are switched off, it is placed by
    # moveToXY every step; its own models never act.
    body += (
        f'  <vType id="{EGO_TYPE_ID}" vClass="passenger" length="5.0" width="1.8" minGap="2.0" '
        f'accel="3.0" decel="6.0" emergencyDecel="9.0" sigma="0" speedFactor="1" speedDev="0" '
        f'maxSpeed="{vmax}" laneChangeModel="SL2015" latAlignment="arbitrary" '
        f'color="1,0,0"/>\n'
    )
    # The SUMO-driven ego of the IDM baseline, as permissive as SUMO allows: no keep-right
    # obligation, no cooperation, eager and assertive speed-gain changes, symmetric left/right
    # thresholds (overtaking on the right is a global option: --lanechange.overtake-right).
    body += (
        f'  <vType id="{EGO_IDM_TYPE_ID}" vClass="passenger" carFollowModel="IDM" '
        f'laneChangeModel="SL2015" length="5.0" width="1.8" minGap="2.0" accel="2.0" '
        f'decel="5.0" emergencyDecel="9.0" tau="1.0" sigma="0" speedFactor="1" speedDev="0" '
        f'maxSpeed="{config.desired_speed}" latAlignment="center" maxSpeedLat="1.5" '
        f'lcKeepRight="0" lcCooperative="0" lcSpeedGain="10" lcSpeedGainRight="1" '
        f'lcAssertive="2" lcSpeedGainLookahead="5" lcStrategic="0.5" color="0,0,1"/>\n'
    )
    return f'<additional>\n{body}  <route id="{ROUTE_ID}" edges="{EDGE_ID}"/>\n</additional>\n'


def ensure_vtypes(config: HighwayConfig) -> Path:
    """The vType/route file for ``config`` in the cache, keyed by its content hash."""
    text = vtypes_text(config)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = cache_dir() / f"vtypes_{digest}.add.xml"
    if not path.is_file():
        _atomic_write(path, text)
    return path
