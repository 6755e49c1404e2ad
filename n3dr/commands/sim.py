"""``n3dr sim``: run the virtual lab alone (simulated Crazyflies on CRTP/UDP, AI-decks on CPX/TCP).

Prints one line ``ready {json}`` (URIs, camera ports, truth folder) once every socket
listens, then runs until SIGINT/SIGTERM (or ``--duration-s``). Fly it with any cflib
script or cfclient (``udp://127.0.0.1:19850``), or with ``n3dr fly --sim``.
"""

from __future__ import annotations

import argparse
from typing import Any

HELP = "run the virtual lab alone: simulated Crazyflies (CRTP/UDP) and AI-decks (CPX/TCP)"
# the lab renders on one thread per camera: a spinning OpenBLAS pool took another half core
# (0.97 → 0.47 cores with both cameras streaming; n3dr.threads)
SINGLE_THREAD_BLAS = True
DESCRIPTION = __doc__.split("\n\n", 1)[1].strip() if __doc__ else HELP


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--uavs", type=int, default=2, help="number of simulated drones (1-10)")
    p.add_argument("--scene", help="printed (default), spot, tall, or a mesh file (OBJ+MTL+PNG, PLY)")
    p.add_argument("--positioning", choices=["loco", "optitrack", "sim"], help="estimator noise model (sim = truth)")
    p.add_argument("--camera", choices=["bw", "rgb"], help="greyscale or colour AI-deck camera")
    p.add_argument("--camera-format", choices=["raw", "jpeg"], help="streamer payload format")
    p.add_argument("--camera-rate-hz", type=float, help="frames per second per camera")
    p.add_argument("--faults", metavar="NAME=VALUE,...", help="scripted faults, e.g. radio_loss_pct=10,link_drop_at_s=30,"
                   "link_drop_duration_s=5 (names: the fields of sim.faults)")
    p.add_argument("--truth", metavar="DIR", help="write ground truth (object.ply, object_mesh.ply, frames.jsonl) here")
    p.add_argument("--host", help="address to bind (default 127.0.0.1)")
    p.add_argument("--crtp-base-port", type=int, help="UDP port of UAV 0 (UAV i: base + i; 0 = any free port)")
    p.add_argument("--cpx-base-port", type=int, help="TCP port of UAV 0's camera (UAV i: base + i; 0 = any free port)")
    p.add_argument("--real-time-factor", type=float, help="simulation speed relative to the wall clock")
    p.add_argument("--seed", type=int, help="seed of every random process in the lab")
    p.add_argument("--require-arming", action="store_true", help="motors need an explicit arming request")
    p.add_argument("--natnet-port", type=int, help="with optitrack positioning: NatNet command port of the OptiTrack peer "
                   "(default 1510, data on the next port; 0 = free ports)")
    p.add_argument("--duration-s", type=float, help="stop by itself after this many wall-clock seconds")


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {
        "sim.scene": args.scene,
        "mission.positioning": args.positioning,
        "mission.camera.mode": args.camera,
        "sim.camera_format": args.camera_format,
        "sim.camera_rate_hz": args.camera_rate_hz,
        "sim.truth_dir": args.truth,
        "sim.host": args.host,
        "sim.real_time_factor": args.real_time_factor,
        "sim.seed": args.seed,
        "sim.require_arming": True if args.require_arming else None,
    }
    if args.crtp_base_port:  # 0 = free ports, handled in run()
        out["sim.crtp_base_port"] = args.crtp_base_port
    if args.cpx_base_port:
        out["sim.cpx_base_port"] = args.cpx_base_port
    if args.faults:
        from n3dr.sim.faults import parse_fault_spec

        out.update(parse_fault_spec(args.faults))
    return out


def run(args: argparse.Namespace, config: Any) -> int:
    import asyncio
    import contextlib
    import signal
    import sys

    from n3dr.errors import ConfigError
    from n3dr.sim.lab import VirtualLab

    if not 1 <= args.uavs <= 10:
        raise ConfigError(f"--uavs {args.uavs}: the virtual lab runs 1 to 10 UAVs")
    sim = config.sim
    crtp = [0] * args.uavs if args.crtp_base_port == 0 else [sim.crtp_base_port + i for i in range(args.uavs)]
    cpx = [0] * args.uavs if args.cpx_base_port == 0 else [sim.cpx_base_port + i for i in range(args.uavs)]
    uavs = config.mission.uavs
    starts = [u.start_position_m for u in uavs[: args.uavs]] if len(uavs) >= args.uavs else None
    names = [u.mocap_name or u.name for u in uavs[: args.uavs]] if len(uavs) >= args.uavs else None
    lab = VirtualLab(sim, n_uavs=args.uavs, positioning=config.mission.positioning, camera=config.mission.camera,
                     crtp_ports=crtp, cpx_ports=cpx, start_positions_m=starts,
                     natnet_port=1510 if args.natnet_port is None else args.natnet_port, rigid_body_names=names)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(s, stop.set)
        async with lab:
            print(lab.ready_line(), flush=True)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=args.duration_s)
            t_sim = lab.sim_time_s()
        print(f"virtual lab stopped after {t_sim:.1f} s of simulation", file=sys.stderr)

    asyncio.run(main())
    return 0
