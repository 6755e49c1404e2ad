"""``n3dr fly``: the mission daemon — live SfM → coverage manager → setpoints, for 1–2 Crazyflies.

With ``--sim`` the virtual lab is started as a separate process (``n3dr sim``) and the daemon
talks to it exactly as to a lab; ``--uri``/``--aideck`` replace the addresses of UAV 0, 1, … in
order (with ``--sim`` they replace the lab's own). The last line printed is ``session: <path>``.
Exit codes: 0 mission completed (covered, orbit flown or image budget reached), 1 ended early
(one-line reason; the session is complete up to that point), 2 bad configuration or arguments
(nothing flown, no session folder), 130 after Ctrl-C (everything landed).
"""

from __future__ import annotations

import argparse
from typing import Any

HELP = "fly the mission: drones scan the object, near-RT SfM, coverage planning, land"
# the daemon is an event loop with small numpy work: OpenBLAS spinning on the second core
# would take it from the SfM workers (n3dr.threads)
SINGLE_THREAD_BLAS = True
DESCRIPTION = __doc__.split("\n\n", 1)[1].strip() if __doc__ else HELP


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", action="store_true", help="start the built-in virtual lab (own process) and fly it (loads the sim preset)")
    p.add_argument("--uavs", type=int, help="number of drones to fly (1 or 2)")
    p.add_argument("--regions", type=int, help="number R of angular regions")
    p.add_argument("--scene", help="virtual-lab scene: printed, spot, tall or a mesh file (with --sim)")
    p.add_argument("--positioning", choices=["loco", "optitrack"], help="positioning system (default: the config's)")
    p.add_argument("--static", action="store_true", help="the static baseline orbit (same as --policy static)")
    p.add_argument("--policy", choices=["static", "algorithm1", "gain"], help="viewpoint policy")
    p.add_argument("--uri", action="append", default=[], metavar="URI", help="cflib URI of UAV 0, 1, … in order (repeatable)")
    p.add_argument("--aideck", action="append", default=[], metavar="HOST:PORT", help="AI-deck CPX address of UAV 0, 1, … (repeatable)")
    p.add_argument("--max-images", type=int, help="image budget (both UAVs together)")
    p.add_argument("--time-limit", type=float, metavar="S", help="mission time limit in seconds")
    p.add_argument("--faults", metavar="NAME=VALUE,...", help="virtual-lab faults (with --sim), e.g. link_drop_at_s=20,uavs=1")
    p.add_argument("--sessions", metavar="DIR", help="folder the new session folder is created in")
    p.add_argument("--no-tui", action="store_true", help="plain log lines instead of the dashboard")


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    from n3dr.errors import ConfigError

    if args.sim and not args.config:
        args.config = "sim"
    if args.static and args.policy not in (None, "static"):
        raise ConfigError(f"--static contradicts --policy {args.policy}")
    out: dict[str, Any] = {
        "mission.n_uavs": args.uavs,
        "mission.regions": args.regions,
        "mission.positioning": args.positioning,
        "planning.policy": "static" if args.static else args.policy,
        "mission.image_budget": args.max_images,
        "mission.time_limit_s": args.time_limit,
        "sessions_dir": args.sessions,
        "sim.scene": args.scene,
    }
    if args.faults:
        if not args.sim:
            raise ConfigError("--faults scripts the virtual lab's faults", hint="use it with --sim")
        from n3dr.sim.faults import parse_fault_spec

        out.update(parse_fault_spec(args.faults))
    return out


def _addresses(args: argparse.Namespace, n_uavs: int) -> tuple[list[str], list[tuple[str, int]]]:
    from n3dr.errors import ConfigError

    if len(args.uri) > n_uavs or len(args.aideck) > n_uavs:
        raise ConfigError(f"{max(len(args.uri), len(args.aideck))} addresses given for {n_uavs} UAV(s)",
                          hint="one --uri / --aideck per flying UAV, in order")
    for u in args.uri:
        if not u.startswith(("radio://", "udp://", "usb://", "tcp://")):
            raise ConfigError(f"--uri {u!r}: must start with radio://, udp://, usb:// or tcp://")
    decks = []
    for a in args.aideck:
        host, _, port = a.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"--aideck {a!r}: expected HOST:PORT, e.g. 192.168.4.1:5000")
        decks.append((host, int(port)))
    return list(args.uri), decks


def _with_addresses(config: Any, uris: list[str], decks: list[tuple[str, int]], lab: dict[str, Any] | None) -> Any:
    m = config.mission
    uavs = list(m.uavs)
    for i in range(m.n_uavs):
        upd: dict[str, Any] = {}
        if lab is not None:
            upd = {"uri": lab["uris"][i], "aideck_host": lab["cpx_host"], "aideck_port": lab["cpx_ports"][i]}
            if lab.get("natnet_port"):  # the lab's OptiTrack peer, on loopback
                upd["mocap_name"] = lab["rigid_bodies"][i]
        if i < len(uris):
            upd["uri"] = uris[i]
        if i < len(decks):
            upd["aideck_host"], upd["aideck_port"] = decks[i]
        uavs[i] = uavs[i].model_copy(update=upd)
    m.uavs = uavs
    if lab is not None and lab.get("natnet_port"):
        m.mocap_host = lab["cpx_host"]
        m.flight.mocap_command_port = int(lab["natnet_port"])
        m.flight.mocap_interface_ip = lab["cpx_host"]
    return config


