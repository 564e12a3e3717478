"""The issue's registration scenarios on the simulated rig, through rating and the core, offline
(the same code the registrar service runs; the truth is used only to check the result)."""

from __future__ import annotations

import pytest

from fusionkit.errormodel.rating import load_default_model
from fusionkit.evaluation.registration import evaluate
from fusionkit.registration.registrar import POOR_DIVERSITY_NOTE, RegistrarSettings
from fusionkit.sim.rig import default_rig


@pytest.fixture(scope="module")
def model():
    return load_default_model()


@pytest.mark.parametrize("seed", [0, 1])
def test_four_sensors_30_s_of_natural_movement_register_within_1_deg_and_3_cm(model, seed):
    report = evaluate(default_rig(seed=seed), 30.0, model).to_json()
    for sid, v in report["sensors"].items():
        assert v["status"] == "registered", (sid, v["status"])
        assert v["rotation_error_deg"] < 1.0, (sid, v)
        assert v["translation_error_cm"] < 3.0, (sid, v)
    assert report["seconds_to_registered"] < 30


def test_a_user_who_stays_in_place_is_flagged_and_never_called_registered(model):
    # arm_rotation: turns and rotates the arms on one spot.
    result = evaluate(default_rig(seed=0, motion="arm_rotation"), 30.0, model)
    for sid, reg in result.registrar.registrations().items():
        if sid == result.main_sensor:
            continue
        assert reg.status != "registered", (sid, reg.status)
        if reg.transform is not None:
            assert reg.diversity.poor and POOR_DIVERSITY_NOTE in reg.notes


def test_two_people_in_single_user_mode_are_ignored_not_registered_wrongly(model):
    single = RegistrarSettings(main_sensor="kinect-0", user_mode="single")
    result = evaluate(default_rig(seed=0, n_people=2), 30.0, model, single)
    reg = result.registrar
    assert reg.pair_stats("kinect-0", "kinect-1").ignored_multi_user > 100
    for sid, v in result.to_json()["sensors"].items():
        if v["rotation_error_deg"] is not None and v["status"] == "registered":
            assert v["rotation_error_deg"] < 1.0 and v["translation_error_cm"] < 3.0, sid


def test_a_registered_rig_backs_its_solves_off_and_stays_as_accurate(model):
    """The registrar service's back-off (solve_interval_max_s 8 s): once every sensor is
    registered and solves change nothing, they come 2, 4, then 8 s apart; the result is as
    close to the truth as with a solve every second."""
    rig = default_rig(seed=2)
    main = rig.sensors[0].sensor_id
    settings = RegistrarSettings(main_sensor=main, solve_interval_max_s=8.0)
    result = evaluate(rig, 60.0, model, settings)
    report = result.to_json()
    for sid, v in report["sensors"].items():
        assert v["status"] == "registered", (sid, v["status"])
        assert v["rotation_error_deg"] < 1.0 and v["translation_error_cm"] < 3.0, (sid, v)
    t = result.traces[main].t_s  # one entry per solve
    gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
    assert max(gaps) >= 4.0, gaps  # it backed off...
    assert report["seconds_to_registered"] < 30  # ...and did not delay the registration
    assert len(t) < 40, len(t)  # about one a second without the back-off: 60
