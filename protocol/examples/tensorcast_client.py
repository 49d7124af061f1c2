#!/usr/bin/env python3
"""A complete tensorcast protocol v1 client: a starting point for your own scripts.

It connects, says hello (with a token), loads a dataset, patches the scene, renders one frame
to a file, then streams while orbiting the camera at 60 Hz, acknowledging every frame and
measuring motion-to-photon latency from the state seq in each frame header. PROTOCOL.md (next
to this folder) is the contract; the comments name its sections.

Needs Python 3.10+ and the `websockets` package (10.x or later). On Debian/Ubuntu:
    apt-get install python3-websockets
    /usr/bin/python3 tensorcast_client.py wss://localhost:8700/v1 --ca cert.pem

The token comes from the environment variable TENSORCAST_TOKEN or from --token-file, never from
the command line (where other users could read it in the process list). An --open server
needs none.
"""
import argparse
import asyncio
import json
import math
import os
import ssl
import struct
import sys
import time

import websockets

# PROTOCOL.md "Frames": a 64-byte little-endian header, then the encoded image.
FRAME_HEADER = struct.Struct("<4sHHQQIIBBBBIfffQf")
assert FRAME_HEADER.size == 64
ENCODINGS = {1: "PNG", 2: "JPEG"}
LEVELS = {1: "interactive", 2: "full", 3: "lossless"}
FLAG_LOSSLESS, FLAG_420, FLAG_STREAM = 1, 2, 4


class ClientError(Exception):
    """A failure worth stopping for; main() prints it and exits 1."""


def parse_frame(data):
    """Decodes a binary frame into a dict, checking it as PROTOCOL.md "Frames" asks."""
    if len(data) < 64:
        raise ClientError(f"frame of {len(data)} bytes is shorter than its 64-byte header")
    (magic, header_size, version, frame, state_seq, width, height, encoding, flags, level,
     _reserved, payload_size, render_ms, readback_ms, encode_ms, request_seq,
     server_ms) = FRAME_HEADER.unpack_from(data)
    if magic != b"TCF1":
        raise ClientError(f"bad frame magic {magic!r}")
    # Later versions may append header fields: the payload starts at the header size.
    if header_size < 64 or header_size + payload_size > len(data):
        raise ClientError(f"bad frame sizes: header {header_size}, payload {payload_size}, "
                          f"message {len(data)}")
    return dict(frame=frame, version=version, state_seq=state_seq, width=width, height=height,
                encoding=ENCODINGS.get(encoding, f"encoding {encoding}"), flags=flags,
                level=LEVELS.get(level, f"level {level}"), render_ms=render_ms,
                readback_ms=readback_ms, encode_ms=encode_ms, request_seq=request_seq,
                server_ms=server_ms, payload=data[header_size:header_size + payload_size])


def describe(f):
    chroma = " 4:2:0" if f["flags"] & FLAG_420 else ""
    return (f"frame {f['frame']} {f['level']} {f['encoding']}{chroma} {f['width']}x{f['height']} "
            f"{len(f['payload'])} bytes, state seq {f['state_seq']}, server {f['server_ms']:.1f} ms "
            f"(render {f['render_ms']:.1f}, readback {f['readback_ms']:.1f}, "
            f"encode {f['encode_ms']:.1f})")


def check_message(msg):
    """Handles the server messages that can come at any time; returns the others."""
    if msg.get("type") == "error":
        where = f" field={msg['field']}" if "field" in msg else ""
        print(f"error: code={msg.get('code')}{where} fatal={str(msg.get('fatal')).lower()}: "
              f"{msg.get('message')}", file=sys.stderr)
        if msg.get("fatal"):
            raise ClientError(f"the server closed the session: {msg.get('code')}")
    elif msg.get("type") == "shutdown":
        print(f"shutdown: {msg.get('reason')} (closing in {msg.get('close_in_ms')} ms)",
              file=sys.stderr)
        raise ClientError("the server is shutting down")
    return msg