class _Lab:
    """The virtual lab as a child process (``n3dr sim``), its output drained on a thread."""

    def __init__(self, config: Any, session: Any) -> None:
        self.config, self.session = config, session
        self.proc: Any = None
        self.info: dict[str, Any] = {}
        self.tail: list[str] = []

    def start(self) -> dict[str, Any]:
        import threading

        from n3dr.config import dump_toml
        from n3dr.session import atomic_write_text
        from n3dr.sim.lab import spawn_lab

        cfg_path = self.session.path / "lab.toml"
        atomic_write_text(cfg_path, dump_toml(self.config))
        n = self.config.mission.n_uavs
        self.proc, self.info = spawn_lab(["--uavs", str(n), "--config", str(cfg_path), "--crtp-base-port", "0",
                                          "--cpx-base-port", "0", "--natnet-port", "0", "--truth", str(self.session.truth_dir)],
                                         detach=True)

        def drain(stream: Any) -> None:
            for line in stream:
                self.tail.append(line.rstrip())
                del self.tail[:-20]

        for s in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=drain, args=(s,), daemon=True).start()
        return self.info

    def stop(self) -> None:
        import signal
        import subprocess

        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def _measured_object(config: Any, session: Any) -> Any:
    """The virtual lab's operator measured the object (truth/scene.json), as one does in the lab."""
    import json

    m = config.mission
    p = session.truth_dir / "scene.json"
    if m.object_size_m is not None or not p.exists():
        return config
    sc = json.loads(p.read_text())
    lo, hi = sc["object_bbox_m"]
    m.object_size_m = tuple(float(b) - float(a) for a, b in zip(lo, hi, strict=True))
    if m.object_centroid_m == "auto":
        m.object_centroid_m = tuple(float(v) for v in sc["object_center_m"])
    return config


def run(args: argparse.Namespace, config: Any) -> int:
    import os
    from pathlib import Path

    os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP's info lines would scroll the operator's screen
    import faulthandler
    import signal

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: every thread's stack to stderr

    from rich.console import Console

    from n3dr.errors import ConfigError
    from n3dr.session import Session

    uris, decks = _addresses(args, config.mission.n_uavs)
    if config.planning.policy != "static" and config.mission.regions < config.mission.n_uavs:
        raise ConfigError(f"{config.mission.n_uavs} UAVs need at least {config.mission.n_uavs} regions")
    if config.mission.positioning == "optitrack" and not args.sim and not config.mission.mocap_host:
        raise ConfigError("optitrack positioning needs mission.mocap_host (Motive's address)", hint="--config lab-optitrack or --set mission.mocap_host=IP")
    err = Console(stderr=True, highlight=False)
    session = Session.create(Path(config.sessions_dir))
    lab = _Lab(config, session) if args.sim else None
    code = 1
    try:
        info = lab.start() if lab is not None else None
        if info is not None:
            session.journal_event("lab_started", uris=info["uris"], cpx_ports=info["cpx_ports"], scene=info.get("scene"),
                                  pid=lab.proc.pid)
            config = _measured_object(config, session)
        config = _with_addresses(config, uris, decks, info)
        session.write_config(config)
        code = _fly(config, session, args, err)
    except Exception as e:
        from n3dr.errors import N3drError

        msg = e.one_line() if isinstance(e, N3drError) else f"{type(e).__name__}: {e}"
        if lab is not None and lab.tail:
            msg += f" (lab: {lab.tail[-1]})"
        session.journal_event("fault", kind="startup", reason=msg)
        err.print(f"[bold red]error:[/] {msg}", soft_wrap=True)
        code = 1
    finally:
        if lab is not None:
            lab.stop()
        session.close()
        print(f"session: {session.path}", flush=True)
    return code


def _fly(config: Any, session: Any, args: argparse.Namespace, err: Any) -> int:
    import asyncio
    import signal
    import sys
    from pathlib import Path

    from n3dr.mission.daemon import MissionDaemon

    tui = sys.stdout.isatty() and not args.no_tui
    if tui:
        from n3dr.mission.dashboard import LiveDashboard

        status: Any = LiveDashboard()
    else:
        from n3dr.mission.dashboard import PlainStatus

        status = PlainStatus()

    async def main() -> Any:
        daemon = MissionDaemon(config, session, cache_dir=Path(".cache") / "cflib", status=status)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, daemon.interrupt)
        try:
            return await daemon.run(), daemon
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    if tui:
        status.start()
    try:
        result, daemon = asyncio.run(main())
    finally:
        if tui:
            status.stop()
    status.close(daemon)
    s = result.summary
    print(f"mission {result.outcome}: {result.reason}")
    print(f"images stored {s['images_stored']}, SfM merges {s['merges']} ({s['registered']} registered), "
          f"coverage decisions {s['decisions']}, loop latency p95 {s['loop_latency_p95_s']} s")
    for u in s["uavs"]:
        print(f"  {u['name']}: {u['state']}" + (f" ({u['reason']})" if u["reason"] else ""))
    if result.exit_code not in (0, 130):
        err.print(f"[bold red]mission ended early:[/] {result.reason}", soft_wrap=True)
    return result.exit_code
