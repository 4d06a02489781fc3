"""Drive logs, geography, satellite maps and synthetic towns.

No torch and no gtsam here: everything is numpy, OpenCV and pyproj.
"""
