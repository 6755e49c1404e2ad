"""Training loop: named parameter groups, schedules, checkpoints + resume, NaN guard, budget.

Run folder layout::

    RUN_DIR/run.json                 params, config, scene normalisation, dataset source
    RUN_DIR/checkpoints/step_*.pt    model + optimisers + step + elapsed (last two kept)
    RUN_DIR/transforms.json          refined training poses (OpenGL, world frame)

Checkpoints hold tensors and plain Python values only and are read with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from n3dr.errors import InputError, N3drError
from n3dr.geometry import CameraIntrinsics, opencv_to_opengl
from n3dr.nerf.camera_opt import resolve_camera_opt
from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import ImageSet, SceneNormalization, camera_directions, fit_normalization
from n3dr.nerf.model import NerfModel, RayGenerator
from n3dr.nerf.presets import PRESETS, NerfParams
from n3dr.session import atomic_write_bytes, atomic_write_json


class TrainingDivergedError(N3drError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


def resolve_params(cfg: NerfConfig) -> NerfParams:
    """The preset's parameters with the config's explicit overrides applied."""
    p = PRESETS[cfg.preset]
    kw: dict = {}
    if cfg.max_minutes is not None:
        kw["max_minutes"] = cfg.max_minutes
    if cfg.max_iters is not None:
        kw["max_iters"] = cfg.max_iters
    if cfg.sampler != "preset":
        kw["sampler"] = cfg.sampler
    if cfg.rays_per_batch is not None:
        kw["rays_per_batch"] = cfg.rays_per_batch
    if cfg.max_width_px is not None:
        kw["max_width_px"] = cfg.max_width_px
    if not cfg.coarse_to_fine:
        kw["c2f_start_levels"] = None
    return p.with_(**kw) if kw else p


def pick_device(cfg: NerfConfig) -> torch.device:
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise InputError("nerf.device=cuda but no CUDA device is visible")
        return torch.device("cuda")
    return torch.device("cpu")


@dataclass
class ImageTensors:
    """An image set on the device: uint8 images (N, H, W, 3) and its ray generator."""

    images: torch.Tensor
    rays: RayGenerator
    masks: torch.Tensor | None
    intrinsics: list[CameraIntrinsics]
    file_paths: list[str]

    @property
    def n(self) -> int:
        return int(self.images.shape[0])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])


def make_ray_generator(T_norm: np.ndarray, cams: list[CameraIntrinsics], device) -> RayGenerator:
    """Ray generator for normalised OpenCV poses (N, 4, 4) with one direction map per distinct camera."""
    keys: dict[tuple, int] = {}
    maps: list[np.ndarray] = []
    index = []
    for c in cams:
        k = (c.width, c.height, c.fx, c.fy, c.cx, c.cy, tuple(c.dist))
        if k not in keys:
            keys[k] = len(maps)
            maps.append(camera_directions(c))
        index.append(keys[k])
    shapes = {m.shape for m in maps}
    if len(shapes) != 1:
        raise InputError("cameras rendered together must share one image size")
    return RayGenerator(
        torch.from_numpy(np.asarray(T_norm)[:, :3, :4]).float(),
        torch.from_numpy(np.stack(maps)),
        torch.tensor(index),
    ).to(device)


def to_tensors(s: ImageSet, norm: SceneNormalization, device) -> ImageTensors:
    rays = make_ray_generator(norm.poses_to_norm(s.T_world_cam), s.intrinsics, device)
    masks = None if s.masks is None else torch.from_numpy(s.masks).to(device)
    return ImageTensors(torch.from_numpy(s.images).to(device), rays, masks, s.intrinsics, s.file_paths)


@torch.no_grad()
def focus_pixels(model: NerfModel, data: ImageTensors, camera_opt, stride: int = 4,
                 chunk: int = 1 << 15) -> torch.Tensor:
    """Flat indices (M,) int32 (``(img * H + v) * W + u``) of the pixels whose ray crosses an
    occupied cell of the model's occupancy grid: the object's pixels as the grid sees them now.

    Traced on a grid of every ``stride``-th pixel (its centre) of every image, the low-resolution
    mask grown by one cell, so a pixel counts when a ray within about ``stride`` pixels of it hits.
    """
    H, W = data.hw
    dev = data.images.device
    hs, ws = -(-H // stride), -(-W // stride)
    vv, uu = torch.meshgrid(torch.arange(hs, device=dev), torch.arange(ws, device=dev), indexing="ij")
    vv = (vv.reshape(-1) * stride + stride // 2).clamp_max(H - 1)
    uu = (uu.reshape(-1) * stride + stride // 2).clamp_max(W - 1)
    low = torch.zeros(data.n, hs * ws, dtype=torch.bool, device=dev)
    per = max(chunk // (hs * ws), 1)
    for i0 in range(0, data.n, per):
        imgs = torch.arange(i0, min(i0 + per, data.n), device=dev)
        img = imgs[:, None].expand(-1, hs * ws).reshape(-1)
        o, d = data.rays.rays(img, vv.repeat(imgs.numel()), uu.repeat(imgs.numel()), camera_opt)
        low[i0:i0 + imgs.numel()] = model.hits_occupied(o.detach(), d.detach()).reshape(imgs.numel(), -1)
    low = torch.nn.functional.max_pool2d(low.reshape(data.n, 1, hs, ws).float(), 3, 1, 1)[:, 0] > 0
    full = low.repeat_interleave(stride, 1).repeat_interleave(stride, 2)[:, :H, :W]
    return full.reshape(-1).nonzero().squeeze(-1).to(torch.int32)


def dataset_meta(s: ImageSet) -> dict:
    """The dataset's ``"n3dr"`` metadata block (interface 6), or {} when it has none."""
    return s.meta if isinstance(s.meta, dict) else {}


