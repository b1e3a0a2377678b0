"""The floor plan of a building (mlc.floor_plan): GeoJSON a GIS tool reads, an SVG that reads like a plan."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest
import shapely
import trimesh

from mlc.floor_plan import plan_geojson, plan_svg, scale_bar_length, shared_prefix, write_plan
from mlc.footprints import Footprint

SVG = "{http://www.w3.org/2000/svg}"
# Clockwise on purpose: the plan orients every ring counter-clockwise.
KITCHEN = Footprint(
    polygon=np.array([[0.0, 0.0], [0.0, 3.0], [4.0, 3.0], [4.0, 0.0]]),
    height=2.6,
    area=12.0,
    support=(0, 1, 2),
    floor_y=1.6,
)
HALL = Footprint(
    polygon=np.array([[4.2, 0.0], [9.0, 0.0], [9.0, 2.0], [4.2, 2.0]]),
    height=float("nan"),
    area=9.6,
    support=(0,),
    floor_y=1.6,
)
ROOMS = {"site_a_room0": KITCHEN, "site_a_room1": HALL}


def test_the_geojson_has_one_closed_counter_clockwise_polygon_per_room():
    plan = plan_geojson(ROOMS, {"site_a_room0": {"model": "room-layout version 3"}})
    assert plan["type"] == "FeatureCollection" and "metres" in plan["frame"]
    kitchen, hall, *walls = plan["features"]
    assert kitchen["geometry"]["type"] == "Polygon" and kitchen["properties"] == {
        "room": "site_a_room0",
        "height": 2.6,
        "area": 12.0,
        "perimeter": 14.0,
        "corners": 4,
        "dimensions": [4.0, 3.0],
        "support": 3,
        "model": "room-layout version 3",
    }
    ring = kitchen["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and len(ring) == 5 and shapely.LinearRing(ring).is_ccw
    assert shapely.Polygon(ring).equals(shapely.Polygon(KITCHEN.polygon))
    assert hall["properties"]["height"] is None  # unknown, not NaN: strict JSON
    json.dumps(plan, allow_nan=False)


def test_the_geojson_has_one_line_per_wall_with_its_length():
    walls = [feature for feature in plan_geojson(ROOMS)["features"] if feature["geometry"]["type"] == "LineString"]
    kitchen = [wall for wall in walls if wall["properties"]["room"] == "site_a_room0"]
    assert len(walls) == 8 and [wall["properties"]["wall"] for wall in kitchen] == [0, 1, 2, 3]
    assert sorted(wall["properties"]["length"] for wall in kitchen) == [3.0, 3.0, 4.0, 4.0]
    for wall in kitchen:  # each wall runs from one corner of the ring to the next
        start, end = wall["geometry"]["coordinates"]
        assert np.linalg.norm(np.subtract(end, start)) == pytest.approx(wall["properties"]["length"])


def test_the_svg_draws_every_room_with_its_label_a_scale_bar_and_the_axes():
    root = ElementTree.fromstring(plan_svg(ROOMS, title="site a"))
    assert len(root.findall(f"{SVG}polygon")) == 2
    texts = [element.text for element in root.iter(f"{SVG}text")]
    assert "room0" in texts and "room1" in texts  # the shared prefix left out of the labels ...
    assert "site a · rooms site_a_*" in texts  # ... and said once in the title
    assert "12.0 m² · h 2.60 m" in texts and "9.6 m²" in texts  # an unknown height is not drawn
    assert "1 m" in texts and {"x", "z"} <= set(texts)  # the scale bar (a fifth of 9 m, rounded down) and the axes
    assert len(root.findall(f"{SVG}line")) >= 8  # every wall, and the scale bar
    assert sorted(text for text in texts if re.fullmatch(r"\d+\.\d\d m", text)) == [
        "2.00 m",
        "2.00 m",
        "3.00 m",
        "3.00 m",
        "4.00 m",
        "4.00 m",
        "4.80 m",
        "4.80 m",
    ]  # each wall's length along it
    width = float(root.get("width"))
    xs = [float(p.split(",")[0]) for polygon in root.iter(f"{SVG}polygon") for p in polygon.get("points").split()]
    assert 0 < min(xs) < max(xs) < width
    # z up: the kitchen (z 0-3) reaches higher on the page (smaller y) than the hall (z 0-2).
    tops = [
        min(float(p.split(",")[1]) for p in polygon.get("points").split()) for polygon in root.iter(f"{SVG}polygon")
    ]
    assert tops[0] < tops[1]


def test_an_empty_plan_says_so():
    assert "No room" in plan_svg({})
    assert plan_geojson({})["features"] == []


@pytest.mark.parametrize(("span", "bar"), [(9.0, 1.0), (12.0, 2.0), (30.0, 5.0), (0.4, 0.05), (230.0, 20.0)])
def test_the_scale_bar_is_a_round_fifth_of_the_plan(span, bar):
    assert scale_bar_length(span) == pytest.approx(bar)


def test_a_shared_prefix_stops_at_a_separator():
    assert shared_prefix(["b1_room1", "b1_room10"]) == "b1_"
    assert shared_prefix(["room1", "room10"]) == ""
    assert shared_prefix(["only_one"]) == ""


def test_the_plan_files_are_written_whole(tmp_path):
    geojson, svg, model = write_plan(tmp_path, ROOMS, title="t")
    assert json.loads(geojson.read_text())["features"][1]["properties"]["room"] == "site_a_room1"
    assert svg.read_text().startswith("<svg") and model.read_bytes()[:4] == b"glTF" and not list(tmp_path.glob(".*"))


def test_the_building_model_has_a_node_per_room_with_its_floor_walls_and_ceiling(tmp_path):
    _, _, path = write_plan(tmp_path, ROOMS)
    scene = trimesh.load(path, force="scene")
    assert {"site_a_room0", "site_a_room1"} <= set(scene.graph.nodes)
    kitchen = {name.split("/")[-1]: scene.geometry[name] for name in scene.geometry if name.startswith("site_a_room0")}
    assert set(kitchen) == {"floor", "walls", "ceiling"}
    # Under the root's turn the pose world's y (down) is glTF's -y: the floor at y = -1.6, the ceiling 2.6 above it.
    transform, _ = scene.graph.get("site_a_room0/floor")
    floor, ceiling = (trimesh.transform_points(kitchen[s].vertices, transform) for s in ("floor", "ceiling"))
    assert np.allclose(floor[:, 1], -1.6) and np.allclose(ceiling[:, 1], -1.6 + 2.6)
    assert kitchen["floor"].area == pytest.approx(12.0) and kitchen["walls"].area == pytest.approx(14.0 * 2.6)
    # x as in the plan; z turned with y, so the plan's z is -z in the viewer.
    assert floor[:, 0].min() == pytest.approx(0.0) and floor[:, 0].max() == pytest.approx(4.0)
    assert sorted({round(z, 6) for z in floor[:, 2]}) == [-3.0, 0.0]
