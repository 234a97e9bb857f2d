"""SUMO world: traffic on the road at start, reactions of SUMO vehicles to the ego, collisions."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import libsumo
import pytest

from sim.config import STEADY_TYPE, HighwayConfig
from sim.errors import SumoError
from sim.scenarios import Scenario, random
from sim.traffic import EgoPlacement, VehiclePlacement
from sim.world import HighwayWorld

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def world() -> Iterator[HighwayWorld]:
    if libsumo.simulation.isLoaded():  # a test elsewhere left its simulation open
        libsumo.close()
    w = HighwayWorld(HighwayConfig())
    yield w
    w.cleanup()


def _steady(vid: str, lane: int, s: float, v: float) -> VehiclePlacement:
    return VehiclePlacement(id=vid, lane=lane, s=s, speed=v, desired_speed=v, type_id=STEADY_TYPE.id)


def _speed_of(world: HighwayWorld, vid: str) -> float:
    return next(o.speed for o in world.objects if o.id == vid)


@pytest.mark.parametrize("n", [10, 40, 80])
def test_requested_number_of_vehicles_is_on_the_road_at_start(world: HighwayWorld, n: int) -> None:
    world.reset(random(n, seed=11))
    assert libsumo.vehicle.getIDCount() == n + 1  # + the ego, before any step
    world.step()
    assert libsumo.vehicle.getIDCount() == n + 1
    ids = set(libsumo.vehicle.getIDList())
    assert all(p.id in ids for p in world.initial_vehicles)


def test_follower_brakes_when_the_ego_slows_in_front_of_it(world: HighwayWorld) -> None:
    v = 25.0
    sc = Scenario(
        name="follower",
        seed=1,
        ego=EgoPlacement(lane=1, s=300.0, speed=v),
        vehicles=(_steady("F", 1, 270.0, v),),
    )
    world.reset(sc)
    speeds = []
    for _ in range(15):  # 3 s braking at 4 m/s^2
        e = world.ego
        new_v = max(e.speed - 4.0 * 0.2, 0.0)
        world.place_ego(e.s + 0.5 * (e.speed + new_v) * 0.2, e.d, new_v, accel=-4.0)
        out = world.step()
        assert not out.collision
        speeds.append(_speed_of(world, "F"))
    assert world.ego.speed == pytest.approx(v - 12.0, abs=0.01)
    assert min(speeds) < v - 5.0  # the follower braked hard as well


def _merge(world: HighwayWorld, change: bool) -> list[float]:
    v = 25.0
    sc = Scenario(
        name="merge",
        seed=2,
        ego=EgoPlacement(lane=0, s=300.0, speed=v),
        vehicles=(_steady("T", 1, 282.0, v),),
    )
    world.reset(sc)
    d0, d1 = world.road.lane_center(0), world.road.lane_center(1)
    speeds = []
    for k in range(1, 26):  # 3 s quintic lane change, then 2 s straight
        tau = min(k * 0.2 / 3.0, 1.0) if change else 0.0
        frac = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        e = world.ego
        world.place_ego(e.s + v * 0.2, d0 + frac * (d1 - d0), v)
        assert not world.step().collision
        speeds.append(_speed_of(world, "T"))
    return speeds


def test_vehicle_on_the_target_lane_reacts_when_the_ego_merges_ahead_of_it(world: HighwayWorld) -> None:
    undisturbed = _merge(world, change=False)
    merged = _merge(world, change=True)
    assert min(undisturbed) > 24.9
    assert min(merged) < 23.0  # it perceived the ego on its sublanes and opened a gap


def test_collision_is_detected_and_nothing_is_teleported(world: HighwayWorld) -> None:
    v = 20.0
    sc = Scenario(
        name="crash",
        seed=3,
        ego=EgoPlacement(lane=1, s=300.0, speed=v),
        vehicles=(_steady("L", 1, 315.0, 10.0),),
    )
    world.reset(sc)
    hit = None
    for _ in range(20):
        e = world.ego
        world.place_ego(e.s + v * 0.2, e.d, v)
        out = world.step()
        if out.collision:
            hit = out
            break
    assert hit is not None and hit.collision_with == "L"
    assert "L" in libsumo.vehicle.getIDList() and "ego" in libsumo.vehicle.getIDList()


def test_sumo_failure_names_scenario_and_seed(world: HighwayWorld) -> None:
    good = world.network
    world.network = replace(good, net_file=good.net_file.with_name("does-not-exist.net.xml"))
    try:
        with pytest.raises(SumoError) as err:
            world.reset(random(5, seed=4242))
        assert err.value.scenario == "random_n5_s4242" and err.value.seed == 4242
        assert "random_n5_s4242" in str(err.value) and "4242" in str(err.value)
        assert "does-not-exist" in str(err.value)  # SUMO's own message is kept
    finally:
        world.network = good
    world.reset(random(5, seed=1))  # the world recovers
    assert libsumo.vehicle.getIDCount() == 6


def test_second_simulation_in_one_process_is_refused(world: HighwayWorld) -> None:
    world.reset(random(0, seed=1))
    other = HighwayWorld(HighwayConfig())
    with pytest.raises(SumoError, match="already running"):
        other.reset(random(0, seed=2))
    other.cleanup()
