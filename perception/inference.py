"""The live per-frame perception path used by the daemon, the simulator evaluation and replay.

`LvdPerception.on_frame`: preprocess the frame, encode it once with the CNN, push the features
and the vehicle state into the augmented memory, run the LSTMs and heads on the cached sequence
under torch.inference_mode() and return (c, w) with the stage latency. `PilotNetPerception` is
the end-to-end baseline (one frame -> steering angle and speed).

Threads: torch's intra-op pool is process-wide. The default `num_threads=1` leaves the second of
the two cores to the MPC and the event loop. At batch 1 a second intra-op thread buys little even
on an idle machine, and on the shared 2-core machine it made p99 latency explode (hundreds of ms in
bench/inference.py: the worker thread waits for a core while the other spins). Pass None to leave
torch's setting alone.

Bad input (wrong image, non-finite state, stamps going backwards) and non-finite network output
raise PerceptionError (a ValueError) with the reason; each is counted in `errors`.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from perception.candidates import SCORE_TEMPERATURE, CandidateSettings, candidate_descriptors
from perception.frames import preprocess
from perception.geometry import candidate_set
from perception.lvd_net import LvdNet, LvdNetConfig
from perception.memory import AugmentedMemory
from perception.pilotnet import PilotNet, pilotnet_preprocess
from perception.route_line import check_route
from perception.route_map import drawing_geometry, offset_map
from vehicle.camera import CameraGeometry
from vehicle.params import VehicleParams

FloatArray = NDArray[np.float64]
DEFAULT_THREADS = 1
# of the free-distance head's range: a prediction above this reads as nothing in the way (inf), so
# that the head's error near its ceiling does not cap the speed where the road is clear
CLEAR_FRACTION = 0.9


class PerceptionError(ValueError):
    """A frame that could not be turned into a valid output (the reason is in the message)."""


class NonFiniteOutputError(PerceptionError):
    """The network produced NaN or inf."""


@dataclass(frozen=True)
class VisionOutput:
    c: float  # road curvature, 1/m
    w: float  # normalised traversable width / speed fraction, [0, 1]
    stamp: float  # the frame's stamp, s
    latency_s: float  # on_frame's own time, s
    features_cached: bool  # the earlier frames' features came from the memory (not re-encoded)
    ready: bool = True  # the memory held tau_i frames (False: padded by repeating the oldest)
    # [K] the Q layers' scores of the route-relative candidates (`perception.candidates`, in
    # build_candidates' order): the paper's Q(s, z_d), in the teacher's score units relative to
    # the best (0; `SCORE_TEMPERATURE`); None without candidate settings (the curvature path)
    scores: FloatArray | None = None
    # [O] m per candidate offset (ascending): how far the car can go on it before an obstacle (the
    # free-distance head; inf where it sees nothing within CLEAR_FRACTION of its range); None: no head
    free: FloatArray | None = None


@dataclass(frozen=True)
class CandidateScores:
    candidates: FloatArray  # [M, 2] (c, w)
    q: FloatArray  # [M] Q values
    best: int  # index of the highest Q


def set_threads(num_threads: int | None) -> None:
    if num_threads is not None:
        if num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {num_threads}")
        torch.set_num_threads(num_threads)


def _state(state: Sequence[float] | ArrayLike) -> FloatArray:
    st = np.asarray(state, dtype=float).reshape(-1)
    if st.shape[0] != 5 or not np.all(np.isfinite(st)):
        raise PerceptionError(f"state must be 5 finite values (x, y, heading, speed, steer), got {st.tolist()}")
    return st


class LvdPerception:
    """LVD network + augmented memory, one call per camera frame."""

    def __init__(
        self,
        net: LvdNet,
        config: LvdNetConfig | None,
        params: VehicleParams,
        device: str | torch.device = "cpu",
        *,
        num_threads: int | None = DEFAULT_THREADS,
        reencode: bool = False,
        max_gap_s: float | None = 1.0,
        candidates: CandidateSettings | None = None,
    ) -> None:
        """`reencode=True` is the benchmark peer: keep the preprocessed frames and run the CNN on all
        tau_i of them every frame instead of caching features. `config` None: the network's own;
        `params` (max_speed) set the reference window. `max_gap_s` (s, None = never): a
        longer gap between frames empties the memory first (a camera dropout leaves a stale history)."""
        self.config = config or net.config
        if self.config != net.config:
            raise ValueError("the config does not match the network's own config")
        set_threads(num_threads)
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.params = params
        self.reencode = reencode
        self.memory = AugmentedMemory(self.config, params.max_speed, max_gap_s)
        # the camera the offset map is drawn by (the simulated one the network was trained with, at its
        # drawing scale: made once, not per frame)
        self._map_camera = drawing_geometry(CameraGeometry.for_vehicle(params)) if self.config.route_map else None
        self._frames: deque[torch.Tensor] = deque(maxlen=self.config.tau_i)
        self._last_inputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self._last: VisionOutput | None = None
        self._latent: torch.Tensor | None = None  # [reduced] the last frame's latent (what the Q layers read)
        self._input: torch.Tensor | None = None  # [C, h, w] the last frame as the network got it
        self.errors: Counter[str] = Counter()
        self.frames = 0
        # what the Q layers are told of each candidate (the settings the daemon builds them with);
        # None: weights that drive the curvature path, no candidate scores computed per frame
        self._descriptors = (
            None if candidates is None else torch.from_numpy(candidate_descriptors(candidates)).float().to(self.device)
        )

    def reset(self) -> None:
        """Forget the history (new episode, route change)."""
        self.memory.clear()
        self._frames.clear()
        self._last_inputs = None
        self._last = None
        self._latent = None
        self._input = None

    @property
    def last_input(self) -> NDArray[np.float32] | None:
        """[C, h, w] the last frame as the network got it, in [-1, 1]: the colour frame and, where
        the config has `route_map`, the route's offset map; None before a frame."""
        return None if self._input is None else self._input.cpu().numpy()

    @property
    def last_latent(self) -> NDArray[np.float32] | None:
        """[reduced] the last frame's latent, the Q layers' input (the closed-loop Q-learning records
        it: `replay.eval.route_q`); None before a frame."""
        return None if self._latent is None else self._latent.cpu().numpy().astype(np.float32)

    def _fail(self, kind: str, message: str, cls: type[PerceptionError] = PerceptionError) -> PerceptionError:
        self.errors[kind] += 1
        return cls(message)

    def on_frame(
        self,
        image_rgb: NDArray[np.uint8],
        stamp: float,
        state: Sequence[float] | ArrayLike,
        route_xy_world: ArrayLike,
    ) -> VisionOutput:
        """(c, w) for this frame; `state` = (x, y, heading, speed, steer) world frame at `stamp`,
        `route_xy_world` = the reference route [K, 2]."""
        t0 = time.perf_counter()
        try:
            st = _state(state)
            cfg = self.config
            x = torch.from_numpy(preprocess(image_rgb, cfg.image_width, cfg.image_height, fovea=cfg.fovea))
        except ValueError as exc:
            raise self._fail("bad_input", str(exc)) from exc
        last = self.memory.last_stamp
        if not math.isfinite(stamp) or (last is not None and stamp <= last):
            raise self._fail("bad_stamp", f"frame stamp {stamp} is not after the previous frame's {last}")
        try:
            check_route(route_xy_world)  # before the frame enters the memory (cached: no cost per frame)
        except ValueError as exc:
            raise self._fail("bad_route", str(exc)) from exc
        if self._map_camera is not None:  # the route's offset map as the fourth channel
            m = offset_map(
                self._map_camera, route_xy_world, (st[0], st[1], st[2]), cfg.fovea, cfg.image_width, cfg.image_height
            )
            x = torch.cat((x, torch.from_numpy(m).float().mul_(1.0 / 127.5).sub_(1.0).unsqueeze(0)))
        x = x.to(self.device).unsqueeze(0)
        with torch.inference_mode():
            # Cached per frame: the CNN features' share of the first latent layer (LvdNet.frame_projection).
            feat = self.net.frame_projection(self.net.encode_frames(x))[0]
            self.memory.push(stamp, feat, st)
            self._frames.append(x[0])
            self._input = x[0]
            feats, states, ref = self.memory.inputs(route_xy_world, st[:3])
            if self.reencode:
                frames = list(self._frames)
                frames = [frames[0]] * (self.config.tau_i - len(frames)) + frames
                feats = self.net.frame_projection(self.net.encode_frames(torch.stack(frames))).unsqueeze(0)
            states, ref = states.to(self.device), ref.to(self.device)
            latent = self.net.latent_projected(feats, states, ref)
            out = self.net.heads(latent)[0].cpu()
            scores: FloatArray | None = None
            if self._descriptors is not None:
                logits = self.net.route_values(latent, self._descriptors)[0].cpu().numpy().astype(float)
                scores = SCORE_TEMPERATURE * (logits - float(np.max(logits)))  # score units, the best at 0
            free: FloatArray | None = None
            if self.net.free_head is not None:
                free = self.net.free_distance(latent)[0].cpu().numpy().astype(float)
                free = np.where(free >= CLEAR_FRACTION * self.config.free_range, np.inf, free)
        c, w = float(out[0]), float(out[1])
        self.frames += 1
        finite = (scores is None or bool(np.all(np.isfinite(scores)))) and (free is None or not np.isnan(free).any())
        if not (math.isfinite(c) and math.isfinite(w) and finite):
            raise self._fail(
                "non_finite", f"non-finite network output c={c}, w={w} at stamp {stamp}", NonFiniteOutputError
            )
        self._last_inputs = (feats, states, ref)
        self._latent = latent[0, -1]  # a view: nothing is copied on the per-frame path
        result = VisionOutput(
            c, w, float(stamp), time.perf_counter() - t0, not self.reencode, self.memory.ready, scores, free
        )
        self._last = result
        return result

    def candidates(self, c: float | None = None, w: float | None = None) -> CandidateScores:
        """Q values of the candidate (c, w) set around (c, w) (default: the last output), on the last
        frame's inputs: the candidate-path plot and the Q-learning policy's choice."""
        if self._last_inputs is None or self._last is None:
            raise PerceptionError("no frame processed yet")
        cfg = self.config
        c0 = self._last.c if c is None else c
        w0 = self._last.w if w is None else w
        cands = candidate_set(c0, w0, cfg.cand_n_c, cfg.cand_n_w, cfg.cand_dc, cfg.cand_dw, cfg.c_scale)
        with torch.inference_mode():
            latent = self.net.latent_projected(*self._last_inputs)
            cand_t = torch.from_numpy(cands.astype(np.float32)).unsqueeze(0).to(self.device)
            q = self.net.q_values(latent, cand_t)[0].cpu().numpy().astype(float)
        return CandidateScores(cands, q, int(np.argmax(q)))


