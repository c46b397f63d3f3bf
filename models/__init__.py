"""The learning core: superquadric geometry, poses, penetration metrics, repulsion and networks.

Knows nothing of HTTP or Zenoh. Units: metres, radians, quaternions (x, y, z, w).
"""
