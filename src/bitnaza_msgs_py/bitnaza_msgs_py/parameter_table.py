"""
One parameter table per node: name, type, default, range, unit and description in one row.

A row's default comes from the core's configuration dataclass (``field='planner.mass_kg'``:
the attribute ``mass_kg`` of the table's ``planner`` source, a default instance of that
dataclass), never from a second literal; only parameters the core does not know (the node's
own rates and timeouts) carry a literal ``default``. :meth:`ParameterTable.build` maps the
parameter values back onto the dataclasses, so a node's ``_apply`` is one call. The table
renders itself as Markdown for the node's docs page.

Free of rclpy: :class:`bitnaza_msgs_py.node_tools.ParameterSet` declares the rows.

Example::

    TABLE = ParameterTable({'planner': PlannerConfig()}, [
        Param('mass_kg', 'body mass', 'kg', 1.0, 2000.0, field='planner.mass_kg'),
        Param('rate_hz', 'fallback publication rate', 'Hz', 1.0, 1000.0, default=100.0),
    ])
    configs = TABLE.build(values)          # {'planner': PlannerConfig(mass_kg=...)}
"""
import dataclasses
from dataclasses import dataclass
from typing import Dict, Iterable, Mapping, Optional, Sequence, Tuple

KINDS = ('float', 'int', 'bool', 'str', 'float_list', 'str_list')
_UNSET = object()


@dataclass(frozen=True)
class Param:
    """
    One row of a parameter table.

    ``kind`` is inferred from the default (bool, int, float, str, a sequence of numbers for
    ``float_list``, of strings for ``str_list``) unless given; give ``kind='float'`` when a
    float parameter's default happens to be an int. ``low``/``high`` bound numbers
    (``open_low``/``open_high``: the end itself is excluded); ``choices`` restricts a
    string; ``length`` fixes a list's size.
    """

    name: str
    description: str
    unit: str = ''
    low: Optional[float] = None
    high: Optional[float] = None
    default: object = _UNSET
    field: Optional[str] = None
    kind: Optional[str] = None
    open_low: bool = False
    open_high: bool = False
    read_only: bool = False
    choices: Optional[Tuple[str, ...]] = None
    length: Optional[int] = None

    def __post_init__(self) -> None:
        """Reject a row with neither or both of ``field`` and ``default``."""
        if (self.field is None) == (self.default is _UNSET):
            raise ValueError(f'parameter {self.name!r}: give exactly one of field= (the core '
                             f'dataclass attribute) or default= (a node-only parameter)')
        if self.kind is not None and self.kind not in KINDS:
            raise ValueError(f'parameter {self.name!r}: kind must be one of {KINDS}')


def _infer_kind(value: object) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'int'
    if isinstance(value, float):
        return 'float'
    if isinstance(value, str):
        return 'str'
    if isinstance(value, (list, tuple)):
        return 'str_list' if value and all(isinstance(v, str) for v in value) else 'float_list'
    raise TypeError(f'no parameter type for a default of type {type(value).__name__}')


def _get_path(source: object, path: Sequence[str]) -> object:
    value = source
    for attribute in path:
        value = getattr(value, attribute)
    return value


def _replace_path(source: object, path: Sequence[str], value: object) -> object:
    if len(path) == 1:
        return dataclasses.replace(source, **{path[0]: value})
    inner = getattr(source, path[0])
    return dataclasses.replace(source, **{path[0]: _replace_path(inner, path[1:], value)})


@dataclass(frozen=True)
class Row:
    """A resolved table row: the :class:`Param` with its kind and default filled in."""

    param: Param
    kind: str
    default: object

    @property
    def name(self) -> str:
        """Return the ROS parameter name."""
        return self.param.name

    def range_text(self) -> str:
        """Return the row's range as text (``[0.0, 1.0)``, ``one of a, b`` or empty)."""
        p = self.param
        if self.kind in ('float', 'int') and p.low is not None and p.high is not None:
            return ('(' if p.open_low else '[') + f'{p.low}, {p.high}' + \
                (')' if p.open_high else ']')
        if p.choices:
            return 'one of ' + ', '.join(p.choices)
        if self.kind in ('float_list', 'str_list') and p.length:
            return f'{p.length} values'
        return ''


