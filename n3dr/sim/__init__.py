"""n3dr.sim — the virtual lab: simulated Crazyflies (CRTP over UDP) and AI-decks (CPX over TCP).

Public entry points: :class:`n3dr.sim.lab.VirtualLab`, :func:`n3dr.sim.lab.spawn_lab`,
:func:`n3dr.sim.dataset.render_orbit_capture`, :func:`n3dr.sim.dataset.render_nerf_dataset`,
:func:`n3dr.sim.scenes.scene_center_m`. See docs/sim.md.
"""

from n3dr.sim.errors import SimError

__all__ = ["SimError"]
