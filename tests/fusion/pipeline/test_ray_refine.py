"""``g2s refine LOG [LOG ...] --workers N``: the registrations on a local Ray cluster of 2 CPUs give the one-process
run's results, survive a killed worker and an interrupted driver, and without Ray the command runs in one process."""

import json
import logging
import os
import shutil
import signal
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.pipeline import ray_registration
from fusion.pipeline.ray_registration import Chunk, chunks, distributed
from fusion.pipeline.refine import RefineConfig, log_names, refine_logs
from fusion.pipeline.registration_cache import cache_path, cached_frames

CONFIG = RefineConfig(odometry="oxts", keyframe_every=2, max_frames=6)  # 3 keyframes a log
OPTIONS = ["--odometry", "oxts", "--every", "2", "--max-frames", "6"]
KEYFRAMES = [0, 2, 4]


@pytest.fixture(scope="module")
def logs(tiny_town, tmp_path_factory):
    """Two logs through the tiny town's map: its drive and a copy of it (with its date folder's calibration files)."""
    drive = tiny_town.drives[0]
    date = tmp_path_factory.mktemp("copy") / drive.parent.name
    date.mkdir()
    for calib in drive.parent.glob("calib_*.txt"):
        shutil.copy(calib, date)
    shutil.copytree(drive, date / drive.name)
    return [drive, date / drive.name], tiny_town.out / "map" / "orthophoto.tif"


@pytest.fixture(scope="module")
def one_process(logs, tmp_path_factory):
    """The two logs refined in this one process with torch on one thread, as each Ray worker runs (the same
    arithmetic; OpenCV's round-off still moves a heading by some 1e-9 rad from call to call): what Ray must reproduce."""
    import torch

    drives, ortho = logs
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = refine_logs(drives, ortho, tmp_path_factory.mktemp("one_process") / "out", None, CONFIG)
    finally:
        torch.set_num_threads(threads)
    assert [r.registered_now for r in results] == [len(KEYFRAMES)] * 2
    return drives, ortho, results


@pytest.fixture
def ray_cluster():
    """A local Ray cluster of 2 CPUs for one test, shut down after it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture
def no_ray_left():
    """For a test where refine starts its own cluster: it must have shut it down; shut down here all the same."""
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    yield ray
    was_up = ray.is_initialized()
    ray.shutdown()
    assert not was_up, "refine left its Ray cluster running"


def _worker_pids() -> dict[int, bool]:
    """The pids of this machine's Ray registration workers -> whether each is registering now (its process title)."""
    pids = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                title = f.read().split(b"\0")[0].decode(errors="replace").strip()
        except OSError:
            continue
        if title.startswith("ray::RegistrationWorker"):
            pids[int(entry)] = title.startswith("ray::RegistrationWorker.register")
    return pids