def resolve_unbounded(mode: str, params: NerfParams, data: ImageTensors, generator: torch.Generator,
                      meta: dict | None = None, n_rays: int = 8192) -> bool:
    """Whether to sample outside the object box (unbounded mode) for ``nerf.unbounded = mode``.

    Only the occupancy sampler with an object box (``occ_box``) has the mode. ``"auto"`` decides
    from the scene bounds and the cameras: off when the dataset bounds its object (the n3dr
    block's ``object_radius_m`` / ``object_bbox_m``: the box is the object's, the object is what
    is scanned and measured, and the background network covers the rest); otherwise (a plain
    COLMAP / instant-NGP capture such as fox, where nothing says what matters) on when the
    cameras see past the box, i.e. some of ``n_rays`` random training rays miss it.
    """
    if params.sampler != "occupancy" or params.occ_box is None:
        return False
    if mode != "auto":
        return mode == "on"
    if meta and ("object_radius_m" in meta or "object_bbox_m" in meta):
        return False
    from n3dr.nerf.samplers import box_edges

    H, W = data.hw
    img = torch.randint(0, data.n, (n_rays,), generator=generator)
    v = torch.randint(0, H, (n_rays,), generator=generator)
    u = torch.randint(0, W, (n_rays,), generator=generator)
    dev = data.rays.poses.device
    with torch.no_grad():
        o, d = data.rays.rays(img.to(dev), v.to(dev), u.to(dev), None)
        _, hit = box_edges(o, d, params.occ_box, 1, params.near)
    return bool((~hit).any())


