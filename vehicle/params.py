"""Vehicle parameters: geometry, actuator limits and actuator dynamics, with two presets."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class VehicleParams(BaseModel):
    """Physical parameters of one vehicle. SI units throughout (m, s, rad)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    wheelbase: float = Field(gt=0, description="L: front axle to rear axle, m")
    cg_to_rear: float = Field(gt=0, description="l_r: centre of mass to rear axle, m")
    width: float = Field(gt=0, description="overall width, m (collision footprint)")
    length: float = Field(gt=0, description="overall length, m (collision footprint)")
    max_speed: float = Field(gt=0, description="highest speed the controller may command, m/s")
    max_accel: float = Field(gt=0, description="highest commanded acceleration, m/s^2")
    max_decel: float = Field(gt=0, description="highest commanded deceleration (positive), m/s^2")
    stop_decel: float = Field(gt=0, description="deceleration of the minimum-risk stop, m/s^2")
    max_steer: float = Field(gt=0, lt=math.pi / 2, description="front-wheel angle limit, rad")
    max_steer_rate: float = Field(gt=0, description="front-wheel angle rate limit, rad/s")
    steer_time_constant: float = Field(gt=0, description="first-order lag of the steering actuator, s")
    speed_time_constant: float = Field(gt=0, description="first-order lag of the speed loop, s")
    # the safety envelope's speed-dependent steering caps (ISO 11270's style: a lateral acceleration
    # and a lateral jerk the steering may not ask for at the speed); None: the fixed limits only
    max_lateral_accel: float | None = Field(
        default=None, gt=0, description="v^2 tan(delta) / L cap of the commanded steering, m/s^2"
    )
    max_lateral_jerk: float | None = Field(
        default=None, gt=0, description="v^2 d(delta)/dt / L cap of the commanded steering rate, m/s^3"
    )

    @model_validator(mode="after")
    def _check_geometry(self) -> VehicleParams:
        if self.cg_to_rear >= self.wheelbase:
            raise ValueError("cg_to_rear must be shorter than the wheelbase")
        if self.stop_decel > self.max_decel:
            raise ValueError("stop_decel must not exceed max_decel")
        return self

    @property
    def cg_to_front(self) -> float:
        """l_f: centre of mass to front axle, m."""
        return self.wheelbase - self.cg_to_rear


# A 1:8 scale model car of the paper's indoor tests (a 75 m loop). Values of a typical
# 1:8 electric chassis, slowed to indoor speeds.
MODEL_CAR = VehicleParams(
    name="model-car",
    wheelbase=0.33,  # m, 1:8 touring chassis
    cg_to_rear=0.15,  # m, battery ahead of the rear axle
    width=0.28,  # m
    length=0.52,  # m
    max_speed=3.0,  # m/s, indoor test hall limit
    max_accel=2.0,  # m/s^2
    max_decel=4.0,  # m/s^2, grip-limited on a hall floor
    stop_decel=2.0,  # m/s^2, gentle stop keeps the car straight
    max_steer=0.42,  # rad (24 deg) servo end stops
    max_steer_rate=4.0,  # rad/s, hobby servo ~0.1 s / 24 deg
    steer_time_constant=0.05,  # s, servo response
    speed_time_constant=0.25,  # s, ESC + motor
    max_lateral_accel=4.0,  # m/s^2, the hall floor's grip (its max_decel)
    max_lateral_jerk=100.0,  # m/s^3: binds above ~2.9 m/s only, below the servo's own rate
)

# A full-size passenger car of the VW Passat B8 class.
PASSENGER_CAR = VehicleParams(
    name="passenger-car",
    wheelbase=2.79,  # m, Passat B8
    cg_to_rear=1.67,  # m, ~60/40 front/rear axle load
    width=1.83,  # m
    length=4.77,  # m
    max_speed=30.0,  # m/s (108 km/h), limit of the automated mode
    max_accel=2.0,  # m/s^2, ISO 15622 ACC acceleration limit
    max_decel=5.0,  # m/s^2, ISO 15622 ACC average deceleration limit
    stop_decel=4.0,  # m/s^2, minimum-risk stop, firm but not an emergency stop
    max_steer=0.55,  # rad (31 deg) road-wheel lock
    max_steer_rate=0.5,  # rad/s road wheel (~430 deg/s at the wheel, ratio 15); EPS faults above this
    steer_time_constant=0.1,  # s, EPS position loop
    speed_time_constant=0.6,  # s, powertrain + brake response
    # ~0.6 g: above what any planner here asks (2.5 m/s^2 on curves, sidesteps to ~4), below the
    # tyres' ~0.9 g; ISO 11270's 3 m/s^2 is a lane keeper's comfort limit, not an evasive one's
    max_lateral_accel=6.0,  # m/s^2
    max_lateral_jerk=40.0,  # m/s^3: the steering rate cap binds above 15 m/s (0.5 rad/s there)
)

PRESETS: dict[str, VehicleParams] = {p.name: p for p in (MODEL_CAR, PASSENGER_CAR)}


def preset(name: str) -> VehicleParams:
    """The preset called `name`; a KeyError names the valid ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown vehicle preset {name!r}; choose one of {sorted(PRESETS)}") from None
