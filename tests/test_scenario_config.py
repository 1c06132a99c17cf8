"""Acceptance of scenario files: every operator mistake is one ConfigError naming file and key."""

from __future__ import annotations

import dataclasses
import typing
from enum import Enum
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sdc_hil.core.model import Discretization
from sdc_hil.core.registry import FACTORIES, scenario_controller
from sdc_hil.errors import ConfigError, SdcError
from sdc_hil.experiments.runner import encoders_of, plant_of
from sdc_hil.schema.loader import build
from sdc_hil.schema.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str, name: str = "scenario.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def config_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    return info.value


# (YAML body after "name: t", dotted key expected in the message, words of the reason)
BAD = [
    pytest.param("foo: 1", "foo", "unknown key", id="unknown-top-level-key"),
    pytest.param("controller: {horizn: 10}", "controller.horizn", "unknown key",
                 id="unknown-nested-key"),
    pytest.param("plant: {J_m: 1e-3, Jm: 2}", "plant.Jm", "unknown key", id="unknown-in-plant"),
    pytest.param("duration: fast", "duration", "expected a number", id="string-for-number"),
    pytest.param("controller: {r: abc}", "controller.r", "expected a number",
                 id="nested-string-for-number"),
    pytest.param("plant: [1, 2]", "plant", "expected a mapping", id="list-for-mapping"),
    pytest.param("reference: {amplitude: [1]}", "reference.amplitude", "expected a number",
                 id="list-for-number"),
    pytest.param("duration: true", "duration", "expected a number", id="bool-for-number"),
    pytest.param("controller: {horizon: 10.5}", "controller.horizon", "expected an integer",
                 id="float-for-int"),
    pytest.param("controllers: sdc_mpc", "controllers", "expected a list", id="string-for-list"),
    pytest.param("plant: {initial_state: [0, 0, 0]}", "plant.initial_state", "4 values",
                 id="short-tuple"),
    pytest.param("plant: {J_m: 0}", "plant.J_m", "positive", id="zero-plant-inertia"),
    pytest.param("plant: {I_m: -1e-3}", "plant.I_m", "positive", id="negative-link-inertia"),
    pytest.param("nominal: {J_0: -1e-3}", "nominal.J_0", "positive",
                 id="negative-nominal-inertia"),
    pytest.param("nominal: {J_0: 0.0}", "nominal.J_0", "positive", id="zero-nominal-inertia"),
    pytest.param("plant: {K_m: 0.0}", "plant.K_m", "positive", id="zero-plant-stiffness"),
    pytest.param("nominal: {K_m: -3}", "nominal.K_m", "positive",
                 id="negative-nominal-stiffness"),
    pytest.param("controller: {horizon: 0}", "controller.horizon", "at least 1",
                 id="horizon-zero"),
    pytest.param("ts: 0", "ts", "positive", id="ts-zero"),
    pytest.param("ts: -1e-3", "ts", "positive", id="ts-negative"),
    pytest.param("ts: .nan", "ts", "finite", id="ts-nan"),
    pytest.param("limits: {lower: 0.5, upper: 0.5}", "limits", "below", id="limits-equal"),
    pytest.param("limits: {lower: 0.6, upper: -0.5}", "limits", "below", id="limits-crossed"),
    pytest.param("limits: {torque_min: 5, torque_max: -5}", "limits", "below",
                 id="torque-bounds-crossed"),
    pytest.param("controllers: [sdc_mpc, nope]", "controllers", "unknown controller",
                 id="unknown-controller"),
    pytest.param("discretization: rk4", "discretization", "not one of", id="unknown-enum"),
    pytest.param("reference: {kind: square}", "reference.kind", "not one of",
                 id="unknown-nested-enum"),
    pytest.param("controller: {gamma1: 1.5}", "controller.gamma1", "(0, 1]",
                 id="cbf-rate-out-of-range"),
    pytest.param("controller: {pole: 100}", "controller.pole", "negative",
                 id="unstable-observer-pole"),
    pytest.param("controller: {pole_link: 300}", "controller.pole_link", "negative",
                 id="unstable-link-observer-pole"),
    pytest.param("controller: {pole_link: .nan}", "controller.pole_link", "finite",
                 id="non-finite-link-observer-pole"),
]


