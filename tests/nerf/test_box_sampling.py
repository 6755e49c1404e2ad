"""Box-restricted occupancy sampling (cpu preset) and the in-process allocator setting."""

import torch

from n3dr.nerf.samplers import OccupancyGrid, box_edges
from n3dr.nerf.trainer import tune_cpu_allocator


def test_box_edges_span_the_chord_and_flag_misses():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 5.0, -3.0], [0.2, 0.1, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    e, hit = box_edges(o, d, 1.0, 8, 0.05)
    assert hit.tolist() == [True, False, True]
    # exact chord ends (float32 round-off only): box faces z = ±1 from z = -3 → t in [2, 4]
    assert torch.allclose(e[0, [0, -1]], torch.tensor([2.0, 4.0]), atol=1e-5)
    # an origin inside the box starts at the near plane and leaves through x = 1
    assert torch.allclose(e[2, [0, -1]], torch.tensor([0.05, 0.8]), atol=1e-5)
    assert float((e[1, -1] - e[1, 0]).abs()) == 0.0  # a miss has zero length: no weight
    ej, _ = box_edges(o, d, 1.0, 8, 0.05, jitter=True, generator=torch.Generator().manual_seed(0))
    assert bool((ej[:, 1:] >= ej[:, :-1]).all())  # jittered edges stay sorted inside the chord
    # stratified jitter moves each edge within half an interval (0.25 here) but never out of the box
    assert float(ej[0, 0]) >= 2.0 - 1e-5 and float(ej[0, -1]) <= 4.0 + 1e-5
    assert float((ej[0] - e[0]).abs().max()) <= 0.125 + 1e-5


def test_box_grid_maps_scene_box_to_its_cells():
    g = OccupancyGrid(res=8, box_half=0.5)
    x = torch.tensor([[-0.49, -0.49, -0.49], [0.49, 0.49, 0.49], [0.0, 0.0, 0.0]])
    u = g.to_unit(x)
    assert torch.allclose(g.from_unit(u), x, atol=1e-6)
    assert g.cell_index(u).tolist() == [0, 8**3 - 1, (4 * 8 + 4) * 8 + 4]


def test_allocator_tuning_reports_success_on_glibc():
    assert tune_cpu_allocator() is True  # the dev machine and CI run glibc Linux
