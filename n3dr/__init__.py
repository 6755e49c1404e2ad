"""n3dr: autonomous 3D scanning of small static objects with Crazyflie drones.

The package is layered by granularity; imports only point downward:

math (``geometry``) → components (``link``, ``sim``, ``nearrt``, ``planning``, ``nerf``)
→ pipelines (``fusion``, ``evaluate``) → daemon (``mission``) → CLI (``cli``).
"""

__version__ = "0.1.0"
