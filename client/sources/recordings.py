"""Recorded point clouds: npz folders, ROS 2 ``sensor_msgs/msg/PointCloud2`` in rosbag2 folders
and MCAP files, and PointCloud2 arriving on a Zenoh key in CDR (as ``zenoh-bridge-ros2dds``
publishes a ROS 2 topic: key = the topic without its leading ``/``, payload = the CDR bytes with
their 4-byte encapsulation header).

Clouds come out as (N, 3) float32 metres; PointCloud2 points are in the message's
``header.frame_id`` unless a ``sensor_to_base`` (4, 4) transform is given, then in the base
frame. NaN points (non-dense clouds) are dropped. The ``rosbags`` library (ROS 2 type store
``Stores.ROS2_HUMBLE``; no ROS install) and ``eclipse-zenoh`` are imported only when used.

npz folder format (one file per observation, read in name order): ``points`` (N, 3) metres,
base frame; optional ``push_start`` (3,) and ``push_direction`` (3,) (metres, base frame, the
push travels 0.10 m); every other array is ground truth (e.g. ``positions`` (K, 3),
``quaternions`` (K, 4) x, y, z, w, ``sizes`` (K, 3), ``exponents`` (K, 2)).
"""

from __future__ import annotations

import contextlib
import queue
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sqpd.client.schema import Push
from sqpd.client.sources.base import Frame, as_cloud

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
#: sensor_msgs/msg/PointField datatypes → numpy type codes.
_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

# ------------------------------------------------------------------------------ npz folders


def save_npz(path: str | Path, frame: Frame) -> Path:
    """Write ``frame`` in the npz folder format; returns the path."""
    arrays: dict[str, Any] = {"points": np.asarray(frame.points, dtype=np.float32)}
    if frame.push is not None:
        arrays["push_start"] = np.asarray(frame.push.start, dtype=np.float64)
        arrays["push_direction"] = np.asarray(frame.push.direction, dtype=np.float64)
    arrays.update({k: np.asarray(v) for k, v in frame.truth.items()})
    target = Path(path)
    np.savez(target, **arrays)
    return target if target.suffix == ".npz" else target.with_name(target.name + ".npz")


def read_npz_folder(folder: str | Path) -> Iterator[Frame]:
    """A :class:`Frame` per ``*.npz`` file of ``folder``, in name order."""
    for path in sorted(Path(folder).glob("*.npz")):
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        points = arrays.pop("points")
        start, direction = arrays.pop("push_start", None), arrays.pop("push_direction", None)
        push = None
        if start is not None and direction is not None:
            push = Push(start=start.tolist(), direction=direction.tolist())
        yield Frame(as_cloud(points), push=push, truth=arrays, source=path.name)


# ------------------------------------------------------------------------------ PointCloud2


def typestore() -> Any:
    """The rosbags type store of ROS 2 Humble."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def pointcloud2_to_points(msg: Any) -> NDArray[np.float32]:
    """(N, 3) float32 x, y, z of a ``sensor_msgs/msg/PointCloud2`` (float32 or float64
    fields, any point_step / row_step, either byte order); NaN points dropped.

    Raises:
        ValueError: when the message lacks an x, y or z field of a supported type.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise ValueError(f"PointCloud2 has no field(s) {missing}; fields: {sorted(fields)}")
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for name in "xyz":
        code = _POINTFIELD_TYPES.get(int(fields[name].datatype))
        if code not in ("f4", "f8"):
            raise ValueError(f"PointCloud2 field {name!r} has datatype {fields[name].datatype}")
        formats.append(order + code)
    dtype = np.dtype(
        {
            "names": ["x", "y", "z"],
            "formats": formats,
            "offsets": [int(fields[n].offset) for n in "xyz"],
            "itemsize": int(msg.point_step),
        }
    )
    width, height = int(msg.width), int(msg.height)
    raw = np.asarray(msg.data, dtype=np.uint8)
    rows = raw[: height * int(msg.row_step)].reshape(height, int(msg.row_step))
    packed = np.ascontiguousarray(rows[:, : width * int(msg.point_step)]).reshape(-1)
    records = packed.view(dtype)
    xyz = np.stack([records["x"], records["y"], records["z"]], axis=1)
    return as_cloud(xyz)


