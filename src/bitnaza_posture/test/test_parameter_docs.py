"""
Each node's docs page holds its parameter table, and each YAML holds only what it must.

The table on the page is ``TABLE.markdown()`` of the node's module, between two markers;
after a change to a table, regenerate the pages with
``python src/bitnaza_posture/test/test_parameter_docs.py --write``. A parameter file sets a
key only when its value differs from the default or when it is a choice the user is expected
to make (``USER_CHOICES``): a default copied into the file is a second home for it.
"""
import importlib
import os
import sys

import pytest
import yaml

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..', '..'))
BEGIN = '<!-- parameter table: TABLE.markdown() of {module}; test_parameter_docs checks it -->'
END = '<!-- end of the parameter table -->'

# docs page -> (module with TABLE, config file)
PAGES = {
    'posture_planner.md': ('bitnaza_posture.posture_planner_node', 'posture_planner.yaml'),
    'funnel_controller.md': ('bitnaza_posture.funnel_controller_node',
                             'funnel_controller.yaml'),
    'impedance_controller.md': ('bitnaza_posture.impedance_controller_node',
                                'impedance_controller.yaml'),
    'bringup.md': ('bitnaza_posture.system.bringup', 'bringup.yaml'),
}

# Keys a file may set to their default: the choices a user of that node is expected to make.
USER_CHOICES = {
    'posture_planner.yaml': {'law', 'mass_kg', 'imu_fault_policy'},
    'funnel_controller.yaml': {'funnel.a', 'funnel.b', 'funnel.xi', 'watchdog_timeout_s'},
    'impedance_controller.yaml': {'impedance.m', 'impedance.c', 'impedance.k'},
    'bringup.yaml': {'hardware', 'controller', 'course', 'funnel.a', 'funnel.b', 'funnel.xi',
                     'auto_enable_on_robot'},
}


def _table(module: str):
    return importlib.import_module(module).TABLE


def _block(module: str) -> str:
    return f'{BEGIN.format(module=module)}\n\n{_table(module).markdown()}\n\n{END}'


def _page(name: str) -> str:
    with open(os.path.join(TOP, 'docs', name), encoding='utf-8') as handle:
        return handle.read()


def _file_values(name: str) -> dict:
    with open(os.path.join(TOP, 'config', name), encoding='utf-8') as handle:
        document = yaml.safe_load(handle)
    (block,) = document.values()
    return dict(block['ros__parameters'])


@pytest.mark.parametrize('page', sorted(PAGES))
def test_each_page_holds_its_nodes_parameter_table(page):
    module, _ = PAGES[page]
    text = _page(page)
    assert _block(module) in text, (
        f'docs/{page} does not hold the current parameter table of {module}: run python '
        f'src/bitnaza_posture/test/test_parameter_docs.py --write')


def test_a_changed_default_breaks_the_page_check():
    module, _ = PAGES['posture_planner.md']
    table = _table(module)
    row = table.row('mass_kg')
    assert f'`{row.default!r}`' in _page('posture_planner.md')
    changed = table.markdown().replace(f'| `{row.default!r}` |', '| `437.0` |', 1)
    assert changed != table.markdown() and changed not in _page('posture_planner.md')


@pytest.mark.parametrize('page', sorted(PAGES))
def test_files_set_only_differences_and_user_choices(page):
    module, config = PAGES[page]
    defaults = _table(module).defaults()
    values = _file_values(config)
    copied = sorted(key for key, value in values.items()
                    if key in defaults and value == defaults[key]
                    and key not in USER_CHOICES[config])
    assert not copied, f'config/{config} repeats the defaults of {copied}'
    assert set(values) <= set(defaults), f'config/{config}: keys the table does not have'


def write_pages() -> None:
    """Put each node's current table between the markers of its page (or append it)."""
    for page, (module, _) in PAGES.items():
        text = _page(page)
        begin = BEGIN.format(module=module)
        if begin in text:
            head, rest = text.split(begin, 1)
            tail = rest.split(END, 1)[1]
            text = head + _block(module) + tail
        else:
            text = text.rstrip('\n') + '\n\n## Parameters\n\n' + _block(module) + '\n'
        with open(os.path.join(TOP, 'docs', page), 'w', encoding='utf-8') as handle:
            handle.write(text)


if __name__ == '__main__':
    for _pkg in ('bitnaza_msgs_py', 'bitnaza_posture', 'bitnaza_drivers'):
        sys.path.insert(0, os.path.join(TOP, 'src', _pkg))
    if '--write' in sys.argv:
        write_pages()
