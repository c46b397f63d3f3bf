"""MuJoCo pushing simulator, ray-cast depth camera and the on-disk pushing dataset.

Conventions used throughout: the world frame is the robot base frame, positions are in metres,
quaternions are scalar-last (x, y, z, w), the table top is the plane z = 0.243.

``mujoco`` is imported only by the modules that need it (``world``, ``camera``, ``push``,
``episode``, ``generate``); ``objects``, ``dataset_format`` and ``cli`` import without it.
Nothing here imports torch.
"""
