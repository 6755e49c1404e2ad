"""CPX image stream: reassembly, corrupt/truncated frames, reconnect, bounded memory."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
import time

import numpy as np
import pytest

from n3dr.link.aideck import IMG_HEADER, FrameAssembler, ImageStream

W, H = 40, 30


def header(w: int = W, h: int = H, depth: int = 1, fmt: int = 0, size: int | None = None) -> bytes:
    return IMG_HEADER.pack(0xBC, w, h, depth, fmt, w * h * depth if size is None else size)


def chunks(data: bytes, n: int = 1020) -> list[bytes]:
    return [data[i : i + n] for i in range(0, len(data), n)]


def cpx_packet(payload: bytes, *, function: int = 5, last: bool = False) -> bytes:
    routing = (4 << 3) | 3 | (0x40 if last else 0)  # GAP8 → HOST
    return struct.pack("<HBB", len(payload) + 2, routing, function) + payload


def test_raw_frame_reassembles_exactly() -> None:
    img = np.random.default_rng(0).integers(0, 256, (H, W), dtype=np.uint8)
    asm = FrameAssembler()
    assert asm.feed(header()) is None
    out = [asm.feed(c) for c in chunks(img.tobytes(), 500)]
    assert all(o is None for o in out[:-1])
    frame = out[-1]
    assert frame is not None and np.array_equal(frame.image, img)
    assert (frame.width, frame.height, asm.stats.frames) == (W, H, 1)


def test_bayer_colour_gives_bgr() -> None:
    asm = FrameAssembler(bayer=True)
    asm.feed(header())
    frame = asm.feed(bytes(W * H))
    assert frame is not None and frame.image.shape == (H, W, 3)


def test_jpeg_frame() -> None:
    import cv2

    img = np.full((H, W), 128, np.uint8)
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    asm = FrameAssembler()
    asm.feed(header(fmt=1, size=len(jpg)))
    frame = [asm.feed(c) for c in chunks(jpg, 100)][-1]
    assert frame is not None and abs(int(frame.image.mean()) - 128) <= 2


def test_truncated_frame_is_dropped_and_next_one_survives() -> None:
    asm = FrameAssembler()
    asm.feed(header())
    asm.feed(bytes(100))  # cut short: the next header arrives
    asm.feed(header())
    frame = asm.feed(bytes(W * H))
    assert frame is not None
    assert asm.stats.dropped_truncated == 1 and asm.stats.frames == 1


@pytest.mark.parametrize(
    "bad",
    [header(size=12345), header(w=0), header(depth=9), header(fmt=7), header(size=2**31)],
)
def test_corrupt_headers_are_rejected_without_allocating(bad: bytes) -> None:
    asm = FrameAssembler()
    assert asm.feed(bad) is None
    assert asm.feed(bytes(W * H)) is None  # data after a rejected header is ignored
    assert asm.stats.dropped_corrupt == 1 and asm.stats.frames == 0
    assert len(asm._buf) == 0


def test_corrupt_jpeg_counted() -> None:
    asm = FrameAssembler()
    asm.feed(header(fmt=1, size=50))
    assert asm.feed(b"\x00" * 50) is None
    assert asm.stats.dropped_corrupt == 1


async def test_stream_over_tcp_skips_other_functions_and_reconnects() -> None:
    img = (np.arange(W * H) % 256).astype(np.uint8).reshape(H, W)
    connections = 0

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        writer.write(cpx_packet(b"console text", function=2))  # interleaved console traffic
        writer.write(cpx_packet(header()))
        parts = chunks(img.tobytes())
        for i, c in enumerate(parts):
            writer.write(cpx_packet(c, last=i == len(parts) - 1))
        if connections == 1:
            writer.write(cpx_packet(header()) + cpx_packet(bytes(10)))  # dies mid-frame
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    stream = ImageStream("127.0.0.1", port, reconnect_backoff_s=(0.05, 0.1), read_timeout_s=1.0)
    got = []

    async def consume() -> None:
        async for frame in stream.frames():
            got.append(frame)
            if len(got) == 2:
                return

    async with server:
        await asyncio.wait_for(consume(), 10)
    assert all(np.array_equal(f.image, img) for f in got)
    assert connections == 2 and stream.stats.reconnects >= 1
    assert stream.stats.dropped_truncated == 1  # the partial frame died with its connection, counted once


async def test_connect_failure_is_retried_not_raised() -> None:
    stream = ImageStream("127.0.0.1", 1, connect_timeout_s=0.2, reconnect_backoff_s=(0.05, 0.05))
    agen = stream.frames()
    with pytest.raises(asyncio.TimeoutError):
        await asyncio.wait_for(agen.__anext__(), 0.5)
    assert stream.stats.last_problem is not None and "connect" in stream.stats.last_problem


def test_problems_are_counted_by_a_bounded_set_of_kinds() -> None:
    from n3dr.link.aideck import PROBLEM_KINDS

    asm = FrameAssembler()
    for n in range(1, 60):  # 59 distinct bad sizes and truncation points
        asm.feed(header(size=W * H + n))
        asm.feed(header())
        asm.feed(bytes(n))
    asm.feed(header(fmt=1, size=50))
    asm.feed(b"\x00" * 50)
    p = asm.stats.problems
    assert set(p) <= set(PROBLEM_KINDS) and len(p) == 3  # not one key per bad value
    assert p["corrupt_header"] == 59 and p["truncated"] == 59 and p["undecodable"] == 1
    assert "size=" in asm.stats.examples["corrupt_header"]  # the last example of each kind is kept
    assert asm.stats.dropped_corrupt == 60 and asm.stats.dropped_truncated == 59


def _one_frame_server(delay_s: float, sent: list[float]) -> tuple[int, threading.Thread]:
    """A blocking AI-deck peer on its own thread: accept, wait ``delay_s``, send one frame (its header's send time → ``sent``)."""
    img = (np.arange(W * H) % 256).astype(np.uint8).reshape(H, W)
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]

    def serve() -> None:
        conn, _ = srv.accept()
        time.sleep(delay_s)
        sent.append(time.monotonic())
        conn.sendall(cpx_packet(header()))
        conn.sendall(b"".join(cpx_packet(c, last=i == len(chunks(img.tobytes())) - 1) for i, c in enumerate(chunks(img.tobytes()))))
        time.sleep(2.0)
        conn.close()
        srv.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    return port, th


