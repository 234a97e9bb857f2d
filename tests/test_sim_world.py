"""SUMO world: traffic on the road at start, reactions of SUMO vehicles to the ego, collisions."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import libsumo
import pytest

from sim.config import STEADY_TYPE, HighwayConfig
from sim.errors import EgoLostError, SumoError
from sim.scenarios import Scenario, random
from sim.traffic import EgoPlacement, VehiclePlacement
from sim.world import EGO_WIDTH, HighwayWorld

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


@pytest.mark.parametrize("target", [2, 0])
def test_slow_lane_change_out_of_the_middle_lane_keeps_the_ego_on_the_road(
    world: HighwayWorld, target: int
) -> None:
    """Regression: high-level collection of random(33, 244258142) died with "the ego vehicle
    left the simulation" in a 3 s lane change started at ~0 m/s. At low speed the heading is
    large (~40 deg here), the front bumper (the point moveToXY places) lies ~1.7 m beside the
    centre, and with the lane of the *centre* as hint SUMO put the ego off-road."""
    v = 2.0
    sc = Scenario(name="slow_change", seed=5, ego=EgoPlacement(lane=1, s=300.0, speed=v), vehicles=())
    world.reset(sc)
    d0, d1 = world.road.lane_center(1), world.road.lane_center(target)
    for k in range(1, 21):  # a 3 s minimum-jerk lane change at 2 m/s, then 1 s straight
        tau = min(k * 0.2 / 3.0, 1.0)
        frac = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        rate = 30 * tau**2 * (1 - tau) ** 2 / 3.0  # d frac / dt [1/s]
        e = world.ego
        world.place_ego(e.s + v * 0.2, d0 + frac * (d1 - d0), v, lat_speed=rate * (d1 - d0))
        assert not world.step().collision
        assert libsumo.vehicle.getLaneID("ego") != ""  # on a lane: the others perceive it
        assert world.ego.d == pytest.approx(d0 + frac * (d1 - d0), abs=1e-6)
    assert world.ego_lane == target


def test_commanded_offset_is_clamped_to_the_road(world: HighwayWorld) -> None:
    world.reset(Scenario(name="edge", seed=6, ego=EgoPlacement(lane=2, s=300.0, speed=20.0), vehicles=()))
    top = world.road.width - 0.5 * EGO_WIDTH
    for d in (9.0, 10.5, 12.0):  # beyond the left road edge (9.6 m)
        e = world.ego
        world.place_ego(e.s + 4.0, d, 20.0, lat_speed=1.5, lat_accel=0.5)
        assert world.ego.d == top and world.ego.lat_speed == 0.0 and world.ego.lat_accel == 0.0
        world.step()
        assert world.ego.d == pytest.approx(top, abs=1e-6) and world.ego_lane == 2
    e = world.ego
    world.place_ego(e.s + 4.0, -3.0, 20.0, lat_speed=-1.0)  # beyond the right edge
    world.step()
    assert world.ego.d == pytest.approx(0.5 * EGO_WIDTH, abs=1e-6) and world.ego_lane == 0


def test_ego_off_the_road_is_a_typed_error_naming_scenario_and_seed(world: HighwayWorld) -> None:
    world.reset(random(0, seed=77))
    e = world.ego
    # Put the ego off-road behind the world's back, as the old lane hint did: its front bumper
    # 2.7 m left of the centre line of the lane passed, heading 47 deg.
    y = world.network.y_of(world.road.lane_center(1) + 2.7)
    libsumo.vehicle.moveToXY("ego", "hw", 1, e.s + 2.5, y, 43.0, 2)
    with pytest.raises(EgoLostError) as err:
        world.step()
    assert isinstance(err.value, SumoError)
    assert err.value.scenario == "random_n0_s77" and err.value.seed == 77
    assert "random_n0_s77" in str(err.value) and "77" in str(err.value) and "off the road" in str(err.value)


def test_sizes_are_read_once_per_vehicle_not_every_step(
    world: HighwayWorld, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[str] = []
    get_length, get_width = libsumo.vehicle.getLength, libsumo.vehicle.getWidth

    def length(vid: str) -> float:
        calls.append(vid)
        return float(get_length(vid))

    monkeypatch.setattr(libsumo.vehicle, "getLength", length)
    monkeypatch.setattr(libsumo.vehicle, "getWidth", lambda vid: float(get_width(vid)))
    world.reset(random(60, seed=5), ego_mode="sumo")
    seen: set[str] = set()
    for _ in range(30):
        world.step()
        seen |= {o.id for o in world.objects}
    assert len(calls) == len(set(calls))  # never twice for one vehicle
    assert set(calls) == seen | {"ego"}  # once for each vehicle that came into range
    by_id = {o.id: o for o in world.objects}
    for vid, o in by_id.items():  # the cached sizes are SUMO's
        assert (o.length, o.width) == (get_length(vid), get_width(vid))