def points_to_pointcloud2(
    points: ArrayLike, frame_id: str = "base", stamp_ns: int = 0, store: Any = None
) -> Any:
    """A dense, unorganised ``sensor_msgs/msg/PointCloud2`` (x, y, z float32, little-endian,
    point_step 12) of (N, 3) points in metres."""
    ts = store if store is not None else typestore()
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    PointCloud2 = ts.types[POINTCLOUD2]
    PointField = ts.types["sensor_msgs/msg/PointField"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    header = Header(
        stamp=Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
        frame_id=frame_id,
    )
    return PointCloud2(
        header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
        point_step=12, row_step=12 * len(pts), data=pts.view(np.uint8).reshape(-1),
        is_dense=True,
    )  # fmt: skip


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _to_base(points: NDArray[np.float32], sensor_to_base: ArrayLike | None) -> NDArray[np.float32]:
    if sensor_to_base is None:
        return points
    t = np.asarray(sensor_to_base, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"sensor_to_base must be 4 x 4, got {t.shape}")
    return as_cloud(points.astype(np.float64) @ t[:3, :3].T + t[:3, 3])


def cdr_to_frame(
    payload: bytes, sensor_to_base: ArrayLike | None = None, store: Any = None, source: str = ""
) -> Frame:
    """A :class:`Frame` from a CDR-serialised PointCloud2 (with its encapsulation header)."""
    ts = store if store is not None else typestore()
    msg = ts.deserialize_cdr(payload, POINTCLOUD2)
    frame_id = "base" if sensor_to_base is not None else str(msg.header.frame_id)
    points = _to_base(pointcloud2_to_points(msg), sensor_to_base)
    return Frame(points, stamp_ns=_stamp_ns(msg), frame_id=frame_id, source=source)


def read_rosbag(
    path: str | Path,
    topics: Sequence[str] | None = None,
    sensor_to_base: ArrayLike | None = None,
) -> Iterator[Frame]:
    """A :class:`Frame` per PointCloud2 message of a rosbag2 folder (sqlite3 or MCAP storage)
    or a bare ``.mcap`` / ``.db3`` file, in time order.

    Args:
        path: the bag folder (with ``metadata.yaml``) or the storage file.
        topics: topics to read (None: every PointCloud2 topic).
        sensor_to_base: (4, 4) transform from the messages' frame to the base frame.
    """
    from rosbags.highlevel import AnyReader

    store = typestore()
    with AnyReader([Path(path)], default_typestore=store) as reader:
        connections = [
            c for c in reader.connections
            if c.msgtype == POINTCLOUD2 and (topics is None or c.topic in topics)
        ]  # fmt: skip
        if not connections:
            return
        for connection, _, raw in reader.messages(connections=connections):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            frame_id = "base" if sensor_to_base is not None else str(msg.header.frame_id)
            yield Frame(
                _to_base(pointcloud2_to_points(msg), sensor_to_base),
                stamp_ns=_stamp_ns(msg), frame_id=frame_id, source=connection.topic,
            )  # fmt: skip


def write_rosbag(
    path: str | Path,
    clouds: Iterable[tuple[int, ArrayLike]],
    topic: str = "/points",
    frame_id: str = "base",
    storage: Literal["sqlite3", "mcap"] = "sqlite3",
) -> Path:
    """Write ``(stamp_ns, points (N, 3) metres)`` pairs as PointCloud2 messages on ``topic``
    into a new rosbag2 folder ``path`` (sqlite3 or MCAP storage). Returns ``path``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    target = Path(path)
    with Writer(target, version=9, storage_plugin=plugin) as writer:
        connection = writer.add_connection(topic, POINTCLOUD2, typestore=store)
        for stamp, points in clouds:
            msg = points_to_pointcloud2(points, frame_id, stamp, store)
            writer.write(connection, stamp, store.serialize_cdr(msg, POINTCLOUD2))
    return target


# ---------------------------------------------------------------------------------- Zenoh


class ZenohPointCloudSource:
    """PointCloud2 messages (CDR) arriving on a Zenoh key, e.g. from ``zenoh-bridge-ros2dds``
    (ROS 2 topic ``/camera/points`` → key ``camera/points``, or with the bridge's namespace in
    front). Iterate it, or call :meth:`next_frame`.

    Args:
        key: the key expression to subscribe to.
        session: an open Zenoh session (see :func:`sqpd.client.zenoh_client.open_session`);
            when None one is opened with ``endpoints`` and ``mode`` and closed by
            :meth:`close`.
        sensor_to_base: (4, 4) transform from the messages' frame to the base frame.
        maxsize: frames buffered before the oldest are dropped (0: unbounded).
    """

    def __init__(
        self,
        key: str,
        *,
        session: Any = None,
        endpoints: Sequence[str] = ("tcp/127.0.0.1:7447",),
        mode: Literal["peer", "client"] = "peer",
        sensor_to_base: ArrayLike | None = None,
        maxsize: int = 16,
    ) -> None:
        from sqpd.client.zenoh_client import open_session

        self.key = key
        self.sensor_to_base = sensor_to_base
        self._store = typestore()
        self._own = session is None
        self.session = session if session is not None else open_session(endpoints, mode)
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize)
        self._subscriber = self.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:  # a Zenoh thread: hand off only
        item = (str(sample.key_expr), bytes(sample.payload.to_bytes()))
        while True:
            try:
                self._inbox.put_nowait(item)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._inbox.get_nowait()  # drop the oldest

    def next_frame(self, timeout: float | None = None) -> Frame:
        """The next frame (blocks up to ``timeout`` s; ``queue.Empty`` after it)."""
        key, payload = self._inbox.get(timeout=timeout)
        return cdr_to_frame(payload, self.sensor_to_base, self._store, source=key)

    def __iter__(self) -> Iterator[Frame]:
        while True:
            yield self.next_frame()

    def close(self) -> None:
        self._subscriber.undeclare()
        if self._own:
            self.session.close()

    def __enter__(self) -> ZenohPointCloudSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