async def receive(ws, timeout=30):
    """The next message: a dict for text (errors and shutdown handled), a dict for a frame."""
    try:
        data = await asyncio.wait_for(ws.recv(), timeout)
    except asyncio.TimeoutError:
        raise ClientError(f"nothing from the server for {timeout} s") from None
    if isinstance(data, bytes):
        return parse_frame(data)
    return check_message(json.loads(data))


async def expect(ws, wanted):
    """Waits for the text message of type `wanted`; other messages in between are errors."""
    while True:
        msg = await receive(ws)
        if msg.get("type") == wanted:
            return msg
        if msg.get("type") == "error":
            raise ClientError(f"expected {wanted}, got error {msg.get('code')}")
        if msg.get("type") != "progress":
            raise ClientError(f"expected {wanted}, got {msg.get('type', 'a frame')}")
        print(f"progress: {msg['stage']} {msg['fraction'] * 100:.0f}%")


async def send(ws, **msg):
    await ws.send(json.dumps(msg))


def rotate(v, axis, angle):
    """Rodrigues' rotation of vector v about the unit vector axis."""
    c, s = math.cos(angle), math.sin(angle)
    dot = sum(a * b for a, b in zip(v, axis))
    cross = [axis[1] * v[2] - axis[2] * v[1], axis[2] * v[0] - axis[0] * v[2],
             axis[0] * v[1] - axis[1] * v[0]]
    return [v[i] * c + cross[i] * s + axis[i] * dot * (1 - c) for i in range(3)]


def percentile(values, p):
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(p / 100 * len(s)) - 1))]