@pytest.mark.parametrize(("body", "key", "reason"), BAD)
def test_bad_value_is_one_line_naming_file_and_key(
    tmp_path: Path, body: str, key: str, reason: str
) -> None:
    path = write(tmp_path, f"name: t\n{body}\n")
    err = config_error(path)
    message = str(err)
    assert "\n" not in message
    assert message.startswith(f"{path}: {key}")
    assert err.source == str(path)
    assert err.key.startswith(key)
    assert reason in message
    assert isinstance(err, ValueError) and isinstance(err, SdcError)


def test_dotted_key_of_the_limits_field(tmp_path: Path) -> None:
    err = config_error(write(tmp_path, "name: t\nlimits: {lower: 0.5, upper: 0.4}\n"))
    assert err.key in ("limits.lower", "limits.upper", "limits")


@pytest.mark.parametrize(
    "text",
    [
        pytest.param("name: t\nplant: {J_m: [1, 2\n", id="unclosed-bracket"),
        pytest.param("name: t\n  foo: 1\n bar: 2\n", id="bad-indentation"),
        pytest.param("name: t\nplant: {J_m: 1\n", id="unclosed-brace"),
        pytest.param("name: 'unterminated\n", id="unterminated-string"),
    ],
)
def test_malformed_yaml(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    err = config_error(path)
    message = str(err)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert "malformed YAML" in message
    assert "line" in message  # where in the file


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "does_not_exist.yaml"
    err = config_error(path)
    assert str(err) == f"{path}: file not found"


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        pytest.param("- 1\n- 2\n", "expected a mapping", id="top-level-list"),
        pytest.param("just a string\n", "expected a mapping", id="top-level-scalar"),
        pytest.param("", "required key is missing", id="empty-file"),
        pytest.param("duration: 1.0\n", "required key is missing", id="no-name"),
    ],
)
def test_wrong_document_shape(tmp_path: Path, text: str, reason: str) -> None:
    path = write(tmp_path, text)
    message = str(config_error(path))
    assert "\n" not in message and message.startswith(str(path)) and reason in message


def test_valid_file_with_overrides_loads(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "name: ok\nts: 5e-4\ndiscretization: euler\ncontrollers: [sdc_mpc, lqr_cbf]\n"
        "plant: {J_m: 6.0e-4, N_m: 6}\ncontroller: {horizon: 12, gamma1: 0.3}\n",
    )
    s = load_scenario(path)
    assert s.name == "ok"
    assert s.ts == 5e-4  # "5e-4" is a string to YAML 1.1; accepted as a number
    assert s.discretization is Discretization.EULER
    assert s.controllers == ("sdc_mpc", "lqr_cbf")
    assert s.plant.J_m == 6.0e-4 and s.plant.N_m == 6.0 and isinstance(s.plant.N_m, float)
    assert s.controller.horizon == 12 and s.controller.gamma1 == 0.3
    assert s.controller.gamma2 == 0.5  # untouched defaults stay


def shipped_scenarios() -> list[Path]:
    return sorted((REPO / "config" / "scenarios").glob("*.yaml"))


def test_there_are_shipped_scenarios() -> None:
    assert len(shipped_scenarios()) >= 4


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.name)
def test_shipped_scenario_loads_and_builds(path: Path) -> None:
    s = load_scenario(path)
    assert s.name
    # Everything the runner builds from it can be built: plant, encoders, each controller.
    plant_of(s)
    encoders_of(s, s.seed)
    for name in s.controllers:
        scenario_controller(s, name)


# --- validation gaps: accepted at load, rejected later by a plain ValueError ------------------


@pytest.mark.parametrize(
    "body",
    [
        pytest.param("plant: {substeps: 0}", id="plant.substeps-zero"),
        pytest.param("plant: {coulomb_motor: -1}", id="plant.coulomb_motor-negative"),
        pytest.param("plant: {friction_smoothing: 0}", id="plant.friction_smoothing-zero"),
        pytest.param("seed: -5", id="seed-negative"),
    ],
)
def test_values_the_runner_rejects_are_rejected_at_load(tmp_path: Path, body: str) -> None:
    path = write(tmp_path, f"name: t\n{body}\n")
    try:
        s = load_scenario(path)
    except ConfigError:
        return
    plant_of(s)
    encoders_of(s, s.seed)
    raise AssertionError("accepted, and the runner accepted it too")


