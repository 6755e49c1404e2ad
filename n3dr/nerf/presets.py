"""Presets: every hyper-parameter of the NeRF in one flat dataclass (import-light, no torch).

* ``test``: seconds, for the test suite (tiny grid, few rays and samples).
* ``cpu``: 2 CPU cores, ≤ 10 minutes for a ~250-image 324×244 capture.
* ``gpu``: nerfacto-sized (16 levels, T = 2^19, 4096 rays, 256/96 + 48 samples, 30k steps).

Schedules run on *progress* ``p = max(step / max_iters, elapsed / max_minutes)``, so a run
stopped by its time budget still goes through its whole learning-rate and level schedule.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal


@dataclass(frozen=True)
class NerfParams:
    # hash grid of the main field
    n_levels: int = 16
    log2_table_size: int = 19
    base_res: int = 16
    max_res: int = 2048
    hidden_dim: int = 64
    hidden_dim_color: int = 64
    appearance_dim: int = 32
    geo_feat_dim: int = 15
    view_sh_degree: int = 4  # SH bands of the view direction fed to the colour MLP (4: 16 values; 1: view-independent colour)
    # sampling
    sampler: Literal["proposal", "occupancy"] = "proposal"
    n_prop_samples: tuple[int, ...] = (256, 96)
    n_field_samples: int = 48
    prop_n_levels: int = 5
    prop_log2_table_size: int = 17
    prop_max_res: tuple[int, ...] = (128, 256)
    prop_width: int = 16
    prop_update_every_max: int = 5
    prop_update_ramp_progress: float = 0.167
    anneal_progress: float = 0.033
    anneal_slope: float = 10.0
    occ_res: int = 128
    occ_candidates: int = 256
    occ_max_samples: int = 64
    occ_update_every: int = 16
    occ_update_fraction: float = 0.25
    occ_warmup_iters: int = 64
    occ_update_occupied: bool = False  # occupancy updates also re-estimate as many occupied cells (nerfacc)
    occ_box: float | None = None  # occupancy sampler: sample only inside ‖x‖∞ ≤ occ_box (None: whole ray)
    occ_spread: bool = True  # occupancy sampler: rays with too many occupied cells keep every s-th (else the first)
    occ_ert_transmittance: float = 0.0  # occupancy sampler, training: drop samples once T < this (0: off)
    occ_eval_subdivide: int = 1  # occupancy sampler, renders: split each sample interval in this many (finer quadrature)
    # unbounded mode (occupancy sampler with occ_box): also sample outside the box, in contracted space,
    # where a second occupancy grid over the contracted cube says something is (fox, the lab's room)
    occ_outer: bool = False
    occ_outer_res: int = 64
    occ_outer_candidates: int = 64
    occ_outer_max_samples: int = 16
    occ_outer_pdf: bool = False  # place the outer samples by the outer grid's density (transmittance-weighted) instead of spreading them
    occ_outer_near_frac: float = 0.5  # outer samples start at this fraction of the camera's distance to the centre
    # scene
    camera_distance: float = 2.0
    near: float = 0.05
    far: float = 1000.0
    background: Literal["mlp", "shells", "last_sample", "white", "black"] = "mlp"
    # background = "shells": radii of the background's spheres as multiples of camera_distance
    background_shells: tuple[float, ...] = (2.0, 4.0, 8.0)
    # optimisation
    rays_per_batch: int = 4096
    # instant-NGP's dynamic batch: when set, the rays of each step are resized so that a step
    # evaluates about this many field samples (rays_per_batch is the first step's)
    target_samples_per_batch: int | None = None
    max_rays_per_batch: int = 1 << 16
    max_iters: int = 30000
    max_minutes: float = 60.0
    lr: float = 1e-2
    lr_final: float = 1e-4
    lr_decay_progress: float = 6.67
    lr_hold_progress: float = 0.0  # the field lr stays at lr until this progress, then decays to lr_final
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    camera_lr: float = 1e-3
    camera_lr_final: float = 1e-4
    camera_lr_decay_progress: float = 0.167
    camera_prior_trans: float = 1e-2
    camera_prior_rot: float = 1e-3
    camera_opt_every: int = 1  # pose gradients every k-th step (they cost about half a CPU step)
    interlevel_weight: float = 1.0
    distortion_weight: float = 0.002
    c2f_start_levels: float | None = None
    c2f_end_progress: float = 0.3
    average_init_density: float = 0.01
    # share of each batch's rays drawn from the pixels whose ray crosses an occupied cell of the
    # occupancy grid (the object's pixels, refreshed every ray_focus_every steps) instead of from
    # all pixels; the rest stay uniform, so the background and empty space keep their gradients
    ray_focus: float = 0.0
    ray_focus_every: int = 256
    # evaluation and I/O
    eval_chunk: int = 1 << 15
    checkpoint_every_iters: int = 2000
    test_pose_refine_iters: int = 200
    max_width_px: int | None = 1600
    amp: bool = True
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NerfParams:
        d = dict(d)
        for k in ("n_prop_samples", "prop_max_res", "background_shells"):
            if k in d:
                d[k] = tuple(d[k])
        return NerfParams(**d)

    def with_(self, **kw) -> NerfParams:
        return replace(self, **kw)


GPU = NerfParams()

# The cpu preset as issue #14 found it (the benchmark's baseline, ``bench_nerf.py --baseline``),
# trained with camera_opt = "SO3xR3" and the camera-distance normalisation (fit_normalization).
CPU_ISSUE14_BASELINE = NerfParams(
    n_levels=12, log2_table_size=17, base_res=16, max_res=1024,
    hidden_dim=64, hidden_dim_color=64, appearance_dim=16,
    sampler="occupancy", n_prop_samples=(64, 32), n_field_samples=24,
    prop_n_levels=5, prop_log2_table_size=15, prop_max_res=(64, 128),
    occ_res=96, occ_candidates=192, occ_max_samples=48, occ_update_every=16,
    occ_update_fraction=0.03, occ_warmup_iters=48, occ_box=1.0,
    average_init_density=1.0,
    rays_per_batch=1536, max_iters=100000, max_minutes=9.0,
    lr_decay_progress=1.0, camera_lr=3e-4, camera_lr_final=3e-5, camera_lr_decay_progress=0.5,
    camera_opt_every=4, occ_ert_transmittance=1e-3,
    c2f_start_levels=4.0, c2f_end_progress=0.3,
    eval_chunk=1 << 13, checkpoint_every_iters=500, test_pose_refine_iters=60,
    max_width_px=324,
)

# what issue #14 changed, one measured change at a time (docs/nerf.md, "Ablations")
CPU = CPU_ISSUE14_BASELINE.with_(
    appearance_dim=0,  # no per-image embedding: the mean embedding matched no held-out view
    log2_table_size=19,  # fewer hash collisions on the fine levels
    occ_update_occupied=True, occ_update_fraction=0.1,  # the grid follows the field: fog leaves it fast
    # second pass (docs/nerf.md, "What each step learns"): a step traced 1536 rays but only ~6 k
    # samples once the grid had carved, so fixed costs (fused Adam over the 12.6 M table entries,
    # zeroing its gradient) dominated; and the field lr fell to 1e-3 by mid-run, while the fine
    # levels were still being unlocked
    target_samples_per_batch=16384,  # instant-NGP's dynamic batch: ~7-12 k rays per step once carved
    lr_final=3e-3,  # was 1e-4 over the run
    # third pass (docs/nerf.md, "Where the rays go"): ~85 % of uniformly drawn rays missed the
    # object; 90 % of each batch now comes from the occupancy grid's silhouette
    ray_focus=0.9,
    # fifth pass (docs/nerf.md, "A background with parallax"): the room's walls from where each ray
    # crosses three shells (2×, 4×, 8× the camera distance) instead of from its direction alone;
    # the lab's room at 3 min: 23.5 → 27.8 dB object, 19.2 → 25.2 dB full frame; printed (sky) a tie
    background="shells",
    # sixth pass (docs/nerf.md, "sixth pass: sampling along the ray"): 384 candidates per chord
    # (was 192) and renders — held-out views, exports — at twice that quadrature (each sample
    # interval split in 2 before T < 1e-4); printed at 10 min: 22.8 → 25.9 dB object
    occ_candidates=384, occ_max_samples=96, occ_eval_subdivide=2,
)

TEST = NerfParams(
    n_levels=8, log2_table_size=14, base_res=8, max_res=128,
    hidden_dim=32, hidden_dim_color=32, appearance_dim=4,
    sampler="proposal", n_prop_samples=(32, 16), n_field_samples=16,
    prop_n_levels=4, prop_log2_table_size=12, prop_max_res=(32, 64), prop_width=16,
    prop_update_ramp_progress=0.5, anneal_progress=0.2,
    occ_res=32, occ_candidates=96, occ_max_samples=32, occ_update_every=8,
    occ_update_fraction=0.5, occ_warmup_iters=16,
    rays_per_batch=512, max_iters=300, max_minutes=2.0,
    lr_decay_progress=3.0, camera_lr_decay_progress=1.0,
    eval_chunk=1 << 12, checkpoint_every_iters=100, test_pose_refine_iters=20,
    max_width_px=256, distortion_weight=0.0, lr=3e-2,
)

PRESETS: dict[str, NerfParams] = {"gpu": GPU, "cpu": CPU, "test": TEST}
