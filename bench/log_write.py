"""Benchmark: MCAP log writing and Zenoh camera latency.

1. MCAP: a drive's worth of data - 640x360 JPEG camera at 30 Hz, odometry at 100 Hz, CAN at
   100 Hz (a command frame and a status frame per tick, raw + decoded) - written through
   `bridge.record.log_writer.LogWriter` as fast as it goes, once per compression (zstd, the default, against lz4
   and none), then once more at the data's real rate, with the open part fdatasync'd every
   second (the daemon's default) and without (the peer). Reported: MB/s of log data written, and
   the writer thread's CPU time per second of data (at the real rate: the share of one core it
   needs in a drive).
2. Zenoh: camera frames (the same JPEGs) published at 30 Hz and received decoded on an asyncio
   loop, publish -> decoded latency: two sessions in one process, and a publisher in another
   process (with and without Zenoh's shared-memory transport). Loopback only.

Usage: .venv/bin/python bench/log_write.py [--seconds 10] [--frames 200]
Last line: write_mb_s=<n> (zstd, as fast as it goes) writer_cpu_pct=<n> (zstd, real rate, 1 s
fdatasync) writer_cpu_nosync_pct=<n> (the same without it) zenoh_frame_p99_ms=<n> (cross-process,
shared memory).
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import cv2
import numpy as np

from bridge.record.log_writer import LogWriter
from bridge.wire.codec import decode, encode
from bridge.wire.messages import CameraFrame, CameraIntrinsics, Odometry
from bridge.zenoh.pubsub import LatestSubscriber, Publisher
from bridge.zenoh.session import ZenohSettings, free_loopback_port, open_session
from vehicle.can_db import STEERING_COMMAND, STEERING_STATUS, FrameEncoder, frame_spec
from vehicle.params import PASSENGER_CAR

WIDTH, HEIGHT = 640, 360
CAMERA_HZ, ODOMETRY_HZ, CAN_HZ = 30, 100, 100
JPEG_QUALITY = 85
INTRINSICS = CameraIntrinsics(fx=500.0, fy=500.0, cx=WIDTH / 2, cy=HEIGHT / 2)
VEHICLE = "bench"


def road_jpegs(count: int, seed: int = 0) -> list[bytes]:
    """Road-like 640x360 pictures with sensor noise, JPEG-encoded (realistic sizes)."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(count):
        image = np.empty((HEIGHT, WIDTH, 3), np.uint8)
        image[: HEIGHT // 2] = (200, 170, 120)  # sky
        image[HEIGHT // 2 :] = (90, 90, 90)  # asphalt
        shift = int(40 * np.sin(k / 10))
        for x0 in (-250, 250):  # lane edges converging at the horizon
            cv2.line(image, (WIDTH // 2 + shift, HEIGHT // 2), (WIDTH // 2 + x0 * 2, HEIGHT), (240, 240, 240), 6)
        noise = rng.normal(0, 6, image.shape)
        image = np.clip(image + noise, 0, 255).astype(np.uint8)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok
        frames.append(jpeg.tobytes())
    return frames


def camera_frame(jpeg: bytes, seq: int, stamp: float) -> CameraFrame:
    return CameraFrame(stamp=stamp, seq=seq, width=WIDTH, height=HEIGHT, intrinsics=INTRINSICS, data=jpeg)


# --- MCAP -----------------------------------------------------------------------------------


def drive_items(jpegs: list[bytes], seconds: float) -> list[tuple[object, int]]:
    """`seconds` of drive data, built ahead so the timing is the writer's, not the producer's."""
    cmd, status = FrameEncoder(frame_spec(STEERING_COMMAND)), FrameEncoder(frame_spec(STEERING_STATUS))
    t0 = time.time()
    items: list[tuple[object, int]] = []
    cam_seq = 0
    for k in range(int(seconds * CAN_HZ)):  # one 10 ms tick of data per iteration
        t = t0 + k / CAN_HZ
        t_ns = int(t * 1e9)
        items.append((Odometry(stamp=t, seq=k, x=0.1 * k, y=0.0, heading=0.0, speed=10.0, yaw_rate=0.0), t_ns))
        if k % (CAN_HZ // CAMERA_HZ) == 0 and cam_seq < seconds * CAMERA_HZ:
            items.append((camera_frame(jpegs[cam_seq % len(jpegs)], cam_seq, t), t_ns))
            cam_seq += 1
        for encoder, signals, is_rx in (
            (cmd, {"Enable": 1, "SteeringAngleCmd": 0.01}, False),
            (status, {"State": 1, "FaultCode": 0, "MeasuredAngle": 0.01}, True),
        ):
            frame = can.Message(
                timestamp=t,
                arbitration_id=encoder.spec.frame_id,
                data=encoder.encode(signals),
                is_extended_id=False,
                is_rx=is_rx,
            )
            items.append((frame, t_ns))
    return items


def write_drive(
    items: list[tuple[object, int]],
    seconds: float,
    compression: str,
    log_dir: Path,
    *,
    realtime: bool = False,
    sync_interval_s: float | None = 1.0,
) -> dict[str, float]:
    """Write the items as fast as the writer takes them (or at their own rate, `realtime`);
    MB/s and the writer thread's CPU time per second of data. `sync_interval_s`: the open part's
    fdatasync interval (the daemon's default 1 s; None: at a part's end only)."""
    writer = LogWriter(
        log_dir,
        f"bench-{compression}",
        vehicle=PASSENGER_CAR,
        compression=compression,  # type: ignore[arg-type]
        sync_interval_s=sync_interval_s,
    )
    start = time.perf_counter()
    first_ns = items[0][1]
    for item, t_ns in items:
        if realtime:
            time.sleep(max(0.0, (t_ns - first_ns) / 1e9 - (time.perf_counter() - start)))
        submit = writer.write_can if isinstance(item, can.Message) else writer.write
        while not submit(item, t_ns):  # type: ignore[arg-type]
            time.sleep(0.001)  # queue full: the producer waits so nothing is dropped in the bench
    writer.close()
    elapsed = time.perf_counter() - start
    stats = writer.stats
    size = sum(p.stat().st_size for p in writer.parts)
    return {
        "mb_s": size / 1e6 / elapsed,
        "cpu_pct": 100.0 * stats.writer_cpu_s / seconds,
        "size_mb": size / 1e6,
        "realtime_x": seconds / elapsed,
        "dropped": float(stats.total_dropped),
    }


# --- Zenoh ----------------------------------------------------------------------------------


def publish_frames(port: int, frames: int, shm: bool) -> None:
    """The publisher side (also run as a subprocess): frames at 30 Hz, stamped at publish."""
    jpegs = road_jpegs(8)
    settings = ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=shm)
    with open_session(settings) as session, Publisher(session, VEHICLE, CameraFrame) as pub:
        deadline = time.monotonic() + 10.0
        while not pub.matching:
            if time.monotonic() > deadline:
                raise SystemExit("no subscriber appeared")
            time.sleep(0.01)
        time.sleep(0.2)
        period = 1.0 / CAMERA_HZ
        next_t = time.monotonic()
        for seq in range(frames):
            pub.publish(camera_frame(jpegs[seq % len(jpegs)], seq, time.time()))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))


async def receive_latencies(port: int, frames: int, shm: bool, cross_process: bool) -> list[float]:
    settings = ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=shm)
    latencies: list[float] = []
    with open_session(settings) as session:
        async with LatestSubscriber(session, VEHICLE, CameraFrame) as sub:
            if cross_process:
                args = [sys.executable, __file__, "--publish", str(port), "--frames", str(frames)]
                publisher = subprocess.Popen([*args, *([] if shm else ["--no-shm"])])
                task = None
            else:
                publisher = None
                task = asyncio.get_running_loop().run_in_executor(None, publish_frames, port, frames, shm)
            try:
                while len(latencies) < frames:
                    try:
                        msg = await sub.next(timeout=5.0)
                    except TimeoutError:
                        break
                    latencies.append((time.time() - msg.stamp) * 1e3)
                    if msg.seq == frames - 1:
                        break
            finally:
                if publisher is not None:
                    publisher.wait(timeout=30)
                if task is not None:
                    await task
    return latencies


def zenoh_row(frames: int, shm: bool, cross_process: bool) -> dict[str, float]:
    lat = asyncio.run(receive_latencies(free_loopback_port(), frames, shm, cross_process))
    if not lat:
        return {"p50": float("nan"), "p99": float("nan"), "received": 0.0}
    a = np.asarray(lat)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "received": float(len(a))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of drive data to write (default 10)")
    parser.add_argument("--frames", type=int, default=200, help="camera frames per Zenoh row (default 200)")
    parser.add_argument("--publish", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--no-shm", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish is not None:  # the subprocess publisher
        publish_frames(args.publish, args.frames, not args.no_shm)
        return

    jpegs = road_jpegs(30)
    sizes = [len(j) for j in jpegs]
    print(f"JPEG 640x360 q{JPEG_QUALITY}: {np.mean(sizes) / 1e3:.0f} kB mean", flush=True)
    assert decode(encode(camera_frame(jpegs[0], 0, 1.0)), CameraFrame).data == jpegs[0]
    mcap_rows: dict[str, dict[str, float]] = {}
    items = drive_items(jpegs, args.seconds)
    with tempfile.TemporaryDirectory() as tmp:
        for compression in ("zstd", "lz4", "none"):
            print(f"writing {args.seconds:.0f} s of drive data, {compression} ...", flush=True)
            mcap_rows[compression] = write_drive(items, args.seconds, compression, Path(tmp))
        print(f"writing {args.seconds:.0f} s of drive data at its real rate, zstd ...", flush=True)
        mcap_rows["zstd, real time"] = write_drive(items, args.seconds, "zstd", Path(tmp), realtime=True)
        print(f"writing {args.seconds:.0f} s at its real rate, zstd, without the 1 s fdatasync (peer) ...", flush=True)
        mcap_rows["zstd, rt, no sync"] = write_drive(
            items, args.seconds, "zstd", Path(tmp), realtime=True, sync_interval_s=None
        )
    zenoh_rows: dict[str, dict[str, float]] = {}
    for name, shm, cross in (
        ("in-process", True, False),
        ("cross-process shm", True, True),
        ("cross-process tcp", False, True),
    ):
        print(f"zenoh camera latency, {name} ...", flush=True)
        zenoh_rows[name] = zenoh_row(args.frames, shm, cross)

    print()
    print(f"{'MCAP compression':<18} {'MB/s':>8} {'writer CPU':>11} {'x realtime':>11} {'size MB':>8} {'dropped':>8}")
    for name, r in mcap_rows.items():
        print(
            f"{name:<18} {r['mb_s']:8.1f} {r['cpu_pct']:10.1f}% {r['realtime_x']:11.1f} "
            f"{r['size_mb']:8.1f} {r['dropped']:8.0f}"
        )
    print()
    print(f"{'Zenoh camera':<18} {'p50 ms':>8} {'p99 ms':>8} {'received':>9}")
    for name, r in zenoh_rows.items():
        print(f"{name:<18} {r['p50']:8.2f} {r['p99']:8.2f} {r['received']:9.0f}")
    print()
    burst, real, zen = mcap_rows["zstd"], mcap_rows["zstd, real time"], zenoh_rows["cross-process shm"]
    nosync = mcap_rows["zstd, rt, no sync"]
    print(
        f"write_mb_s={burst['mb_s']:.1f} writer_cpu_pct={real['cpu_pct']:.1f} "
        f"writer_cpu_nosync_pct={nosync['cpu_pct']:.1f} zenoh_frame_p99_ms={zen['p99']:.2f}"
    )


if __name__ == "__main__":
    main()
