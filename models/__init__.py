"""The learning core: superquadric geometry, poses, penetration, repulsion, networks, the
pipeline over them (:mod:`~sqpd.models.pipeline`), training and evaluation.

Knows nothing of HTTP or Zenoh. Units: metres, radians, quaternions (x, y, z, w). Importing this
package does not import torch.
"""

from pathlib import Path

#: The folder of the bundled checkpoints (``NAME.safetensors`` + ``NAME.json``).
BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "weights"