async def stream(ws, args, camera, seq, last_seq):
    """Streams while orbiting; returns the frames received and the last update's seq.

    seq is the last seq used, last_seq the seq of the newest update (the current state).
    """
    sent = {}       # update seq -> time.monotonic() when it was sent
    frames = []     # (header dict, latency s or None)
    errors = 0
    settled = asyncio.Event()

    async def receiver():
        nonlocal errors
        while True:
            msg = await receive(ws)
            if "payload" not in msg:
                if msg.get("type") == "error":
                    errors += 1  # non-fatal (already printed): go on, fail at the end
                continue
            now = time.monotonic()
            await send(ws, type="ack", frame=msg["frame"])  # flow control: ack every frame
            t = sent.get(msg["state_seq"])
            frames.append((msg, None if t is None else now - t))
            if args.verbose:
                print("  " + describe(msg))
            # Settled: the newest state at the last rung of the ladder.
            final = "lossless" if args.lossless else "full"
            if msg["state_seq"] == last_seq and msg["level"] == final:
                settled.set()

    # The first stream frame shows the state as it is: its newest input is the stream message.
    sent[last_seq] = time.monotonic()
    await send(ws, type="stream", enabled=True, lossless=args.lossless)
    task = asyncio.create_task(receiver())
    try:
        eye0 = [e - t for e, t in zip(camera["eye"], camera["target"])]
        up = camera["up"]
        n = math.sqrt(sum(u * u for u in up))
        axis = [u / n for u in up]
        start, period, i = time.monotonic(), 1 / args.rate, 0
        while time.monotonic() - start < args.seconds:
            i += 1
            angle = math.radians(args.degrees_per_s) * i * period
            eye = [t + d for t, d in zip(camera["target"], rotate(eye0, axis, angle))]
            seq += 1
            sent[seq] = time.monotonic()
            last_seq = seq
            settled.clear()  # a new state: wait for its own settled frames
            # A camera patch may give only the members that change once a camera is set.
            await send(ws, type="update", seq=seq, scene={"camera": {"eye": eye}})
            if task.done():
                break  # the receiver failed: its exception is raised below
            next_time = min(start + (i + 1) * period, start + args.seconds)
            await asyncio.sleep(max(0.0, next_time - time.monotonic()))
        print(f"orbit: sent {i} camera updates in {time.monotonic() - start:.2f} s")
        # When the hand stops the ladder sends a full frame, then (if asked) a lossless one.
        waiter = asyncio.create_task(settled.wait())
        await asyncio.wait([waiter, task], timeout=args.settle_timeout,
                           return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        if task.done():
            task.result()  # raises what stopped the receiver
        if not settled.is_set():
            raise ClientError(f"no settled frame of update {last_seq} within "
                              f"{args.settle_timeout} s")
        await send(ws, type="stream", enabled=False)
    finally:
        task.cancel()
    if errors:
        raise ClientError(f"{errors} error(s) during the stream")
    return frames, last_seq


def summarise(frames, last_seq):
    numbers = [f["frame"] for f, _ in frames]
    gaps = numbers != list(range(numbers[0], numbers[0] + len(numbers)))
    print(f"frames: received {len(frames)}, numbers {numbers[0]}..{numbers[-1]}"
          f"{' WITH GAPS' if gaps else ' without gaps'}, acked every frame up to {numbers[-1]}")
    print(f"{'level':<12}{'frames':>7}{'p50 ms':>9}{'p95 ms':>9}{'mean bytes':>12}"
          f"{'server ms':>11}")
    for level in LEVELS.values():
        rows = [(f, lat) for f, lat in frames if f["level"] == level]
        if not rows:
            continue
        lat = [x * 1000 for _, x in rows if x is not None]
        p50 = f"{percentile(lat, 50):.1f}" if lat else "-"
        p95 = f"{percentile(lat, 95):.1f}" if lat else "-"
        size = sum(len(f["payload"]) for f, _ in rows) / len(rows)
        server = sum(f["server_ms"] for f, _ in rows) / len(rows)
        print(f"{level:<12}{len(rows):>7}{p50:>9}{p95:>9}{size:>12.0f}{server:>11.1f}")
    for level in ("full", "lossless"):
        last = [f for f, _ in frames if f["level"] == level and f["state_seq"] == last_seq]
        if last:
            print(f"final {level}: " + describe(last[-1]))
    return not gaps


async def run(args, token):
    ssl_ctx = None
    if args.url.startswith("wss://"):
        # --ca trusts a given certificate (such as deploy/make-dev-cert.sh's); --insecure
        # skips every check, for a throwaway development server only.
        ssl_ctx = ssl.create_default_context(cafile=args.ca)  # None: the system's CAs
        if args.insecure:
            ssl_ctx.check_hostname = False
            ssl_ctx.verify_mode = ssl.CERT_NONE
    # Lossless frames of a large viewport are big: allow messages up to 256 MiB.
    async with websockets.connect(args.url, ssl=ssl_ctx, max_size=256 << 20,
                                  open_timeout=args.timeout) as ws:
        try:
            return await session(ws, args, token)
        except ClientError:
            # After a fatal error the server closes: report its close code too.
            try:
                await asyncio.wait_for(ws.wait_closed(), 2)
            except asyncio.TimeoutError:
                pass
            if ws.close_code is not None:
                print(f"connection closed: code {ws.close_code} {ws.close_reason}".rstrip(),
                      file=sys.stderr)
            raise


async def session(ws, args, token):
    hello = {"protocol": 1, "client": "tensorcast_client.py"}
    if token:
        hello["token"] = token
    await send(ws, type="hello", **hello)
    welcome = await expect(ws, "welcome")
    caps = welcome.get("capabilities", {})
    print(f"welcome: user={welcome['user']} role={welcome['role']} server={welcome['server']} "
          f"renderer={welcome.get('renderer')!r}")
    print(f"capabilities: encodings={','.join(caps.get('encodings', []))} "
          f"features={','.join(caps.get('features', []))}")
    print(f"limits: {json.dumps(caps.get('limits', {}))}")
    print(f"ladder: {json.dumps(caps.get('ladder', {}))}")
    for d in welcome["datasets"]:
        print(f"dataset: {d['id']}: {d.get('title', '')}")
    dataset = args.dataset or welcome["datasets"][0]["id"]

    seq = 1  # one counter for every seq: update seqs must increase
    await send(ws, type="load", dataset=dataset, seq=seq, progress=True)
    loaded = await expect(ws, "loaded")
    print(f"loaded: {loaded['dataset']} dims={loaded['dims']} bounds={json.dumps(loaded['bounds'])}")

    # The scene update is a JSON merge patch; a valid one has no reply.
    width, height = args.size
    scene = {"viewport": {"width": width, "height": height},
             "camera": loaded["default_camera"], "quality": {"preset": args.quality}}
    seq += 1
    update_seq = seq
    await send(ws, type="update", seq=seq, scene=scene)
    # The render's frame comes after any reply to the update, so an error shows up first.
    seq += 1
    await send(ws, type="render", seq=seq, level="lossless")
    frame = await receive(ws)
    if "payload" not in frame:
        raise ClientError(f"expected the rendered frame, got {frame.get('type')}"
                          f" {frame.get('code', '')}".rstrip())
    if frame["request_seq"] != seq:
        raise ClientError(f"frame answers render seq {frame['request_seq']}, expected {seq}")
    with open(args.out, "wb") as f:
        f.write(frame["payload"])
    print(f"render: {describe(frame)}")
    print(f"saved: {args.out} ({frame['encoding']}, {len(frame['payload'])} bytes)")

    if args.seconds > 0:
        frames, last_seq = await stream(ws, args, loaded["default_camera"], seq, update_seq)
        if not summarise(frames, last_seq):
            raise ClientError("stream frame numbers have gaps")
    return 0


def main():
    p = argparse.ArgumentParser(
        description="Example tensorcast protocol v1 client: hello, load, update, render, stream.",
        epilog="The token is read from $TENSORCAST_TOKEN or --token-file (not needed by an --open "
               "server). Exit status: 0 on success, 1 on any failure, 2 for bad arguments.")
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8700/v1",
                   help="server URL, ws:// or wss:// (default %(default)s)")
    p.add_argument("--ca", metavar="FILE", help="PEM certificate to trust for wss:// "
                   "(such as the one from deploy/make-dev-cert.sh)")
    p.add_argument("--insecure", action="store_true",
                   help="wss:// without verifying the certificate (development only)")
    p.add_argument("--token-file", metavar="FILE", help="read the token from FILE "
                   "(default: $TENSORCAST_TOKEN)")
    p.add_argument("--dataset", help="catalogue id to load (default: the first offered)")
    p.add_argument("--size", default="512x512", help="viewport WxH (default %(default)s)")
    p.add_argument("--quality", default="balanced", help="quality preset (default %(default)s)")
    p.add_argument("--out", default="frame.png", help="file for the rendered lossless frame "
                   "(default %(default)s)")
    p.add_argument("--seconds", type=float, default=3.0,
                   help="how long to orbit while streaming; 0 skips the stream (default "
                        "%(default)s)")
    p.add_argument("--rate", type=float, default=60.0, help="camera updates per second "
                   "(default %(default)s)")
    p.add_argument("--degrees-per-s", type=float, default=90.0, help="orbit speed")
    p.add_argument("--no-lossless", dest="lossless", action="store_false",
                   help="stream without the final lossless PNG")
    p.add_argument("--settle-timeout", type=float, default=10.0, help="seconds to wait for "
                   "the settled frames after the orbit (default %(default)s)")
    p.add_argument("--timeout", type=float, default=10.0, help="connect timeout, seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="print every stream frame")
    args = p.parse_args()
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
        args.size = (w, h)
    except ValueError:
        p.error(f"--size {args.size}: expected WxH, such as 256x256")
    if args.ca and args.insecure:
        p.error("give --ca or --insecure, not both")

    token = os.environ.get("TENSORCAST_TOKEN", "")
    if args.token_file:
        try:
            with open(args.token_file) as f:
                token = f.read().strip()
        except OSError as e:
            p.error(f"--token-file: {e}")
    try:
        return asyncio.run(run(args, token))
    except ClientError as e:
        print(f"tensorcast_client: {e}", file=sys.stderr)
    except websockets.exceptions.ConnectionClosed as e:
        print(f"tensorcast_client: connection closed: code {e.code} {e.reason}".rstrip(),
              file=sys.stderr)
    except (OSError, ssl.SSLError, websockets.exceptions.InvalidHandshake,
            asyncio.TimeoutError) as e:
        print(f"tensorcast_client: cannot connect to {args.url}: {e!r}", file=sys.stderr)
    except KeyboardInterrupt:
        print("tensorcast_client: interrupted", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
