"""AI-deck image stream: CPX over TCP (the Bitcraze wifi image streamer), as asyncio.

Wire format (see ../shared/reference/crazyflie.md §3): each CPX packet is
``[u16 LE length][routing][function][payload ≤ 1020 B]`` where ``length`` counts routing,
function and payload. Routing/function bytes are decoded by cflib's own :class:`CPXPacket`.
An image starts with an APP packet whose payload is the header ``<BHHBBI`` (magic 0xBC,
width, height, depth, format 0 raw / 1 JPEG, size), followed by APP packets carrying the
``size`` payload bytes.

Why not ``cflib.cpx.SocketTransport``: it has no timeouts, prints to stdout, queues without
bound, and spins on a closed socket. This module keeps cflib's packet codec and adds what a
daemon needs: timeouts on connect and read, reconnect with back-off, bounded frame queues,
memory-bounded reassembly that rejects corrupt or truncated frames with a counted reason,
and a stall signal.

Stamps: the CPX header carries no time, so a frame is stamped when its header arrives. By default
(``reader="thread"``) each stream reads its socket on a dedicated thread, stamps each packet at the
``recv`` that completed it, reassembles and decodes there, and hands finished frames to the event
loop with ``call_soon_threadsafe`` — a busy loop (SfM hand-off, planning, the dashboard) no longer
delays the stamp. ``reader="loop"`` reads on the event loop itself (asyncio streams), stamping when
the loop gets round to the header.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from cflib.cpx import CPXFunction, CPXPacket

IMG_HEADER = struct.Struct("<BHHBBI")
IMG_MAGIC = 0xBC
FORMAT_RAW = 0
FORMAT_JPEG = 1
MAX_IMAGE_BYTES = 4096 * 4096 * 3
"""Largest payload accepted; anything bigger is a corrupt header (bounds memory)."""


class AiDeckError(Exception):
    """The camera stream is unusable (connect failed, protocol violation)."""


@dataclass(frozen=True)
class CameraFrame:
    """One decoded image.

    ``image`` is (H, W) uint8 for greyscale, (H, W, 3) uint8 BGR for colour. ``payload`` is
    the bytes as sent (raw sensor data or the JPEG file) for lossless journaling.
    """

    image: np.ndarray
    width: int
    height: int
    depth: int
    fmt: int
    payload: bytes
    t_header_mono: float
    """Host monotonic time when the image header arrived (closest to the capture)."""
    t_complete_mono: float
    t_wall: float
    """Wall-clock time matching ``t_header_mono``."""


PROBLEM_KINDS = ("corrupt_header", "truncated", "overlong", "undecodable", "connect_failed", "interrupted", "stalled")
"""The bounded set of stream problem kinds (:attr:`StreamStats.problems` never grows beyond it)."""


@dataclass
class StreamStats:
    frames: int = 0
    dropped_corrupt: int = 0
    dropped_truncated: int = 0
    dropped_queue_full: int = 0
    reconnects: int = 0
    bytes_received: int = 0
    last_problem: str | None = None
    problems: dict[str, int] = field(default_factory=dict)
    """Count per kind (one of :data:`PROBLEM_KINDS`)."""
    examples: dict[str, str] = field(default_factory=dict)
    """The last message of each kind (e.g. the bad header's values)."""

    def note(self, kind: str, detail: str | None = None) -> None:
        if kind not in PROBLEM_KINDS:
            raise ValueError(f"unknown stream problem kind {kind!r}")
        msg = (detail or kind)[:160]
        self.last_problem = msg
        self.problems[kind] = self.problems.get(kind, 0) + 1
        self.examples[kind] = msg


def decode_image(width: int, height: int, depth: int, fmt: int, payload: bytes, *, bayer: bool) -> np.ndarray:
    """Turn a streamer payload into an image array; raises :class:`AiDeckError` when it does not decode.

    RAW greyscale → (H, W) uint8; RAW colour (``bayer=True``, BG pattern as on the AI-deck's
    colour camera) → (H, W, 3) BGR; JPEG → whatever ``cv2.imdecode`` gives (grey or BGR).
    """
    import cv2

    if fmt == FORMAT_RAW:
        if len(payload) != width * height * depth:
            raise AiDeckError(f"raw payload of {len(payload)} B does not match {width}x{height}x{depth}")
        arr = np.frombuffer(payload, np.uint8)
        if depth == 1:
            img = arr.reshape(height, width)
            return cv2.cvtColor(img, cv2.COLOR_BayerBG2BGR) if bayer else img.copy()
        return arr.reshape(height, width, depth).copy()
    if fmt == FORMAT_JPEG:
        img = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise AiDeckError("JPEG payload does not decode")
        return img
    raise AiDeckError(f"unknown image format {fmt}")


class FrameAssembler:
    """Reassemble images from CPX APP payloads (pure; no I/O).

    Feed each APP payload with :meth:`feed`; it returns a :class:`CameraFrame` when one is
    complete. A header arriving while a frame is incomplete drops the partial frame
    (truncated); a header with a bad magic, size or geometry is counted as corrupt and the
    data that follows is ignored until the next valid header.
    """

    def __init__(self, *, bayer: bool = False, stats: StreamStats | None = None) -> None:
        self.bayer = bayer
        self.stats = stats or StreamStats()
        self._hdr: tuple[int, int, int, int, int] | None = None
        self._buf = bytearray()
        self._t_header = 0.0
        self._t_wall = 0.0

    def reset(self, reason: str = "connection lost mid-frame") -> None:
        """Forget a partial frame (counted as truncated), e.g. when the connection drops."""
        if self._hdr is not None:
            self.stats.dropped_truncated += 1
            self.stats.note("truncated", f"frame truncated: {reason}")
        self._hdr = None
        self._buf.clear()

    @staticmethod
    def _is_header(payload: bytes) -> bool:
        return len(payload) == IMG_HEADER.size and payload[0] == IMG_MAGIC

    def feed(self, payload: bytes, *, now_mono: float | None = None) -> CameraFrame | None:
        now = time.monotonic() if now_mono is None else now_mono
        if self._is_header(payload):
            if self._hdr is not None:
                self.stats.dropped_truncated += 1
                self.stats.note("truncated", "frame truncated: new header before the image was complete")
            magic, w, h, depth, fmt, size = IMG_HEADER.unpack(payload)
            plausible = (
                0 < w <= 4096 and 0 < h <= 4096 and depth in (1, 2, 3, 4) and fmt in (FORMAT_RAW, FORMAT_JPEG)
                and 0 < size <= MAX_IMAGE_BYTES and (fmt != FORMAT_RAW or size == w * h * depth)
            )
            if not plausible:
                self.stats.dropped_corrupt += 1
                self.stats.note("corrupt_header", f"corrupt image header (w={w} h={h} depth={depth} fmt={fmt} size={size})")
                self._hdr = None
                self._buf.clear()
                return None
            self._hdr = (w, h, depth, fmt, size)
            self._buf.clear()
            self._t_header = now
            self._t_wall = time.time() - (time.monotonic() - now)
            return None
        if self._hdr is None:
            return None  # data of a frame we did not see the start of (or rejected)
        self._buf.extend(payload)
        w, h, depth, fmt, size = self._hdr
        if len(self._buf) < size:
            return None
        data = bytes(self._buf[:size])
        overflow = len(self._buf) > size
        self._hdr = None
        self._buf.clear()
        if overflow:
            self.stats.dropped_corrupt += 1
            self.stats.note("overlong", "image data longer than its header says")
            return None
        try:
            img = decode_image(w, h, depth, fmt, data, bayer=self.bayer)
        except AiDeckError as e:
            self.stats.dropped_corrupt += 1
            self.stats.note("undecodable", str(e))
            return None
        self.stats.frames += 1
        return CameraFrame(img, w, h, depth, fmt, data, self._t_header, now, self._t_wall)


def _check_length(length: int) -> None:
    if length < 2 or length > 1022 + 2:
        raise AiDeckError(f"CPX packet length {length} out of range (2..1024)")


def parse_cpx_body(body: bytes) -> CPXPacket:
    """Routing + function + payload (a packet without its length prefix) → cflib's :class:`CPXPacket`."""
    pk = CPXPacket()
    try:
        pk.wireData = bytearray(body)
    except (ValueError, RuntimeError) as e:  # unknown target/function or version
        raise AiDeckError(f"malformed CPX routing header: {e}") from None
    return pk


async def read_cpx_packet(reader: asyncio.StreamReader, timeout_s: float) -> CPXPacket:
    """Read one length-prefixed CPX packet; raises ``asyncio.TimeoutError``/``IncompleteReadError``/:class:`AiDeckError`."""
    raw_len = await asyncio.wait_for(reader.readexactly(2), timeout_s)
    (length,) = struct.unpack("<H", raw_len)
    _check_length(length)
    body = await asyncio.wait_for(reader.readexactly(length), timeout_s)
    return parse_cpx_body(body)


class _Closed(Exception):
    """The peer closed the connection."""


class CpxSocketReader:
    """Blocking, buffered CPX packet reader over a socket (the reader thread's side).

    :meth:`packet` returns ``(packet, t_recv_mono)``: the monotonic time right after the ``recv``
    that delivered the packet's last byte — the packet's arrival on this host.
    """

    def __init__(self, sock: socket.socket, bufsize: int = 65536) -> None:
        self.sock = sock
        self.bufsize = bufsize
        self._buf = bytearray()
        self._t_last = 0.0
        self.bytes_received = 0

    def _fill(self, n: int) -> None:
        while len(self._buf) < n:
            chunk = self.sock.recv(self.bufsize)  # socket.timeout (TimeoutError) when stalled
            self._t_last = time.monotonic()
            if not chunk:
                raise _Closed("connection closed by the AI-deck")
            self.bytes_received += len(chunk)
            self._buf += chunk

    def packet(self) -> tuple[CPXPacket, float]:
        self._fill(2)
        (length,) = struct.unpack_from("<H", self._buf)
        _check_length(length)
        self._fill(2 + length)
        body = bytes(self._buf[2:2 + length])
        del self._buf[:2 + length]
        return parse_cpx_body(body), self._t_last


class ImageStream:
    """Client of one AI-deck: connects, reassembles frames, reconnects, never raises while running.

    Use as ``async for frame in stream.frames():`` or run :meth:`run` into a bounded queue.
    """

    def __init__(
        self,
        host: str,
        port: int = 5000,
        *,
        bayer: bool = False,
        connect_timeout_s: float = 3.0,
        read_timeout_s: float = 5.0,
        reconnect_backoff_s: tuple[float, float] = (0.2, 5.0),
        reader: Literal["thread", "loop"] = "thread",
        queue_size: int = 64,
    ) -> None:
        if reader not in ("thread", "loop"):
            raise ValueError(f"reader must be 'thread' or 'loop', not {reader!r}")
        self.host = host
        self.port = port
        self.reader = reader
        self.queue_size = queue_size
        """Frames waiting in :meth:`frames`' hand-off queue; more arriving are counted as dropped (queue full)."""
        self.stats = StreamStats()
        self._asm = FrameAssembler(bayer=bayer, stats=self.stats)
        self.connect_timeout_s = connect_timeout_s
        self.read_timeout_s = read_timeout_s
        self._backoff = reconnect_backoff_s
        self.connected = asyncio.Event()
        self.last_frame_mono: float | None = None

    async def frames(self) -> AsyncIterator[CameraFrame]:
        """Yield frames for ever, reconnecting on failure (cancel the consumer to stop).

        Frames wait in a queue of ``queue_size``; a frame arriving at a full one is counted in
        ``stats.dropped_queue_full``. For your own bounded queue and drop accounting use :meth:`pump`.
        """
        if self.reader == "loop":
            async with contextlib.aclosing(self._read_on_loop()) as it:
                async for frame in it:
                    yield frame
            return
        q: asyncio.Queue[CameraFrame] = asyncio.Queue(maxsize=self.queue_size)

        def offer(frame: CameraFrame) -> None:
            try:
                q.put_nowait(frame)
            except asyncio.QueueFull:
                self.stats.dropped_queue_full += 1

        task = asyncio.ensure_future(self.pump(offer))
        try:
            while True:
                get = asyncio.ensure_future(q.get())
                done, _ = await asyncio.wait({get, task}, return_when=asyncio.FIRST_COMPLETED)
                if get not in done:  # the reader failed (a bug): surface it
                    get.cancel()
                    task.result()
                    return
                yield get.result()
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    async def pump(self, on_frame: Callable[[CameraFrame], None]) -> None:
        """Call ``on_frame(frame)`` on the running loop for each frame, for ever (cancel to stop).

        With ``reader="thread"`` a dedicated thread reads, stamps and decodes; ``on_frame`` runs on
        the loop (``call_soon_threadsafe``), so it may touch asyncio objects (a bounded queue) and
        must not block.
        """
        if self.reader == "loop":
            async with contextlib.aclosing(self._read_on_loop()) as it:
                async for frame in it:
                    on_frame(frame)
            return
        loop = asyncio.get_running_loop()
        stop = threading.Event()
        box: dict[str, socket.socket] = {}

        def deliver(frame: CameraFrame) -> None:  # on the loop
            if stop.is_set():
                return
            self.last_frame_mono = frame.t_complete_mono
            on_frame(frame)

        def set_connected(up: bool) -> None:  # on the loop
            (self.connected.set if up else self.connected.clear)()

        th = threading.Thread(target=self._read_thread, args=(loop, deliver, set_connected, stop, box),
                              name=f"cpx-{self.host}:{self.port}", daemon=True)
        th.start()
        try:
            await loop.create_future()  # until cancelled
        finally:
            stop.set()
            sock = box.get("sock")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)  # wakes the blocking recv
            th.join(0.5)

    def _read_thread(self, loop: asyncio.AbstractEventLoop, deliver: Callable[[CameraFrame], None],
                     set_connected: Callable[[bool], None], stop: threading.Event, box: dict[str, socket.socket]) -> None:
        """The reader thread: connect, read, stamp at ``recv``, reassemble, hand frames to the loop; reconnect."""

        def post(fn: Callable[..., None], *args: object) -> bool:
            try:
                loop.call_soon_threadsafe(fn, *args)
                return True
            except RuntimeError:  # the loop is closed: the daemon is gone
                stop.set()
                return False

        delay = self._backoff[0]
        while not stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as e:
                self.stats.note("connect_failed", f"connect to {self.host}:{self.port} failed: {e or type(e).__name__}")
                stop.wait(delay)
                delay = min(delay * 2, self._backoff[1])
                continue
            box["sock"] = sock
            if stop.is_set():
                sock.close()
                return
            sock.settimeout(self.read_timeout_s)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            post(set_connected, True)
            delay = self._backoff[0]
            rd = CpxSocketReader(sock)
            try:
                while not stop.is_set():
                    before = rd.bytes_received
                    pk, t_recv = rd.packet()
                    self.stats.bytes_received += rd.bytes_received - before
                    if pk.function != CPXFunction.APP:
                        continue
                    frame = self._asm.feed(bytes(pk.data), now_mono=t_recv)
                    if frame is not None and not post(deliver, frame):
                        return
            except (TimeoutError, _Closed, OSError, AiDeckError) as e:
                if not stop.is_set():
                    kind = "stalled" if isinstance(e, TimeoutError) else "interrupted"
                    name = "TimeoutError" if isinstance(e, TimeoutError) else type(e).__name__
                    self.stats.note(kind, f"stream interrupted: {name}: {e}")
            finally:
                self._asm.reset()
                post(set_connected, False)
                with contextlib.suppress(OSError):
                    sock.close()
                box.pop("sock", None)
            if stop.is_set():
                return
            self.stats.reconnects += 1
            stop.wait(delay)

    async def _read_on_loop(self) -> AsyncIterator[CameraFrame]:
        """``reader="loop"``: read on the event loop with asyncio streams (stamped when the loop reads the header)."""
        delay = self._backoff[0]
        while True:
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_connection(self.host, self.port), self.connect_timeout_s
                )
            except (OSError, asyncio.TimeoutError) as e:
                self.stats.note("connect_failed", f"connect to {self.host}:{self.port} failed: {e or type(e).__name__}")
                await asyncio.sleep(delay)
                delay = min(delay * 2, self._backoff[1])
                continue
            self.connected.set()
            delay = self._backoff[0]
            try:
                while True:
                    pk = await read_cpx_packet(reader, self.read_timeout_s)
                    self.stats.bytes_received += pk.length + 4
                    if pk.function != CPXFunction.APP:
                        continue
                    frame = self._asm.feed(bytes(pk.data))
                    if frame is not None:
                        self.last_frame_mono = frame.t_complete_mono
                        yield frame
            except (asyncio.TimeoutError, asyncio.IncompleteReadError, OSError, AiDeckError) as e:
                self.stats.note("stalled" if isinstance(e, asyncio.TimeoutError) else "interrupted", f"stream interrupted: {type(e).__name__}: {e}")
            finally:
                self._asm.reset()
                self.connected.clear()
                writer.close()
                with contextlib.suppress(Exception):
                    await writer.wait_closed()
            self.stats.reconnects += 1
            await asyncio.sleep(delay)

    async def run(self, queue: asyncio.Queue[CameraFrame]) -> None:
        """Push frames into ``queue``; when it is full the frame is counted as dropped (never blocks the socket)."""

        def offer(frame: CameraFrame) -> None:
            try:
                queue.put_nowait(frame)
            except asyncio.QueueFull:
                self.stats.dropped_queue_full += 1

        await self.pump(offer)
