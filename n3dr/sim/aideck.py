"""Simulated AI-deck: the wifi-img-streamer's bytes (CPX over TCP), rendered from the true pose.

Wire format, per TCP packet: ``[u16 LE length = 2 + len(payload)][route][function][payload]``
with route = ``dst HOST(3) | src GAP8(4) << 3 | lastPacket << 6`` (``0x23`` / ``0x63``) and
function = APP (5), version 0. Each frame is one 11-byte image header ``<BHHBBI`` (magic
0xBC, width, height, depth, format 0 raw / 1 JPEG, size) followed by the image bytes in
<= 1020-byte chunks, the last chunk flagged lastPacket. Raw colour is a Bayer mosaic that
``cv2.COLOR_BayerBG2BGR`` decodes, like the colour HM01B0 as the Bitcraze viewer shows it.
The ESP32 serves one client at a time: a second connection is closed at once.
"""

from __future__ import annotations

import struct

import numpy as np

CPX_TARGET_HOST = 3
CPX_TARGET_GAP8 = 4
CPX_FUNCTION_APP = 5
CPX_MTU_PAYLOAD = 1020
IMG_MAGIC = 0xBC
IMG_HEADER_FMT = "<BHHBBI"
FORMAT_RAW = 0
FORMAT_JPEG = 1


def cpx_packet(payload: bytes, *, last: bool, function: int = CPX_FUNCTION_APP,
               src: int = CPX_TARGET_GAP8, dst: int = CPX_TARGET_HOST) -> bytes:
    """One length-prefixed CPX packet as the ESP32 forwards it to the TCP client."""
    if len(payload) > CPX_MTU_PAYLOAD:
        raise ValueError(f"CPX payload of {len(payload)} bytes exceeds {CPX_MTU_PAYLOAD}")
    route = (dst & 0x07) | ((src & 0x07) << 3) | (0x40 if last else 0)
    return struct.pack("<HBB", len(payload) + 2, route, function & 0x3F) + payload


def encode_image(img: np.ndarray, *, mode: str, fmt: str, jpeg_quality: int = 85) -> tuple[bytes, int]:
    """Encode a camera image for the streamer. ``img`` (H, W) grey or (H, W, 3) RGB uint8.

    Returns ``(payload bytes, format code)``: raw grey, raw Bayer BG mosaic (colour), or JPEG.
    """
    import cv2

    from n3dr.sim.camera import rgb_to_bayer_bg

    if fmt == "raw":
        data = img if mode == "bw" else rgb_to_bayer_bg(img)
        return np.ascontiguousarray(data, np.uint8).tobytes(), FORMAT_RAW
    if fmt == "jpeg":
        src = img if img.ndim == 2 else img[..., ::-1]
        ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes(), FORMAT_JPEG
    raise ValueError(f"camera format must be raw or jpeg, not {fmt!r}")


def frame_packets(data: bytes, width: int, height: int, fmt_code: int, *, depth: int = 1,
                  truncate_to: int | None = None) -> list[bytes]:
    """The CPX packets of one frame: the image header, then ``data`` in <= 1020-byte chunks.

    ``truncate_to`` (a fault) sends only the first bytes of the image while the header still
    announces the full size.
    """
    out = [cpx_packet(struct.pack(IMG_HEADER_FMT, IMG_MAGIC, width, height, depth, fmt_code, len(data)), last=True)]
    body = data if truncate_to is None else data[:truncate_to]
    n = len(body)
    for i in range(0, n, CPX_MTU_PAYLOAD):
        chunk = body[i:i + CPX_MTU_PAYLOAD]
        out.append(cpx_packet(chunk, last=i + CPX_MTU_PAYLOAD >= n))
    return out


def corrupt_bytes(data: bytes, rng: np.random.Generator, *, fraction: float = 0.01) -> bytes:
    """Flip random bytes of ``data`` (a fault): ``fraction`` of them, at least one."""
    arr = np.frombuffer(data, np.uint8).copy()
    n = max(1, int(len(arr) * fraction))
    idx = rng.integers(0, len(arr), n)
    arr[idx] ^= rng.integers(1, 256, n).astype(np.uint8)
    return arr.tobytes()


def decode_frames(stream: bytes) -> list[dict]:
    """Reference decoder (the Bitcraze viewer's logic) for tests and tools.

    Parses a byte stream of CPX packets and returns frames as dicts with the header fields
    and ``data`` (exactly ``size`` bytes, or fewer for a stream cut short).
    """
    frames, i, cur = [], 0, None
    while i + 4 <= len(stream):
        length, route, function = struct.unpack("<HBB", stream[i:i + 4])
        payload = stream[i + 4:i + 2 + length]
        i += 2 + length
        if function & 0x3F != CPX_FUNCTION_APP:
            continue
        if cur is None or len(cur["data"]) >= cur["size"]:
            if len(payload) == 11 and payload[0] == IMG_MAGIC:
                magic, w, h, depth, fmt, size = struct.unpack(IMG_HEADER_FMT, payload)
                cur = {"width": w, "height": h, "depth": depth, "format": fmt, "size": size, "data": bytearray()}
                frames.append(cur)
            continue
        cur["data"] += payload
    return frames