def _no_worker_left(timeout_s: float = 20.0) -> bool:
    """Wait until the workers of an earlier run have exited (Ray kills them asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while _worker_pids() and time.monotonic() < deadline:
        time.sleep(0.1)
    return not _worker_pids()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except OSError:
        return False


def test_chunks_cut_each_logs_pending_frames_log_by_log():
    assert chunks([[0, 2, 4, 6, 8], [], [1]], 2) == [Chunk(0, (0, 2)), Chunk(0, (4, 6)), Chunk(0, (8,)), Chunk(2, (1,))]
    assert not distributed(1, None) and not distributed(None, None) and distributed(2, None) and distributed(1, "auto")


def test_workers_below_one_is_a_usage_error_naming_the_option(tiny_town, tmp_path):
    drive, ortho = tiny_town.drives[0], tiny_town.out / "map" / "orthophoto.tif"
    result = CliRunner().invoke(app, ["refine", str(drive), "--map", str(ortho), "--out", str(tmp_path / "out"), "--workers", "0"])
    assert result.exit_code == 2 and "--workers" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_killed_worker_and_an_interrupted_driver_lose_nothing(one_process, ray_cluster, tmp_path, monkeypatch, caplog):
    """Two logs on 2 workers: the driver interrupted after its first chunk (of at most 2 frames), then rerun in chunks of 1
    frame, where a registering worker's process is SIGKILLed after the first chunk. Every frame ends cached, each counted
    once, and the fused trajectories are the one-process run's."""
    drives, ortho, expected = one_process
    caplog.set_level(logging.INFO, logger="fusion.pipeline.ray_registration")
    out = tmp_path / "ray"
    folders = [out / name for name in log_names(drives)]

    def interrupt(step, done, total):
        if step == ray_registration.PROGRESS_STEP and done > 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(ray_registration, "CHUNK_FRAMES", 2)
    with pytest.raises(KeyboardInterrupt):
        refine_logs(drives, ortho, out, None, CONFIG, progress=interrupt, workers=2)
    cached = sum(cached_frames(f) for f in folders)
    assert 1 <= cached < 2 * len(KEYFRAMES) - 1  # the chunk reported done, perhaps part of another
    assert not any((f / "fused.tum").exists() for f in folders)
    assert _no_worker_left()

    seen, killed = set(), []

    def kill_a_registering_worker(step, done, total):
        if step != ray_registration.PROGRESS_STEP:
            return
        pids = _worker_pids()
        seen.update(pids)
        if done > 0 and not killed:
            busy = [pid for pid, registering in pids.items() if registering] or list(pids)
            os.kill(busy[0], signal.SIGKILL)
            killed.append(busy[0])

    monkeypatch.setattr(ray_registration, "CHUNK_FRAMES", 1)  # >= 2 chunks left at the kill: the killed worker had work
    results = refine_logs(drives, ortho, out, None, CONFIG, progress=kill_a_registering_worker, workers=2)
    assert killed and not _alive(killed[0])
    assert len(seen) >= 3, f"no worker came back after the kill (pids seen: {sorted(seen)})"  # 2 workers + the restarted one
    assert sum(r.registered_now for r in results) == 2 * len(KEYFRAMES) - cached  # what the interrupted run cached is not redone
    for folder, result, alone in zip(folders, results, expected):
        assert all(cache_path(folder, i).is_file() for i in KEYFRAMES)
        assert len(result.measurements) == len(KEYFRAMES)
        np.testing.assert_allclose(result.poses, alone.poses, rtol=0, atol=1e-6)
        np.testing.assert_allclose(result.covariances, alone.covariances, rtol=1e-6, atol=1e-12)
    said = caplog.text
    assert "the Ray cluster this process had joined" in said and "2 workers" in said


