"""sqpd: pushing-dynamics prediction with superquadrics and penetration-free repulsion.

Sub-packages: ``sqpd.client`` (wire schema, clients, simulator; no torch), ``sqpd.models``
(geometry, networks, repulsion, training, evaluation) and ``sqpd.service`` (FastAPI and Zenoh).
Units everywhere: metres, radians, quaternions scalar-last (x, y, z, w).
"""

__version__ = "0.1.0"
