"""Point-cloud sources: npz folders, rosbag2 (sqlite3) and MCAP written with rosbags, CDR
PointCloud2 on a real Zenoh key, a synthetic depth image of a table and a box; and importing the
client without torch."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client.schema import Push
from sqpd.client.sim.camera import Extrinsics, Intrinsics
from sqpd.client.sources import Frame
from sqpd.client.sources.depth_camera import DepthCamera, depth_to_points
from sqpd.client.sources.recordings import (
    POINTCLOUD2,
    ZenohPointCloudSource,
    read_npz_folder,
    read_rosbag,
    save_npz,
    typestore,
    write_rosbag,
)
from sqpd.client.zenoh_client import open_session
from tests.service.helpers import free_port

pytestmark = pytest.mark.timeout(60)


def _cloud(seed: int, n: int = 100) -> NDArray[np.float32]:
    return np.random.default_rng(seed).uniform(-0.3, 0.3, (n, 3)).astype(np.float32)


def _padded_message(points: NDArray[np.float32], stamp_ns: int) -> object:
    """A PointCloud2 built by hand: x, y, z float32 plus 4 bytes of intensity (point_step 16),
    one NaN point (not dense)."""
    ts = typestore()
    pts = np.concatenate([points, [[np.nan, np.nan, np.nan]]]).astype("<f4")
    rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["i"] = pts[:, 0], pts[:, 1], pts[:, 2], 7.0
    Field = ts.types["sensor_msgs/msg/PointField"]
    fields = [Field(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyzi")]
    header = ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9
        ),
        frame_id="camera",
    )
    return ts.types[POINTCLOUD2](
        header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
        point_step=16, row_step=16 * len(pts), data=rec.view(np.uint8).reshape(-1), is_dense=False,
    )  # fmt: skip


def test_npz_folder_round_trip(tmp_path: Path) -> None:
    push = Push(start=(0.3, -0.1, 0.26), direction=(0.0, 1.0, 0.0))
    for i in range(3):
        truth = {"positions": np.full((2, 3), i, np.float64)}
        save_npz(tmp_path / f"{i:03d}.npz", Frame(_cloud(i), push=push, truth=truth))
    frames = list(read_npz_folder(tmp_path))
    assert [f.source for f in frames] == ["000.npz", "001.npz", "002.npz"]
    np.testing.assert_array_equal(frames[1].points, _cloud(1))
    assert frames[2].push == push
    np.testing.assert_array_equal(frames[2].truth["positions"], np.full((2, 3), 2.0))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2_and_mcap_written_with_rosbags(tmp_path: Path, storage: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = typestore()
    bag = tmp_path / "bag"
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(bag, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection("/camera/points", POINTCLOUD2, typestore=ts)
        other = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(3):
            stamp = 1_000_000_000 + i
            writer.write(
                conn, stamp, ts.serialize_cdr(_padded_message(_cloud(i), stamp), POINTCLOUD2)
            )
            msg = ts.types["std_msgs/msg/String"](data="hi")
            writer.write(other, stamp, ts.serialize_cdr(msg, "std_msgs/msg/String"))
    shift = np.eye(4)
    shift[:3, 3] = (1.0, 0.0, 0.0)
    paths = [bag] + (sorted(bag.glob("*.mcap")) if storage == "mcap" else [])
    assert len(paths) == (2 if storage == "mcap" else 1)
    for path in paths:  # the bag folder, and for MCAP the bare .mcap file too
        frames = list(read_rosbag(path, sensor_to_base=shift))
        assert len(frames) == 3
        assert [f.stamp_ns for f in frames] == [1_000_000_000 + i for i in range(3)]
        for i, frame in enumerate(frames):
            assert frame.points.dtype == np.float32
            assert frame.points.shape == (100, 3)
            expected = _cloud(i) + np.array([1.0, 0.0, 0.0])
            np.testing.assert_allclose(frame.points, expected, atol=1e-6)
            assert frame.frame_id == "base"
            assert frame.source == "/camera/points"
    # The writer helper round-trips too, in the message's own frame.
    out = write_rosbag(tmp_path / "out", [(5, _cloud(9))], storage=storage, frame_id="lidar")  # type: ignore[arg-type]
    (frame,) = read_rosbag(out)
    np.testing.assert_array_equal(frame.points, _cloud(9))
    assert frame.frame_id == "lidar"


def test_cdr_pointcloud2_on_a_real_zenoh_key() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = open_session([], "peer", listen=[endpoint])  # stands in for zenoh-bridge-ros2dds
    try:
        payload = typestore().serialize_cdr(_padded_message(_cloud(4), 42), POINTCLOUD2)
        with ZenohPointCloudSource("camera/points", endpoints=[endpoint]) as source:
            deadline = time.monotonic() + 15
            frame = None
            while frame is None and time.monotonic() < deadline:
                bridge.put("camera/points", bytes(payload))
                try:
                    frame = source.next_frame(timeout=0.5)
                except Exception:  # queue.Empty: not connected yet
                    frame = None
        assert frame is not None, "no PointCloud2 arrived"
        np.testing.assert_allclose(frame.points, _cloud(4), atol=0)
        assert frame.stamp_ns == 42
        assert frame.frame_id == "camera"
        assert frame.source == "camera/points"
    finally:
        bridge.close()


# --------------------------------------------------------------------------- depth camera

TABLE = 0.243
BOX_TOP = TABLE + 0.06
BOX = ((0.35, 0.45), (-0.04, 0.06))  # x, y footprint, metres


def _synthetic_depth(intr: Intrinsics, ext: Extrinsics) -> NDArray[np.float64]:
    """z-depths (H, W) of a camera looking down at a table plane with a box on it (top face
    only: the camera looks straight down)."""
    u, v = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
    cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    world = cam @ np.array(ext.rotation).T
    origin = np.array(ext.position)
    depth: NDArray[np.float64] = (TABLE - origin[2]) / world[..., 2]  # t is the z-depth
    t_top = (BOX_TOP - origin[2]) / world[..., 2]
    hit = origin + world * t_top[..., None]
    on_box = (
        (hit[..., 0] >= BOX[0][0]) & (hit[..., 0] <= BOX[0][1])
        & (hit[..., 1] >= BOX[1][0]) & (hit[..., 1] <= BOX[1][1])
    )  # fmt: skip
    depth[on_box] = t_top[on_box]
    depth[0, :5] = 0.0  # some pixels without a return
    return depth


@pytest.mark.parametrize("table_z", [None, TABLE])
def test_depth_image_of_a_plane_and_a_box(table_z: float | None) -> None:
    intr = Intrinsics.from_hfov(160, 120, 60.0)
    ext = Extrinsics.look((0.4, 0.0, 0.9), (0.0, 0.0, -1.0), up=(1.0, 0.0, 0.0))
    depth = _synthetic_depth(intr, ext)
    raw = depth_to_points(depth, intr, ext, pixel_offset=0.5)
    assert len(raw) == depth.size - 5
    assert np.isclose(raw[:, 2].min(), TABLE, atol=1e-5)
    camera = DepthCamera(
        intr, ext, table_z=table_z, pixel_offset=0.5,
        crop_min=(0.15, -0.25, TABLE - 0.01), crop_max=(0.65, 0.25, 0.5),
    )  # fmt: skip
    cloud = camera.cloud(depth)
    assert cloud.dtype == np.float32
    assert cloud.ndim == 2
    assert cloud.shape[1] == 3
    assert len(cloud) > 100
    np.testing.assert_allclose(cloud[:, 2], BOX_TOP, atol=1e-4)  # only the box top is left
    assert cloud[:, 0].min() >= BOX[0][0] - 1e-4
    assert cloud[:, 0].max() <= BOX[0][1] + 1e-4
    assert cloud[:, 1].min() >= BOX[1][0] - 1e-4
    assert cloud[:, 1].max() <= BOX[1][1] + 1e-4
    if table_z is None:
        assert camera.last_plane is not None
        assert camera.last_plane.normal[2] > 0.999
        assert np.isclose(camera.last_plane.z_at(0.4, 0.0), TABLE, atol=1e-4)
    # A RealSense-style uint16 millimetre image gives the same box top within a millimetre.
    mm = DepthCamera(intr, ext, depth_scale=0.001, table_z=TABLE, pixel_offset=0.5, n_points=256)
    small = mm.cloud(np.round(depth * 1000).astype(np.uint16))
    assert small.shape == (256, 3)
    np.testing.assert_allclose(small[:, 2], BOX_TOP, atol=1e-3)


def test_client_imports_without_torch() -> None:
    code = (
        "import sys\n"
        "sys.modules['torch'] = None\n"
        "import sqpd.client\n"
        "from sqpd.client import SqpdClient, AsyncSqpdClient, SqpdError, RetryPolicy, ZenohClient\n"
        "import sqpd.client.http, sqpd.client.zenoh_client\n"
        "import sqpd.client.sources, sqpd.client.sources.depth_camera\n"
        "import sqpd.client.sources.recordings as r\n"
        "r.typestore()\n"
        "SqpdClient('http://127.0.0.1:9').close()\n"
        "bad = [m for m in sys.modules if m.startswith(('sqpd.models', 'sqpd.service'))]\n"
        "assert not bad, bad\n"
        "assert 'mujoco' not in sys.modules\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
