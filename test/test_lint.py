"""Lint gates of the workspace: flake8 (style.md settings), pep257 as ament_pep257 applies it."""
import os
import subprocess
import sys

TOP = os.path.abspath(os.path.join(os.path.dirname(__file__), '..'))
PATHS = ['src', 'test', 'benchmarks', 'scripts', 'conftest.py']
# ament_pep257's default ignore list.
PEP257_IGNORE = 'D100,D101,D102,D103,D104,D105,D106,D107,D203,D212,D404'


def _existing(paths):
    return [p for p in paths if os.path.exists(os.path.join(TOP, p))]


def test_flake8():
    result = subprocess.run([sys.executable, '-m', 'flake8', *_existing(PATHS)], cwd=TOP,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_pep257():
    result = subprocess.run([sys.executable, '-m', 'pydocstyle', f'--ignore={PEP257_IGNORE}',
                             '--match=(?!test_|setup).*\\.py', *_existing(['src', 'scripts'])],
                            cwd=TOP, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
