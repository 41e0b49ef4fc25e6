import pytest
from pydantic import ValidationError

from vehicle.params import MODEL_CAR, PASSENGER_CAR, PRESETS, VehicleParams, preset


def test_presets_are_named_and_plausible() -> None:
    assert preset("passenger-car") is PASSENGER_CAR
    assert preset("model-car") is MODEL_CAR
    assert PASSENGER_CAR.wheelbase == pytest.approx(2.79)
    assert PASSENGER_CAR.cg_to_front + PASSENGER_CAR.cg_to_rear == pytest.approx(2.79)
    for p in PRESETS.values():
        assert p.stop_decel <= 4.0 + 1e-9  # minimum-risk stop bounded
        assert p.max_steer < 1.0


def test_unknown_preset_names_the_choices() -> None:
    with pytest.raises(KeyError, match="model-car"):
        preset("lorry")


def test_invalid_geometry_is_rejected() -> None:
    data = PASSENGER_CAR.model_dump()
    with pytest.raises(ValidationError, match="cg_to_rear"):
        VehicleParams(**{**data, "cg_to_rear": 3.0})
    with pytest.raises(ValidationError, match="stop_decel"):
        VehicleParams(**{**data, "stop_decel": 9.0})
    with pytest.raises(ValidationError, match="wheelbase"):
        VehicleParams(**{**data, "wheelbase": -1.0})
    with pytest.raises(ValidationError, match="extra"):
        VehicleParams(**{**data, "colour": "blue"})
