"""docs/safety.md names a test for every rule: each test it names exists."""
import os
import re

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))


def _test_functions():
    names = set()
    for root, _dirs, files in os.walk(TOP):
        if any(part in root for part in ('.venv', 'build', 'install', 'log')):
            continue
        for name in files:
            if name.startswith('test_') and name.endswith('.py'):
                with open(os.path.join(root, name), encoding='utf-8') as handle:
                    names |= set(re.findall(r'^def (test_\w+)', handle.read(), re.M))
                names.add(name[:-3])
    return names


def test_every_test_the_safety_doc_names_exists():
    with open(os.path.join(TOP, 'docs', 'safety.md'), encoding='utf-8') as handle:
        text = handle.read()
    named = set(re.findall(r'\b(test_\w+?)(?:\[|`|\b)', text))
    known = _test_functions()
    missing = sorted(n for n in named if n not in known
                     and not any(k.startswith(n) for k in known if n.endswith('_')))
    assert len(named) > 60
    assert not missing, f'docs/safety.md names tests that do not exist: {missing}'
