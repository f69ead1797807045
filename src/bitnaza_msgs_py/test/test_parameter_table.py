"""The parameter table: defaults from the core's dataclass, values mapped back, rows checked."""
from dataclasses import dataclass

import pytest

from bitnaza_msgs_py.parameter_table import Param, ParameterTable


@dataclass(frozen=True)
class Inner:
    """A nested settings block."""

    gain_per_s: float = 2.0


@dataclass(frozen=True)
class Settings:
    """A core's settings."""

    mass_kg: float = 436.0
    law: str = 'virtual_model'
    count: int = 3
    weights: tuple = (1.0, 2.0)
    inner: Inner = Inner()


def table() -> ParameterTable:
    return ParameterTable({'core': Settings()}, [
        Param('mass_kg', 'body mass', 'kg', 1.0, 2000.0, field='core.mass_kg'),
        Param('law', 'posture law', field='core.law', choices=('virtual_model', 'paper')),
        Param('count', 'how many', '', 1, 10, field='core.count'),
        Param('weights', 'weights', '1', field='core.weights', length=2),
        Param('inner.gain_per_s', 'a gain', '1/s', 0.0, 10.0, field='core.inner.gain_per_s'),
        Param('rate_hz', 'node rate', 'Hz', 1.0, 1000.0, default=100),
    ])


def test_defaults_come_from_the_dataclass_and_kinds_are_inferred():
    t = table()
    assert t.defaults() == {'mass_kg': 436.0, 'law': 'virtual_model', 'count': 3,
                            'weights': [1.0, 2.0], 'inner.gain_per_s': 2.0, 'rate_hz': 100}
    assert [r.kind for r in t] == ['float', 'str', 'int', 'float_list', 'float', 'int']
    assert t.row('law').range_text() == 'one of virtual_model, paper'
    assert t.row('mass_kg').range_text() == '[1.0, 2000.0]'


def test_build_maps_values_back_including_nested_and_tuples():
    t = table()
    built = t.build({'mass_kg': 300.0, 'weights': [3.0, 4.0], 'inner.gain_per_s': 5.0,
                     'rate_hz': 50.0})
    core = built['core']
    assert core == Settings(mass_kg=300.0, weights=(3.0, 4.0), inner=Inner(5.0))
    assert t.build({})['core'] == Settings()


def test_a_row_needs_exactly_one_of_field_and_default():
    with pytest.raises(ValueError, match='exactly one'):
        Param('x', 'no default')
    with pytest.raises(ValueError, match='exactly one'):
        Param('x', 'both', field='core.mass_kg', default=1.0)


def test_bad_rows_are_rejected_when_the_table_is_built():
    with pytest.raises(ValueError, match='source'):
        ParameterTable({'core': Settings()}, [Param('m', 'm', 'kg', 0.0, 1.0,
                                                    field='other.mass_kg')])
    with pytest.raises(AttributeError):
        ParameterTable({'core': Settings()}, [Param('m', 'm', 'kg', 0.0, 1.0,
                                                    field='core.mass')])
    with pytest.raises(ValueError, match='twice'):
        ParameterTable({}, [Param('a', 'a', '', 0.0, 1.0, default=0.5),
                            Param('a', 'a', '', 0.0, 1.0, default=0.5)])
    with pytest.raises(ValueError, match='low and high'):
        ParameterTable({}, [Param('a', 'a', 'm', default=0.5)])
    with pytest.raises(TypeError, match='dataclass instance'):
        ParameterTable({'core': Settings}, [])


def test_markdown_has_one_line_per_parameter():
    text = table().markdown()
    assert text.count('\n') == 1 + 6
    assert '| `mass_kg` | float | `436.0` | [1.0, 2000.0] | kg | body mass |' in text


def test_string_arrays_are_a_kind_of_their_own():
    t = ParameterTable({}, [Param('channels', 'one per bus', default=('',)),
                            Param('legs', 'legs per bus', default=['1,2'], length=1)])
    assert [r.kind for r in t] == ['str_list', 'str_list']
    assert t.defaults() == {'channels': [''], 'legs': ['1,2']}
    assert t.row('legs').range_text() == '1 values'
