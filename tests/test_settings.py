"""Every settings class converts the same way: JSON round trips, and one refusal for an unknown,
renamed or missing name (the shared :class:`~emgps_casadi.settings.Settings`)."""

import json

import pytest

from emgps_casadi.config import Task
from emgps_casadi.dynamics import DynamicsSettings
from emgps_casadi.em import EMSettings
from emgps_casadi.errors import UsageError
from emgps_casadi.gps import GPSSettings
from emgps_casadi.gps.emgps import EMGPSSettings
from emgps_casadi.policy import PolicySettings
from emgps_casadi.study.config import StudyConfig

CHANGED = [
    EMSettings(cost_weight=0.1, newton_coordinates="raw", ipopt_max_iterations=17),
    DynamicsSettings(measurement_variance=(0.1, 0.2, 0.3, 0.4), seed=5, buffer_length=2),
    GPSSettings(algorithm="gps-ilqg", pilqr_kl_step=(0.1, 0.2), policy=PolicySettings(hidden_sizes=(8, 8))),
    PolicySettings(hidden_sizes=(16,), weight_decay=1e-3),
    EMGPSSettings(em=EMSettings(cost_weight=0.2), policy=PolicySettings(hidden_sizes=(4, 4)), seed=3),
    EMGPSSettings(policy=PolicySettings(hidden_sizes=(4, 4))),  # em=None: the task's own
    StudyConfig(seeds=(4, 5), variants=("GPS:MD", "EM-GPS:MD"), em_iterations=3),
]


@pytest.mark.parametrize("settings", CHANGED, ids=lambda s: type(s).__name__)
def test_json_round_trip_gives_equal_settings(settings):
    data = json.loads(json.dumps(settings.to_dict()))
    again = type(settings).from_dict(data)
    assert again == settings
    assert again.to_dict() == data


@pytest.mark.parametrize("settings", CHANGED, ids=lambda s: type(s).__name__)
def test_an_unknown_name_is_refused_by_name_in_replace_and_from_dict(settings):
    with pytest.raises(UsageError, match=rf"^bogus_field: unknown {settings.KIND} \(known: "):
        settings.replace(bogus_field=1)
    with pytest.raises(UsageError, match=rf"^bogus_field: unknown {settings.KIND}"):
        type(settings).from_dict({**settings.to_dict(), "bogus_field": 1})


@pytest.mark.parametrize("cls, old, new", [
    (EMSettings, "temperature", "cost_weight"),
    (EMSettings, "ipopt_tol", "ipopt_tolerance"),
    (EMSettings, "ipopt_max_iter", "ipopt_max_iterations"),
    (DynamicsSettings, "measurement_noise", "measurement_variance"),
    (DynamicsSettings, "random_state", "seed"),
])
def test_an_old_name_says_what_it_is_called_now(cls, old, new):
    base = cls(measurement_variance=0.1) if cls is DynamicsSettings else cls()
    with pytest.raises(UsageError, match=rf"^{old}: renamed to {new} "):
        base.replace(**{old: base.to_dict()[new]})
    assert new in {f for f in base.to_dict()}


def test_a_field_without_a_default_is_missing_by_name():
    with pytest.raises(UsageError, match=r"^measurement_variance: missing"):
        DynamicsSettings.from_dict({"method": "bcls"})


def test_nested_settings_come_back_as_their_class_and_replace_validates():
    s = GPSSettings.from_dict({"policy": {"hidden_sizes": [8]}})
    assert isinstance(s.policy, PolicySettings) and s.policy.hidden_sizes == (8,)
    with pytest.raises(UsageError, match="cost_weight"):
        EMSettings().replace(cost_weight=-1.0)


def test_a_task_default_gives_way_to_an_explicit_value_also_one_equal_to_the_package_default():
    """The point mass turns EM's step guard on; asking for it off (the package default) turns it off."""
    task = Task()
    assert EMSettings().revert_on_rise is False and EMSettings.for_task(task).revert_on_rise is True
    assert EMSettings.for_task(task, revert_on_rise=False).revert_on_rise is False
    # the paper's iteration keeps its own fields over the system's, and an explicit value over both
    paper = EMSettings.for_task(task, paper=True, cost_weight=0.01)
    assert (paper.step_rule, paper.noise_aware, paper.cost_weight, paper.revert_on_rise) == ("paper", False, 0.01, True)
    from emgps_casadi.tasks.pointmass import PointMassSystem

    assert EMSettings.for_task(task, paper=True) == EMSettings.paper(**PointMassSystem.em_defaults)
