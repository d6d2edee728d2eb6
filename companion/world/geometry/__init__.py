"""Geometry shared by the planner and the sim: shapes, distances, rays, occupancy grids, range scans.

Frame: local, metres, x north, y east (NED without z). A bearing is measured from north toward
east (clockwise seen from above), so a direction is (cos bearing, sin bearing): the same
convention as MAVLink's MAV_FRAME_BODY_FRD angles once the vehicle's yaw is added.

Pure: no I/O, no clocks. Scalar queries for the sim's physics, vectorised ones (numpy) for grids.

One module per part, each using only the ones above it; this package names them all, so callers write
`geometry.Polygon` or `from companion.world.geometry import OccupancyGrid` whatever module holds it:

- shapes: Circle, Polygon (signed distances, rays), standing_at, distance_3d, path_length, min_clearance
- index: ShapeIndex, a bucket grid answering which shapes are near a point; nearest
- moving: Motion, MovingShape, Scene (the world's obstacles at any time) and ObstacleClock (which time: since lift-off)
- scan: RangeScan (OBSTACLE_DISTANCE's sector layout) and cast_scan, the range sensor model
- grid: OccupancyGrid, sparse and tiled
"""

from companion.world.geometry.grid import TILE, OccupancyGrid, Window
from companion.world.geometry.index import ShapeIndex, nearest
from companion.world.geometry.moving import LIFT_OFF_M, Motion, MovingShape, ObstacleClock, Scene
from companion.world.geometry.scan import UINT16_UNKNOWN, RangeScan, cast_scan
from companion.world.geometry.shapes import (
                                             Circle,
                                             Polygon,
                                             Shape,
                                             Vec,
                                             distance_3d,
                                             min_clearance,
                                             path_length,
                                             polygon_area,
                                             standing_at,
)

__all__ = ["LIFT_OFF_M", "TILE", "UINT16_UNKNOWN", "Circle", "Motion", "MovingShape", "ObstacleClock", "OccupancyGrid",
           "Polygon", "RangeScan", "Scene", "Shape", "ShapeIndex", "Vec", "Window", "cast_scan", "distance_3d",
           "min_clearance", "nearest", "path_length", "polygon_area", "standing_at"]