class PilotNetOutput(NamedTuple):
    steer: float  # rad, the front-wheel angle
    speed: float | None  # fraction of the top speed; None from a steering-only file


class PilotNetPerception:
    """PilotNet on one frame -> front-wheel steering angle (rad) and the speed to drive."""

    def __init__(
        self, net: PilotNet, device: str | torch.device = "cpu", *, num_threads: int | None = DEFAULT_THREADS
    ) -> None:
        set_threads(num_threads)
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.errors: Counter[str] = Counter()
        self.last_latency_s = 0.0

    def on_frame(self, image_rgb: NDArray[np.uint8], stamp: float) -> PilotNetOutput:
        t0 = time.perf_counter()
        if not math.isfinite(stamp):
            self.errors["bad_stamp"] += 1
            raise PerceptionError(f"non-finite stamp {stamp}")
        try:
            x = torch.from_numpy(pilotnet_preprocess(image_rgb, self.net.config.yuv))
        except ValueError as exc:
            self.errors["bad_input"] += 1
            raise PerceptionError(str(exc)) from exc
        with torch.inference_mode():
            out = [float(v) for v in self.net(x.unsqueeze(0).to(self.device))[0]]
        if not all(math.isfinite(v) for v in out):
            self.errors["non_finite"] += 1
            raise NonFiniteOutputError(f"non-finite PilotNet output at stamp {stamp}")
        self.last_latency_s = time.perf_counter() - t0
        return PilotNetOutput(out[0], out[1] if len(out) > 1 else None)
