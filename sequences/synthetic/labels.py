"""Semantic classes shared by the town's ground raster, the orthophoto, the camera and the lidar."""

from __future__ import annotations

import enum


class Label(enum.IntEnum):
    """Semantic class of a pixel, a ray hit or a lidar point."""

    SKY = 0
    ROAD = 1
    LANE_MARKING = 2
    CROSSWALK = 3
    CURB = 4
    SIDEWALK = 5
    GRASS = 6
    FACADE = 7
    ROOF = 8
    TREE = 9
    CAR = 10
    TRUNK = 11
    DRIVEWAY = 12
    LOT = 13
    FURNITURE = 14  # street furniture: poles, signs, bollards, fences, railings, shelters


DRIVABLE_LABELS: frozenset[int] = frozenset({int(Label.ROAD), int(Label.LANE_MARKING), int(Label.CROSSWALK)})
