"""``g2s refine`` on a ROS bag: the same drive as an MCAP bag and in the KITTI raw layout refines to the same result."""

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.pipeline.refine import RefineConfig, refine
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
