"""``g2s refine`` on a ROS bag: the same drive as an MCAP bag and in the KITTI raw layout refines to the same result."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.pipeline.refine import RefineConfig, refine
from sequences.info import write_log_trajectory
from sequences.kitti_raw import KittiRawLog
from sequences.ros_bag_writer import write_drive_bag

FRAMES = 6


@pytest.mark.slow
def test_an_mcap_bag_refines_to_the_same_trajectory_as_its_kitti_layout(tiny_town, tmp_path):
    drive, ortho = tiny_town.drives[0], tiny_town.orthophoto
    bag = write_drive_bag(KittiRawLog(drive), tmp_path / "drive.mcap", frames=FRAMES)
    config = RefineConfig(max_frames=FRAMES)  # KISS-ICP on the lidar: the bag's PointCloud2 and the .bin scans
    from_kitti = refine(drive, ortho, tmp_path / "kitti", None, config)
    result = CliRunner().invoke(app, ["refine", str(bag), "--map", str(ortho), "--out", str(tmp_path / "bag"), "--max-frames", str(FRAMES)])
    assert result.exit_code == 0, result.output
    tum_kitti = np.loadtxt(tmp_path / "kitti" / "fused.tum")
    tum_bag = np.loadtxt(tmp_path / "bag" / "fused.tum")
    assert tum_bag.shape == (FRAMES, 8)
    np.testing.assert_allclose(tum_bag[:, 0], tum_kitti[:, 0], atol=1e-6)  # stamps
    np.testing.assert_allclose(tum_bag[:, 1:3], tum_kitti[:, 1:3], atol=1e-4)  # positions, to the registration's noise
    assert from_kitti.metrics is not None and "fused" in (tmp_path / "bag" / "table.txt").read_text()

    # The outputs load where users take them: evo reads fused.tum to the ATE of metrics.json, GIS tools the GeoJSON.
    from evo.core import metrics as evo_metrics
    from evo.tools import file_interface

    gt_tum = write_log_trajectory(KittiRawLog(drive), tmp_path / "gt.tum", "gt")
    gt = file_interface.read_tum_trajectory_file(str(gt_tum))
    gt.reduce_to_ids(range(FRAMES))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((gt, file_interface.read_tum_trajectory_file(str(tmp_path / "bag" / "fused.tum"))))
    ate = json.loads((tmp_path / "bag" / "metrics.json").read_text())["fused"]["ate_rmse_m"]
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(ate, abs=1e-3)
    geojson = json.loads((tmp_path / "bag" / "fused.geojson").read_text())
    line = geojson["features"][0]["geometry"]
    assert geojson["type"] == "FeatureCollection" and line["type"] == "LineString" and len(line["coordinates"]) == FRAMES
    lat, lon = KittiRawLog(drive).local_frame.to_latlon(tum_bag[:, 1], tum_bag[:, 2])
    np.testing.assert_allclose(np.array(line["coordinates"]), np.stack([lon, lat], axis=1), atol=1e-9)
