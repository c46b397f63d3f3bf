"""What a robot stack installs: wire schema, codec, HTTP and Zenoh clients, point-cloud sources.

Imports and runs without torch. Units: metres, radians, quaternions (x, y, z, w).
"""