@pytest.mark.slow
def test_joint_refine_on_the_local_cluster_the_command_starts_equals_one_process(one_process, no_ray_left, tmp_path, caplog):
    """``g2s refine A B --joint --workers 2``: a local cluster started by the command registers what the cache lacks
    (two of each log's three), says where it runs and how many workers it has, and gives the one-process joint trajectory."""
    drives, ortho, expected = one_process
    one_joint, ray_joint = tmp_path / "one_joint", tmp_path / "ray_joint"
    for target in (one_joint, ray_joint):  # the one-process registrations, refined again jointly: only the graph runs
        shutil.copytree(expected[0].out.parent, target)
        for config in target.glob("*/config.json"):
            config.unlink()
    wanted = refine_logs(drives, ortho, one_joint, None, CONFIG, joint=True)
    assert [r.registered_now for r in wanted] == [0, 0]
    for folder in ray_joint.iterdir():
        for i in KEYFRAMES[::2]:
            cache_path(folder, i).unlink()
    caplog.set_level(logging.INFO, logger="fusion.pipeline.ray_registration")
    args = ["refine", *map(str, drives), "--map", str(ortho), "--out", str(ray_joint), "--joint", "--workers", "2", *OPTIONS]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.output.count("registered 2 frames now, 1 from the cache") == 2
    assert "Ray's local cluster (ray.init(num_cpus=2))" in caplog.text and "2 workers" in caplog.text
    for name, alone in zip(log_names(drives), wanted):
        poses = np.loadtxt(ray_joint / name / "fused.tum")[:, 1:3]
        np.testing.assert_allclose(poses, alone.poses[:, :2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(
            np.loadtxt(ray_joint / name / "fused.tum"), np.loadtxt(one_joint / name / "fused.tum"), rtol=0, atol=1e-6
        )
    joint, alone_joint = (json.loads((folder / "joint.json").read_text()) for folder in (ray_joint, one_joint))
    assert joint["inputs"] == alone_joint["inputs"] and joint["drives_in_graph"] == alone_joint["drives_in_graph"] == 2
    np.testing.assert_allclose(joint["map_offset_m"], alone_joint["map_offset_m"], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_without_ray_the_command_runs_in_one_process_and_says_how_to_scale(one_process, tmp_path, monkeypatch):
    drives, ortho, expected = one_process
    out = tmp_path / "out"
    shutil.copytree(expected[0].out, out)  # the first log's one-process folder, less its config and one registration
    (out / "config.json").unlink()
    cache_path(out, KEYFRAMES[-1]).unlink()
    monkeypatch.setattr(ray_registration, "_import_ray", lambda: None)
    result = CliRunner().invoke(app, ["refine", str(drives[0]), "--map", str(ortho), "--out", str(out), "--workers", "2", *OPTIONS])
    assert result.exit_code == 0, result.output
    assert 'ray is not installed: registering in this one process; to spread the registrations over workers: pip install -e ".[ray]"' in (
        result.output
    )
    assert "Traceback" not in result.output and "registered 1 frames now, 2 from the cache" in result.output


@pytest.mark.slow
def test_refine_joins_an_existing_cluster_at_its_address(one_process, no_ray_left, tmp_path):
    """``g2s refine A B --ray-address HOST:PORT`` from a shell: a cluster started beforehand with ``ray start --head``
    (two CPUs on 127.0.0.1, Ray's token authentication with a token both sides are given) is joined, not started;
    the run says where it runs, registers every keyframe there and gives the one-process trajectories; the cluster is
    left running for its owner (stopped here)."""
    import secrets
    import socket
    import subprocess
    import sys
    from pathlib import Path

    drives, ortho, expected = one_process
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_AUTH_TOKEN_PATH", None)
    head = [str(bin_dir / "ray"), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
    started = subprocess.run([*head, "--include-dashboard=false"], capture_output=True, text=True, timeout=120, env=env)
    assert started.returncode == 0, started.stdout + started.stderr
    try:
        out = tmp_path / "joined"
        args = ["refine", *map(str, drives), "--map", str(ortho), "--out", str(out), "--ray-address", address, *OPTIONS]
        run = subprocess.run([str(bin_dir / "g2s"), *args], capture_output=True, text=True, timeout=300, env=env)
        said = run.stdout + run.stderr
        assert run.returncode == 0, said
        assert f"the Ray cluster at {address}" in said and "2 workers" in said, said
        assert said.count(f"registered {len(KEYFRAMES)} frames now") == 2, said
        for name, alone in zip(log_names(drives), expected):
            assert cached_frames(out / name) == len(KEYFRAMES)
            np.testing.assert_allclose(np.loadtxt(out / name / "fused.tum")[:, 1:3], alone.poses[:, :2], rtol=0, atol=1e-6)
        status = subprocess.run([str(bin_dir / "ray"), "status", "--address", address], capture_output=True, text=True, timeout=60, env=env)
        assert status.returncode == 0, status.stdout + status.stderr  # the command's exit left the cluster up
    finally:
        subprocess.run([str(bin_dir / "ray"), "stop", "--force"], capture_output=True, timeout=120, env=env)