def tune_cpu_allocator() -> bool:
    """Serve big tensors from the glibc heap instead of fresh mmaps (``MALLOC_MMAP_MAX_=0``).

    Every step frees and re-allocates tens of MB of activations; with mmap each one page-faults
    again (about 2x slower in eager mode on 2 cores). ``mallopt`` applies it in-process, so the
    CLI needs no environment variable. Returns False where glibc is absent (no effect).
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4
        ok = libc.mallopt(m_mmap_max, 0) == 1
        libc.mallopt(m_trim_threshold, 1 << 30)  # keep freed heap memory for the next step
        return ok
    except (OSError, AttributeError):  # pragma: no cover - non-glibc platforms
        return False


def make_adam(params: list, lr: float, betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.Optimizer:
    """Adam (eps 1e-15, nerfacto's) with the fused kernel where this torch build has it."""
    try:
        return torch.optim.Adam(params, lr=lr, betas=betas, eps=1e-15, fused=True)
    except (RuntimeError, TypeError, ValueError):  # pragma: no cover - older torch / devices
        return torch.optim.Adam(params, lr=lr, betas=betas, eps=1e-15)


def exp_decay(lr0: float, lr1: float, x: float) -> float:
    """Log-linear decay from lr0 (x = 0) to lr1 (x ≥ 1)."""
    x = min(max(x, 0.0), 1.0)
    return math.exp(math.log(lr0) * (1.0 - x) + math.log(lr1) * x)


def next_batch_rays(n_rays: int, n_samples: int, target_samples: int, max_rays: int, min_rays: int = 256) -> int:
    """Rays of the next step so that it evaluates about ``target_samples`` field samples (instant-NGP).

    The step just taken traced ``n_rays`` rays with ``n_samples`` samples; the change per step is
    limited to a factor 2 either way so that one odd batch does not swing the next.
    """
    per_ray = max(n_samples, 1) / max(n_rays, 1)
    want = target_samples / per_ray
    return int(min(max(want, n_rays / 2.0, min_rays), 2.0 * n_rays, max_rays))


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


class Trainer:
    """Trains a :class:`NerfModel` on an image set into ``run_dir``.

    ``callbacks`` are called as ``cb(trainer, step)`` after every optimiser step.
    """

    def __init__(self, train: ImageSet, cfg: NerfConfig, run_dir: Path, *, params: NerfParams | None = None,
                 console: Console | None = None, callbacks: list[Callable[[Trainer, int], None]] | None = None,
                 source: str = "", normalization: SceneNormalization | None = None) -> None:
        self.cfg = cfg
        self.params = params or resolve_params(cfg)
        self.run_dir = Path(run_dir)
        self.console = console or Console(stderr=True)
        self.callbacks = callbacks or []
        self.device = pick_device(cfg)
        if self.device.type == "cpu":
            tune_cpu_allocator()
            from n3dr.nerf.cpu_kernels import hashgrid_ext

            hashgrid_ext()  # build/load the CPU kernel now, not on the training clock
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.dev_gen = torch.Generator(device=self.device).manual_seed(cfg.seed + 1)
        self.norm = normalization or fit_normalization(train.T_world_cam, self.params.camera_distance)
        self.train_set = train
        self.data = to_tensors(train, self.norm, self.device)
        self.unbounded = resolve_unbounded(cfg.unbounded, self.params, self.data,
                                           torch.Generator().manual_seed(cfg.seed + 11), dataset_meta(train))
        if self.unbounded != self.params.occ_outer:
            self.params = self.params.with_(occ_outer=self.unbounded)
        # "auto" → off for exact poses, else SO3xR3 (the n3dr block of transforms.json, interface 6)
        self.camera_opt_mode = resolve_camera_opt(cfg.camera_opt, dataset_meta(train))
        self.model = NerfModel(self.params, self.data.n, self.camera_opt_mode).to(self.device)
        self.model.camera_opt.set_reference_rotations(self.data.rays.poses)
        p = self.params
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        for name, params_ in self.model.param_groups().items():
            lr = p.camera_lr if name == "camera_opt" else p.lr
            self.optimizers[name] = make_adam(params_, lr, (p.adam_beta1, p.adam_beta2))
        self.focus_idx: torch.Tensor | None = None  # ray_focus: the object's pixels (refreshed in training)
        self.focus_step = 0  # the step focus_idx was traced at
        self.step = 0
        self.n_rays = p.rays_per_batch  # rays of the next step (dynamic with target_samples_per_batch)
        self.elapsed_s = 0.0
        self.source = source
        self.last_checkpoint: Path | None = None
        self.use_amp = self.device.type == "cuda" and p.amp
        self.paused_s = 0.0  # time callbacks spent on their own work (evaluation), off the budget

    # -- schedules ------------------------------------------------------------------
    def progress(self) -> float:
        p = self.params
        return max(self.step / p.max_iters, self.elapsed_s / (60.0 * p.max_minutes))

    def _apply_schedules(self, prog: float) -> None:
        p = self.params
        for name, opt in self.optimizers.items():
            if name == "camera_opt":
                lr = exp_decay(p.camera_lr, p.camera_lr_final, prog / p.camera_lr_decay_progress)
            else:
                x = max(prog - p.lr_hold_progress, 0.0) / max(p.lr_decay_progress - p.lr_hold_progress, 1e-9)
                lr = exp_decay(p.lr, p.lr_final, x)
            for g in opt.param_groups:
                g["lr"] = lr
        if p.c2f_start_levels is not None:
            L = p.n_levels
            lv = p.c2f_start_levels + (L - p.c2f_start_levels) * min(prog / p.c2f_end_progress, 1.0)
            self.model.set_coarse_to_fine(lv if lv < L else None)

    # -- checkpoints ----------------------------------------------------------------
    @property
    def ckpt_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def write_run_json(self) -> None:
        meta = {
            "params": self.params.to_dict(),
            "config": self.cfg.model_dump(),
            "normalization": self.norm.to_dict(),
            "n_images": self.data.n,
            "camera_opt": self.camera_opt_mode,
            "source": self.source,
            "train_cameras": [c.to_dict() for c in self.data.intrinsics],
            "train_files": self.data.file_paths,
        }
        atomic_write_json(self.run_dir / "run.json", meta)

    def save_checkpoint(self) -> Path:
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        state = {
            "model": self.model.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "rng": self.gen.get_state(),
            "n_rays": self.n_rays,
        }
        path = self.ckpt_dir / f"step_{self.step:07d}.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        for old in sorted(self.ckpt_dir.glob("step_*.pt"))[:-2]:
            old.unlink()
        self.last_checkpoint = path
        return path

    def load_checkpoint(self, path: Path) -> None:
        state = torch.load(path, map_location=self.device, weights_only=True)
        self.model.load_state_dict(state["model"])
        for k, o in self.optimizers.items():
            if k in state["optimizers"]:
                o.load_state_dict(state["optimizers"][k])
        self.step = int(state["step"])
        self.elapsed_s = float(state["elapsed_s"])
        self.gen.set_state(state["rng"])
        self.n_rays = int(state.get("n_rays", self.n_rays))
        self.last_checkpoint = path

    def maybe_resume(self) -> bool:
        ck = latest_checkpoint(self.run_dir)
        if ck is None or not self.cfg.resume:
            return False
        self.load_checkpoint(ck)
        self.console.print(f"resumed from {ck.name} (step {self.step})")
        return True

    # -- training -------------------------------------------------------------------
    def sample_batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pixels (img, v, u) (n,) of the next batch: uniform, or ``ray_focus`` of them on the object."""
        H, W = self.data.hw
        img = torch.randint(0, self.data.n, (n,), generator=self.gen)
        v = torch.randint(0, H, (n,), generator=self.gen)
        u = torch.randint(0, W, (n,), generator=self.gen)
        if self.focus_idx is not None and self.focus_idx.numel():
            k = int(round(n * self.params.ray_focus))
            flat = self.focus_idx[torch.randint(0, self.focus_idx.numel(), (k,), generator=self.gen)].long()
            img[:k], v[:k], u[:k] = flat // (H * W), (flat // W) % H, flat % W
        return img.to(self.device), v.to(self.device), u.to(self.device)

    def train_step(self) -> dict[str, float]:
        p = self.params
        prog = self.progress()
        self._apply_schedules(prog)
        img, v, u = self.sample_batch(self.n_rays)
        target = self.data.images[img, v, u].float() / 255.0
        cam_opt = self.model.camera_opt if self.model.camera_opt.mode != "off" else None
        # pose gradients flow through every sample position (about half the step's cost on the
        # CPU): take them every ``camera_opt_every`` steps; other steps use the refined poses as is
        cam_grad = cam_opt is not None and self.step % max(p.camera_opt_every, 1) == 0
        n_every = round(1 + (p.prop_update_every_max - 1) * min(prog / p.prop_update_ramp_progress, 1.0))
        update_props = self.step % max(n_every, 1) == 0
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.use_amp):
            with torch.set_grad_enabled(cam_grad):
                o, d = self.data.rays.rays(img, v, u, cam_opt)
            out = self.model.render_rays(o, d, img, progress=prog, train=True, generator=self.dev_gen,
                                         update_props=update_props)
            terms = self.model.losses(out, target, with_interlevel=update_props)
            if cam_grad:
                terms["camera_prior"] = cam_opt.prior_loss(p.camera_prior_trans, p.camera_prior_rot)
            loss = sum(terms.values())
        if not torch.isfinite(loss):
            where = f"last good checkpoint: {self.last_checkpoint}" if self.last_checkpoint else "no checkpoint was written yet"
            raise TrainingDivergedError(
                f"training diverged: the loss became {float(loss.detach())} at step {self.step}; {where}",
                hint="lower the learning rate or rays_per_batch, or resume from the checkpoint",
            )
        for o_ in self.optimizers.values():
            o_.zero_grad(set_to_none=True)
        loss.backward()
        for o_ in self.optimizers.values():
            o_.step()
        self.step += 1
        if self.model.occupancy is not None and self.step >= p.occ_warmup_iters and self.step % p.occ_update_every == 0:
            self.model.update_occupancy(self.dev_gen)
            if p.ray_focus > 0 and (self.focus_idx is None or self.step - self.focus_step >= p.ray_focus_every):
                self.focus_idx, self.focus_step = focus_pixels(self.model, self.data, cam_opt), self.step
        if p.target_samples_per_batch:
            self.n_rays = next_batch_rays(self.n_rays, out.n_samples, p.target_samples_per_batch, p.max_rays_per_batch)
        mse = float(terms["rgb"].detach())
        return {"loss": float(loss.detach()), "psnr": psnr_from_mse(mse), "samples": out.n_samples,
                "rays": int(img.shape[0])}

    def train(self) -> dict:
        """Train until the iteration or time budget is spent; returns a summary dict."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.write_run_json()
        self.maybe_resume()
        p = self.params
        t_start = time.perf_counter() - self.elapsed_s
        stats = {"loss": float("nan"), "psnr": float("nan"), "samples": 0}
        psnr_ema = None
        n_samples_total = 0
        n_rays_total = 0
        steps_here = 0
        t_here = time.perf_counter()
        with Progress(
            TextColumn("[bold]nerf[/]"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            console=self.console, transient=False, disable=not self.console.is_terminal and self.cfg.preset == "test",
        ) as bar:
            task = bar.add_task("train", total=1000, info="")
            while self.progress() < 1.0:
                stats = self.train_step()
                self.elapsed_s = time.perf_counter() - t_start - self.paused_s
                steps_here += 1
                n_samples_total += stats["samples"]
                n_rays_total += stats["rays"]
                psnr_ema = stats["psnr"] if psnr_ema is None else 0.9 * psnr_ema + 0.1 * stats["psnr"]
                for cb in self.callbacks:
                    cb(self, self.step)
                if self.step % p.checkpoint_every_iters == 0:
                    self.save_checkpoint()
                if self.step % 10 == 0 or self.progress() >= 1.0:
                    its = steps_here / max(time.perf_counter() - t_here, 1e-9)
                    bar.update(task, completed=min(self.progress(), 1.0) * 1000,
                               info=f"{its:.1f} it/s loss {stats['loss']:.4f} PSNR {psnr_ema:.2f}")
        self.save_checkpoint()
        self.write_refined_poses()
        wall = max(time.perf_counter() - t_here, 1e-9)
        return {
            "steps": self.step, "elapsed_s": self.elapsed_s, "train_psnr_ema": psnr_ema,
            "it_per_s": steps_here / wall, "samples_per_s": n_samples_total / wall,
            "rays_per_s": n_rays_total / wall, "rays_per_batch_last": self.n_rays,
            "checkpoint": str(self.last_checkpoint),
        }

    # -- outputs --------------------------------------------------------------------
    def refined_poses_world(self) -> np.ndarray:
        """Refined training poses (N, 4, 4), OpenCV, world frame."""
        with torch.no_grad():
            idx = torch.arange(self.data.n, device=self.device)
            T = self.model.camera_opt.apply(self.data.rays.poses, idx).cpu().double().numpy()
        T4 = np.tile(np.eye(4), (T.shape[0], 1, 1))
        T4[:, :3, :4] = T
        return self.norm.poses_to_world(T4)

    def write_refined_poses(self) -> Path:
        T = opencv_to_opengl(self.refined_poses_world())
        frames = []
        for i, (c, f) in enumerate(zip(self.data.intrinsics, self.data.file_paths, strict=True)):
            frames.append({
                "file_path": f, "transform_matrix": T[i].tolist(), "w": c.width, "h": c.height,
                "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy,
                "k1": c.dist[0], "k2": c.dist[1], "p1": c.dist[2], "p2": c.dist[3],
            })
        path = self.run_dir / "transforms.json"
        atomic_write_bytes(path, json.dumps({"camera_model": "OPENCV", "frames": frames}, indent=1).encode())
        return path


def latest_checkpoint(run_dir: Path) -> Path | None:
    cks = sorted((Path(run_dir) / "checkpoints").glob("step_*.pt"))
    return cks[-1] if cks else None


def load_run(run_dir: Path, device: torch.device | None = None) -> tuple[NerfModel, dict, SceneNormalization]:
    """Model (eval mode, latest checkpoint), run.json and scene normalisation of a run folder."""
    run_dir = Path(run_dir)
    meta_path = run_dir / "run.json"
    if not meta_path.exists():
        raise InputError(f"{run_dir} is not a NeRF run folder (no run.json)", hint="train one with `n3dr reconstruct`")
    meta = json.loads(meta_path.read_text())
    ck = latest_checkpoint(run_dir)
    if ck is None:
        raise InputError(f"{run_dir} has no checkpoint", hint="training has not saved one yet")
    params = NerfParams.from_dict(meta["params"])
    device = device or (torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
    model = NerfModel(params, int(meta["n_images"]), meta["camera_opt"]).to(device)
    state = torch.load(ck, map_location=device, weights_only=True)
    model.load_state_dict(state["model"])
    model.eval()
    return model, meta, SceneNormalization.from_dict(meta["normalization"])