def test_huge_integer_for_a_number_is_a_config_error(tmp_path: Path) -> None:
    path = write(tmp_path, "name: t\nduration: " + "9" * 400 + "\n")
    err = config_error(path)
    assert "duration" in str(err)


def test_unknown_key_with_a_line_break_stays_one_line(tmp_path: Path) -> None:
    err = config_error(write(tmp_path, 'name: t\n"a\\nb": 1\n'))
    assert len(str(err).splitlines()) == 1


# --- hypothesis: build() never raises anything but ConfigError ---------------------------------

# Printable keys and text (a key with a line break has its own test above).
printable = st.text(st.characters(blacklist_categories=("Cc", "Cs", "Zl", "Zp")), max_size=8)
# Integers bounded to keep examples readable (huge ones have their own test above).
scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**62), max_value=2**62)
    | st.floats(allow_nan=True, allow_infinity=True)
    | printable
    | st.sampled_from(["1e-3", "nan", "-inf", "zoh", "euler", "sdc_mpc", "hold", "link", ""])
)
json_like = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(printable, inner, max_size=4),
    max_leaves=12,
)


def mostly(good: st.SearchStrategy[Any], junk: st.SearchStrategy[Any] = json_like,
           odds: int = 12) -> st.SearchStrategy[Any]:
    """`good`, but `junk` one time in `odds`: every present field is checked, and the first
    bad one stops the build, so junk must be rare for the deeper validators to be reached."""
    return st.integers(0, odds - 1).flatmap(lambda i: junk if i == 0 else good)


def typed_values(tp: Any, depth: int) -> st.SearchStrategy[Any]:
    """Mostly well-typed values of the field type (plausible and edge numbers), sometimes junk."""
    if dataclasses.is_dataclass(tp):
        return mostly(schema_dicts(tp, depth + 1)) if depth < 2 else json_like
    if isinstance(tp, type) and issubclass(tp, Enum):
        return mostly(st.sampled_from([m.value for m in tp]))
    if tp in (float, int):
        plausible = st.sampled_from([1, 2, 10, 1e-3, 0.05, 0.5, 3.0, 38.5, 0, -1, 1e-320])
        return mostly(plausible | st.floats(-1e3, 1e3) | st.integers(-10, 10))
    if typing.get_origin(tp) is tuple:
        return mostly(st.lists(typed_values(typing.get_args(tp)[0], depth), max_size=5))
    if tp is str:
        return mostly(st.sampled_from(list(FACTORIES)) | printable)
    return json_like


def schema_dicts(cls: Any, depth: int = 0) -> st.SearchStrategy[dict[str, Any]]:
    """Mappings keyed by the dataclass's own fields (so validation is reached), or junk keys."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    required = {f.name: typed_values(hints[f.name], depth) for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    optional = {f.name: typed_values(hints[f.name], depth) for f in fields
                if f.name not in required}
    well_keyed = st.fixed_dictionaries(required, optional=optional)
    with_junk = st.tuples(well_keyed, printable, json_like).map(lambda t: {**t[0], t[1]: t[2]})
    return mostly(well_keyed, with_junk)


@settings(max_examples=400)
@given(data=mostly(schema_dicts(Scenario)))
def test_build_raises_only_config_error(data: Any) -> None:
    try:
        s = build(Scenario, data, "h.yaml")
    except ConfigError as err:
        assert len(str(err).splitlines()) == 1 and str(err).startswith("h.yaml")
        return
    assert isinstance(s, Scenario)


def test_the_schema_names_every_registered_controller() -> None:
    """A scenario's controller names are checked against schema.controller.CONTROLLERS, the
    controllers are built by core.registry: the two must list the same names."""
    from sdc_hil.core.registry import FACTORIES
    from sdc_hil.schema.controller import CONTROLLERS

    assert tuple(FACTORIES) == CONTROLLERS