class ParameterTable:
    """A node's parameters, their defaults taken from the core's dataclasses."""

    def __init__(self, sources: Mapping[str, object], params: Iterable[Param]):
        """Resolve every row against ``sources`` (name -> default dataclass instance)."""
        self.sources: Dict[str, object] = dict(sources)
        for key, source in self.sources.items():
            if not dataclasses.is_dataclass(source) or isinstance(source, type):
                raise TypeError(f'source {key!r} must be a dataclass instance')
        self.rows: Tuple[Row, ...] = tuple(self._resolve(p) for p in params)
        names = [row.name for row in self.rows]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f'parameters declared twice: {duplicates}')
        self._by_name = {row.name: row for row in self.rows}

    def _split(self, param: Param) -> Tuple[str, Tuple[str, ...]]:
        source, _, rest = param.field.partition('.')
        if source not in self.sources or not rest:
            raise ValueError(f'parameter {param.name!r}: field {param.field!r} must be '
                             f'<source>.<attribute> with a source in {sorted(self.sources)}')
        return source, tuple(rest.split('.'))

    def _resolve(self, param: Param) -> Row:
        if param.field is not None:
            source, path = self._split(param)
            default = _get_path(self.sources[source], path)
        else:
            default = param.default
        kind = param.kind or _infer_kind(default)
        if kind == 'float' and isinstance(default, int) and not isinstance(default, bool):
            default = float(default)
        if kind == 'float_list':
            default = [float(v) for v in default]
        if kind == 'str_list':
            default = [str(v) for v in default]
        if kind == 'float' and not isinstance(default, float):
            raise TypeError(f'parameter {param.name!r}: default {default!r} is not a float')
        if kind in ('float', 'int') and (param.low is None or param.high is None):
            raise ValueError(f'parameter {param.name!r}: a number needs low and high')
        return Row(param, kind, default)

    def __iter__(self):
        """Iterate over the resolved rows in declaration order."""
        return iter(self.rows)

    def __contains__(self, name: str) -> bool:
        """Return whether ``name`` is a parameter of this table."""
        return name in self._by_name

    def row(self, name: str) -> Row:
        """Return the row of parameter ``name``."""
        return self._by_name[name]

    @property
    def names(self) -> Tuple[str, ...]:
        """Return the parameter names in declaration order."""
        return tuple(row.name for row in self.rows)

    def defaults(self) -> Dict[str, object]:
        """Return every parameter's default value."""
        return {row.name: row.default for row in self.rows}

    def build(self, values: Mapping[str, object]) -> Dict[str, object]:
        """
        Map parameter values back onto the sources; return ``{source: dataclass}``.

        Every row with a ``field`` sets that attribute (``dataclasses.replace``, nested
        paths included); values missing from ``values`` keep the source's default. Lists
        become tuples when the dataclass default is a tuple.
        """
        built = dict(self.sources)
        for row in self.rows:
            if row.param.field is None or row.name not in values:
                continue
            source, path = self._split(row.param)
            value = values[row.name]
            if isinstance(_get_path(self.sources[source], path), tuple):
                value = tuple(value)
            built[source] = _replace_path(built[source], path, value)
        return built

    def markdown(self) -> str:
        """Return the table as Markdown (name, type, default, range, unit, description)."""
        lines = ['| parameter | type | default | range | unit | description |',
                 '|---|---|---|---|---|---|']
        for row in self.rows:
            p = row.param
            flags = ' (read-only)' if p.read_only else ''
            # A '|' in a description (sup|dF*/dt|) would end the Markdown cell.
            text = p.description.replace('|', '\\|')
            lines.append(f'| `{p.name}` | {row.kind} | `{row.default!r}` | '
                         f'{row.range_text()} | {p.unit} | {text}{flags} |')
        return '\n'.join(lines)
