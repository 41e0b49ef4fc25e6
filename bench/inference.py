"""Benchmark: per-frame perception latency of the LVD network with its feature cache.

Renders real camera frames (vehicle.sim.render, the expert's drive along one route, the world's
obstacles drawn, 640 x 360 RGB), then times per frame, after a warm-up, on the same frames:
  lvd cached    - perception.inference.LvdPerception.on_frame: preprocess, one CNN encode, the
                  augmented memory, the LSTMs and heads (c, w, the 36 candidates' scores, the
                  free distances: the shipped network's shape), the large layers in int8
                  (perception.int8_linear: what the daemon runs on x86)
  lvd + route map - the same with the route's offset map as a fourth input channel
                  (perception.route_map, drawn from the pose every frame: what the map costs)
  lvd + detector - lvd cached with LVD-NMPC's detector check as the perception child runs it: after
                  the network the camera obstacle detector starts on this frame on the check's
                  thread and the last frame's circles are read (control.policies.detector_check,
                  `models.lvd_detector_check`: the detection runs a frame behind, back to back
                  beside the next call's network, at 10 Hz in the time between frames)
  lvd + detector serial - the same with this frame's detection after the network (the peer: the
                  detector on the frame's latency)
  check on control - the check's work once a frame on the control side (the daemon's main process):
                  the candidates built and the tracks' free distances and penalties
  lvd float32   - the same network in float32 throughout (the peer of int8)
  lvd re-encode - float32 with reencode=True: the CNN runs on all tau_i frames every frame (the peer)
  pilotnet      - perception.inference.PilotNetPerception.on_frame (one frame -> steering)
Each is measured with 1 and 2 torch threads, back to back, and lvd cached, float32 and the two
detector rows once more at one thread paced at the daemon's 10 Hz ("@10Hz": the weights are cold in
the caches at every call, as in the daemon, and the detection a frame behind has finished).
The machine has 2 cores, shared: others use the CPU too, so run it a few times; wall time and
this process's CPU time per call are both shown, with the load average when each row finished.
The weights are random: latency does not depend on them.
Target: lvd cached p99 <= 5 ms. Last line: lvd_p99_ms=<n> lvd_map_p99_ms=<n> lvd_detector_p99_ms=<n>
lvd_float_p99_ms=<n> pilotnet_p99_ms=<n>
(back to back, the default thread count), lvd_10hz_p99_ms=<n> (int8, paced) and
lvd_detector_10hz_p99_ms=<n> (int8 with the detector check, paced: the daemon's case).

Usage: .venv/bin/python bench/inference.py [--frames 200] [--calls 400] [--repeats 2] [--threads 1,2]
                                          [--route s-bend] [--preset passenger-car]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from control.policies.detector_check import DetectorCheck
from control.policies.factory import circle_detector
from control.policies.interface import RouteView, Sighting, VehicleState
from perception.candidates import CandidateSettings, build_candidates
from perception.inference import DEFAULT_THREADS, LvdPerception, PilotNetPerception
from perception.int8_linear import available, quantize_for_inference
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.pilotnet import PilotNet, PilotNetConfig
from perception.train.candidate_scores import FREE_RANGE
from vehicle.params import VehicleParams, preset
from vehicle.sim.expert import run_episode
from vehicle.sim.render import Camera
from vehicle.sim.routes import road
from vehicle.sim.world import make_world, training_seeds

PACED_PERIOD = 0.1  # s, the daemon runs the network at the 10 Hz its memory was trained on
CANDIDATES = CandidateSettings(sight=FREE_RANGE)  # the shipped weights' route candidates
PACED_CALLS = 150  # calls per paced run (15 s each)
# the back-to-back rows whose best p99 is a headline figure, and its key on the last line
HEADLINE_KEYS = {
    "lvd cached": "lvd",
    "lvd + route map": "lvd_map",
    "lvd + detector": "lvd_detector",
    "lvd float32": "lvd_float",
    "pilotnet": "pilotnet",
}

Frame = tuple[NDArray[np.uint8], float, NDArray[np.float64]]


def render_frames(
    route: str, params: VehicleParams, n: int, rate_hz: float = 20.0
) -> tuple[list[Frame], NDArray[np.float64]]:
    """n (image, stamp, state) along the expert's drive of `route`, and the route polyline [K, 2]."""
    r = road(route)
    world = make_world(r, params, training_seeds(1)[0])
    ep = run_episode(world)
    cam = Camera.for_vehicle(params)
    stamps = np.arange(n) / rate_hz
    stamps = stamps[stamps <= ep.t[-1]]
    frames: list[Frame] = []
    for k, t in enumerate(stamps):
        i = int(np.searchsorted(ep.t, t))
        pose = (float(ep.x[i]), float(ep.y[i]), float(ep.heading[i]))
        img = cam.render_world(world, pose, float(t), frame=k)
        state = np.array([*pose, ep.speed[i], ep.steer[i]])
        frames.append((img, float(t), state))
    return frames, r.to_waypoints(0.5 * params.length)[:, :2]