@pytest.mark.parametrize("reader", ["thread", "loop"])
async def test_header_stamp_is_its_arrival_even_while_the_loop_is_busy(reader: str) -> None:
    # the daemon's loop can be busy for tens of ms (SfM hand-off, planning, the dashboard); here it is
    # blocked for 0.5 s while the header arrives 0.2 s in: the reader thread stamps the header at its
    # recv; reading on the loop stamps it when the loop gets round to it
    sent: list[float] = []
    port, th = _one_frame_server(0.2, sent)
    stream = ImageStream("127.0.0.1", port, reader=reader)  # type: ignore[arg-type]
    got = []
    task = asyncio.ensure_future(stream.pump(got.append))
    try:
        await asyncio.wait_for(stream.connected.wait(), 3.0)
        time.sleep(0.5)  # a busy loop
        t_end = time.monotonic() + 3.0
        while not got and time.monotonic() < t_end:
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    assert len(got) == 1 and len(sent) == 1
    late_s = got[0].t_header_mono - sent[0]
    if reader == "thread":
        assert 0.0 <= late_s < 0.05, late_s  # loopback delivery + thread wake-up (≈ 0.1 ms idle)
    else:
        assert late_s > 0.25, late_s  # waited for the blocked loop (≈ 0.3 s here)
    assert abs(got[0].t_wall - (time.time() - (time.monotonic() - got[0].t_header_mono))) < 0.01
