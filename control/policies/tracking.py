"""The MPC that every policy tracks its desired path with, and its per-tick bookkeeping."""

from __future__ import annotations

import threading
import time

from control.mpc.settings import MpcSettings
from control.mpc.solver import Mpc
from control.policies.interface import ControlOutput, FloatArray, PerceptionOutput, VehicleState
from control.policies.pose_filter import PoseFilter, PoseFilterSettings
from vehicle.params import VehicleParams


class MpcTracker:
    """The MPC shared by LVD-NMPC and DWA-NMPC: tracks a desired trajectory in the map frame."""

    def __init__(
        self, params: VehicleParams, settings: MpcSettings, pose_filter: PoseFilterSettings | None = None
    ) -> None:
        self.params = params
        self.settings = settings
        self.mpc = Mpc(params, settings)
        self.pose_filter = PoseFilter(params, pose_filter)  # the pose the MPC starts from
        self._lock = threading.Lock()  # one tick at a time (the daemon may call from a worker thread)

    @property
    def horizon_s(self) -> float:
        return self.settings.horizon_steps * self.settings.dt

    def reset(self) -> None:
        with self._lock:
            self.mpc.reset()
            self.pose_filter.reset()

    def smoothed(self, state: VehicleState) -> VehicleState:
        """The state with the odometry's pose noise filtered: what the policy plans from."""
        with self._lock:
            return self.pose_filter.update(state)

    def track(
        self,
        state: VehicleState,
        perception: PerceptionOutput | None,
        desired: FloatArray,
        c: float,
        w: float,
        h: FloatArray | None,
        t0: float,
    ) -> ControlOutput:
        with self._lock:
            result = self.mpc.step(state.pose, desired, w=w, h=h)
            problem = self.mpc.last_problem
            q_diag = () if problem is None else tuple(float(v) for v in problem.q_diag)
            r_diag = () if problem is None else tuple(float(v) for v in problem.r_diag)
        stats = result.stats
        return ControlOutput(
            stamp=state.stamp,
            frame_stamp=None if perception is None else perception.frame_stamp,
            steer=float(result.steer),
            speed=float(result.speed),
            c=c,
            w=w,
            desired=desired,
            predicted=result.states,
            q_diag=q_diag,
            r_diag=r_diag,
            mpc=stats,
            stop_requested=stats.stop_requested,
            compute_s=time.perf_counter() - t0,
            note=stats.fallback_reason,
        )