def time_calls(
    call: Callable[[int], object], n: int, warmup: int, max_s: float, period: float = 0.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(wall ms, process CPU ms) per call, at most n calls or max_s seconds; `period` > 0 (s):
    one call per period, sleeping in between. CPU time counts only this process's work: on a
    shared machine wall time also holds the waits for a core."""
    for k in range(warmup):
        call(k)
    wall, cpu = [], []
    start = time.perf_counter()
    for k in range(n):
        if period > 0:
            time.sleep(max(0.0, start + k * period - time.perf_counter()))
        c0, t0 = time.process_time(), time.perf_counter()
        call(warmup + k)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if t0 - start > max_s:
            break
    return np.array(wall) * 1e3, np.array(cpu) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="rendered frames (cycled for the timed calls)")
    ap.add_argument("--calls", type=int, default=400, help="timed calls per configuration")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--max-seconds", type=float, default=20.0, help="time cap per configuration (loaded machine)")
    ap.add_argument("--repeats", type=int, default=2, help="measure each configuration this many times")
    ap.add_argument("--threads", default="1,2", help="torch thread counts to measure, comma separated")
    ap.add_argument("--route", default="s-bend")
    ap.add_argument("--preset", default="passenger-car")
    args = ap.parse_args()

    cv2.setNumThreads(1)  # as the daemon's perception child: the detector's OpenCV on one thread
    params = preset(args.preset)
    t0 = time.perf_counter()
    frames, route_xy = render_frames(args.route, params, args.frames)
    print(f"rendered {len(frames)} frames of {args.route} ({args.preset}) in {time.perf_counter() - t0:.1f} s")
    torch.manual_seed(0)
    # the shipped shape: the free-distance head, and the candidates' scores computed every frame
    config = LvdNetConfig.for_vehicle(params, free_outputs=len(CANDIDATES.offsets), free_range=FREE_RANGE)
    lvd = LvdNet(config).eval()
    lvd8 = quantize_for_inference(lvd) if available() else lvd
    # the same with the route's offset map as a fourth input channel (drawn every frame: its cost)
    mapped_config = dataclasses.replace(config, route_map=True)
    mapped = LvdNet(mapped_config).eval()
    mapped8 = quantize_for_inference(mapped) if available() else mapped
    pilot = PilotNet(PilotNetConfig(steer_scale=params.max_steer)).eval()
    n_frames = len(frames)
    print(f"input {config.image_width}x{config.image_height}, tau_i={config.tau_i}, features={lvd.feature_dim}")

    def lvd_perception(net: LvdNet, threads: int, reencode: bool = False) -> LvdPerception:
        return LvdPerception(net, net.config, params, num_threads=threads, reencode=reencode, candidates=CANDIDATES)

    def lvd_call(p: LvdPerception) -> Callable[[int], object]:
        def call(k: int) -> object:
            img, _, state = frames[k % n_frames]
            return p.on_frame(img, 0.05 * k, state, route_xy)  # stamps increase across cycles

        return call

    route = RouteView.from_points(args.route, route_xy, width=np.full(len(route_xy), road(args.route).width_at(0.0)))
    brake = CANDIDATES.brake_fraction * params.max_decel

    def checked_call(p: LvdPerception, behind: bool = True) -> Callable[[int], object]:
        """The perception stage with the detector check, as the perception child runs it."""
        check = DetectorCheck(params, circle_detector(params), FREE_RANGE)

        def call(k: int) -> object:
            img, _, state = frames[k % n_frames]
            stamp, pose = 0.05 * k, (float(state[0]), float(state[1]), float(state[2]))
            out = p.on_frame(img, stamp, state, route_xy)
            if behind:
                check.detect_behind(img, stamp, pose)
            else:
                check.detect(img, pose)
            return out

        return call

    # the check's per-frame work on the control side (the daemon's main process): the candidates
    # built at the frame's first control tick and the tracks' assessment, on the sightings of the frames
    sighted = DetectorCheck(params, circle_detector(params), FREE_RANGE)
    sightings = [Sighting(0.05 * k, (float(s[0]), float(s[1]), float(s[2])), sighted.detect(im, tuple(s[:3])))
                 for k, (im, _, s) in enumerate(frames)]  # fmt: skip

    def assess_call(k: int) -> object:
        sg = sightings[k % n_frames]
        stamp = sg.stamp + 0.05 * n_frames * (k // n_frames)  # stamps increase across cycles
        _, _, state = frames[k % n_frames]
        vs = VehicleState(stamp=stamp, x=sg.pose[0], y=sg.pose[1], heading=sg.pose[2], speed=float(state[3]))
        cand = build_candidates(route_xy, sg.pose, vs.speed, max(vs.speed, 1.0), params, CANDIDATES)
        return sighted.assess(Sighting(stamp, sg.pose, sg.circles), vs, route, cand, brake, FREE_RANGE)

    def pilot_call(p: PilotNetPerception) -> Callable[[int], object]:
        def call(k: int) -> object:
            return p.on_frame(frames[k % n_frames][0], 0.05 * k)

        return call

    rows: list[tuple[str, int, int, int, float, float, float, float, float, float]] = []
    headline: dict[str, float] = {}
    thread_counts = [int(v) for v in args.threads.split(",")]
    if DEFAULT_THREADS not in thread_counts:
        thread_counts.append(DEFAULT_THREADS)
    for threads in thread_counts:
        for rep in range(args.repeats):
            calls: list[tuple[str, Callable[[int], object]]] = [
                ("lvd cached", lvd_call(lvd_perception(lvd8, threads))),
                ("lvd + route map", lvd_call(lvd_perception(mapped8, threads))),
                ("lvd + detector", checked_call(lvd_perception(lvd8, threads))),
                ("lvd + detector serial", checked_call(lvd_perception(lvd8, threads), behind=False)),
                ("check on control", assess_call),
                ("lvd float32", lvd_call(lvd_perception(lvd, threads))),
                ("lvd re-encode", lvd_call(lvd_perception(lvd, threads, reencode=True))),
                ("pilotnet", pilot_call(PilotNetPerception(pilot, num_threads=threads))),
            ]
            for name, call in calls:
                ms, cpu = time_calls(call, args.calls, args.warmup, args.max_seconds)
                med, p99, mx = (float(v) for v in np.percentile(ms, [50, 99, 100]))
                cpu_med, cpu_p99 = (float(v) for v in np.percentile(cpu, [50, 99]))
                rows.append((name, threads, rep, len(ms), med, p99, mx, cpu_med, cpu_p99, os.getloadavg()[0]))
                if threads == DEFAULT_THREADS:
                    key = HEADLINE_KEYS.get(name)
                    if key is not None:
                        headline[key] = min(headline.get(key, float("inf")), p99)  # best run: least disturbed
    # paced as in the daemon (the network at 10 Hz): the caches lose the weights between calls
    paced_calls = min(args.calls, PACED_CALLS)
    # (the detector check's detection then runs between the frames: what a frame waits for is the rest)
    paced = [
        ("lvd cached", lvd_call(lvd_perception(lvd8, DEFAULT_THREADS)), "lvd_10hz"),
        ("lvd float32", lvd_call(lvd_perception(lvd, DEFAULT_THREADS)), "lvd_float_10hz"),
        ("lvd + detector", checked_call(lvd_perception(lvd8, DEFAULT_THREADS)), "lvd_detector_10hz"),
        ("lvd + detector serial", checked_call(lvd_perception(lvd8, DEFAULT_THREADS), behind=False), None),
    ]
    for name, call, paced_key in paced:
        ms, cpu = time_calls(call, paced_calls, args.warmup, args.max_seconds, period=PACED_PERIOD)
        med, p99, mx = (float(v) for v in np.percentile(ms, [50, 99, 100]))
        cpu_med, cpu_p99 = (float(v) for v in np.percentile(cpu, [50, 99]))
        rows.append((f"{name} @10Hz", DEFAULT_THREADS, 0, len(ms), med, p99, mx, cpu_med, cpu_p99, os.getloadavg()[0]))
        if paced_key is not None:
            headline[paced_key] = p99

    print(f"\n{'path':<28}{'threads':>8}{'run':>4}{'calls':>6}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}", end="")
    print(f"{'cpu med ms':>12}{'cpu p99 ms':>12}{'load':>6}")
    for name, th, rep, n, med, p99, mx, cpu_med, cpu_p99, load in rows:
        print(
            f"{name:<28}{th:>8}{rep:>4}{n:>6}{med:>11.2f}{p99:>9.2f}{mx:>9.2f}{cpu_med:>12.2f}{cpu_p99:>12.2f}{load:>6.1f}"
        )
    print(f"\ntarget: lvd cached p99 <= 5 ms; headline = best of {args.repeats} runs at {DEFAULT_THREADS} thread(s)")
    print(
        f"load average (1 min) at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
        " (wall time includes waits for a core; CPU time does not, but still feels shared caches)"
    )
    print(
        f"paced at 10 Hz (daemon cadence): int8 p99 {headline['lvd_10hz']:.2f} ms, "
        f"float32 p99 {headline['lvd_float_10hz']:.2f} ms, int8 with the detector check p99 "
        f"{headline['lvd_detector_10hz']:.2f} ms"
    )
    print(
        f"lvd_p99_ms={headline['lvd']:.2f} lvd_map_p99_ms={headline['lvd_map']:.2f} "
        f"lvd_detector_p99_ms={headline['lvd_detector']:.2f} "
        f"lvd_float_p99_ms={headline['lvd_float']:.2f} "
        f"pilotnet_p99_ms={headline['pilotnet']:.2f} lvd_10hz_p99_ms={headline['lvd_10hz']:.2f} "
        f"lvd_detector_10hz_p99_ms={headline['lvd_detector_10hz']:.2f}"
    )


if __name__ == "__main__":
    main()
