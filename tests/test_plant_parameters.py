"""The built-in plants' physical parameters: one table (harmonicff/plant_parameters.toml) is the schema."""

import tomllib
from importlib import resources

import pytest
from pydantic import ValidationError

from harmonicff.schemas import EHAPlant, FrictionPlant

from .conftest import PLANTS

SCHEMA = {"friction": FrictionPlant, "eha": EHAPlant}

# The paper's Tables 1 and 2, written out here rather than read from the table, so that an edit of the
# table that moves a default (and with it every key of every recipe that leaves it out) fails here.
PAPER_DEFAULTS = {
    "friction": {
        "a1": 400.0, "a2": 355.0, "alpha1": 0.04, "alpha2": 0.01, "alpha3": 0.05,
        "beta1": 15.0, "beta2": 15.0, "beta3": 1.5,
    },
    "eha": {
        "m_p": 10.0, "b_p": 500.0, "k_p": 2e5, "A_p": 1.5e-3, "beta": 7e8, "V0": 2.945e-4, "C_i": 2e-12,
        "C_e": 1e-12, "C_d": 0.61, "zeta": 0.707, "omega_n": 125.66, "k_b": 0.004, "W": 0.0785, "rho": 870.0,
        "P_s": 10e6, "P_r": 1e6,
    },
}  # fmt: skip
MAY_BE_ZERO = {"friction": {"alpha1", "alpha2", "alpha3"}, "eha": {"b_p", "C_i", "C_e", "P_r"}}


def table(plant):
    text = (resources.files("harmonicff") / "plant_parameters.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)[plant]


@pytest.mark.parametrize("plant", PLANTS)
def test_the_schema_is_the_table_with_the_papers_defaults(plant):
    schema = SCHEMA[plant]
    physical = {k: v for k, v in schema().model_dump().items() if k not in ("kind", "orifice_law")}
    assert physical == PAPER_DEFAULTS[plant]
    assert list(physical) == list(table(plant)), "the schema's fields are the table's rows, in its order"
    for name, row in table(plant).items():
        assert schema.model_fields[name].description == f"{row['meaning']} {name} [{row['unit']}]"


@pytest.mark.parametrize("plant", PLANTS)
def test_each_parameter_is_held_to_its_bound(plant):
    schema = SCHEMA[plant]
    for name in PAPER_DEFAULTS[plant]:
        with pytest.raises(ValidationError, match=name):
            schema(**{name: -1.0})
        if name in MAY_BE_ZERO[plant]:
            assert getattr(schema(**{name: 0.0}), name) == 0.0
        else:
            with pytest.raises(ValidationError, match="greater than 0"):
                schema(**{name: 0.0})
        with pytest.raises(ValidationError, match="valid number"):
            schema(**{name: "1"})
        with pytest.raises(ValidationError, match="finite"):
            schema(**{name: float("nan")})
