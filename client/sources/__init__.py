"""Point-cloud sources for the sqpd clients: depth cameras, recordings (npz folders, rosbag2 /
MCAP files, PointCloud2 over Zenoh).

Every source yields :class:`Frame` objects: an (N, 3) float32 cloud in metres in the robot base
frame, and where the source knows them the push and the ground truth. Nothing here imports
torch; ``rosbags`` and ``eclipse-zenoh`` are imported only by the functions that need them.
"""

from __future__ import annotations

from sqpd.client.sources.base import Frame, as_cloud

__all__ = ["Frame", "as_cloud"]
